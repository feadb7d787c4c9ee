# Client-side load balancing: cvp-server-headless.cvp.svc resolves to one A record per READY
# replica (not-ready and draining pods are left out), so a client that resolves it gets every
# replica and can balance plans and retry UNAVAILABLE on another one.
apiVersion: v1
kind: Service
metadata:
  name: cvp-server-headless
  labels:
    app.kubernetes.io/name: cvp-server
    app.kubernetes.io/component: api-headless
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: cvp-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
