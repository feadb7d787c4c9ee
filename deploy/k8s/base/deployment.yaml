apiVersion: apps/v1
kind: Deployment
metadata:
  name: cvp-server
  labels:
    app.kubernetes.io/name: cvp-server
    app.kubernetes.io/component: server
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: cvp-server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: cvp-server
        app.kubernetes.io/component: server
      annotations:
        # For a Prometheus without the operator (deploy/prometheus/prometheus.yml keeps pods
        # by label and port name; these annotations serve annotation-based setups).
        prometheus.io/scrape: "true"
        prometheus.io/port: "9400"
        prometheus.io/path: /metrics
    spec:
      serviceAccountName: cvp-server
      automountServiceAccountToken: false
      # preStop sleep (10 s) + server drain grace (drain_grace_seconds = 30) + 10 s margin.
      terminationGracePeriodSeconds: 50
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: cvp-server
      containers:
        - name: cvp-server
          image: cvp-server
          imagePullPolicy: IfNotPresent
          args: ["--config", "/etc/cvp/server.toml"]
          env:
            - name: RUST_LOG
              value: info
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9400
              protocol: TCP
          # gRPC health (grpc.health.v1) is NOT_SERVING until warm-up finished and while
          # draining. The startup probe covers bundle load and warm-up (up to 5 min);
          # readiness takes a replica out of the Services; liveness allows 60 s of failures,
          # longer than preStop + drain, so a draining replica is never restarted.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
              service: cvp.planner.v1.Planner
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
            successThreshold: 1
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          lifecycle:
            # Deleting a pod removes it from the Service endpoints and sends SIGTERM at the
            # same time; sleeping first lets kube-proxy, DNS and client-side balancers drop
            # it before the server starts refusing new plans.
            preStop:
              exec:
                command: ["sleep", "10"]
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/cvp
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: cvp-server-config
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
