# Scale on the engine's queue: average cvp_queue_depth per replica above 2 adds replicas.
# cvp_queue_depth reaches the custom metrics API through prometheus-adapter
# (deploy/k8s/prometheus-adapter/rules.yaml); each new replica needs a free GPU node.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: cvp-server
  labels:
    app.kubernetes.io/name: cvp-server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: cvp-server
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Pods
      pods:
        metric:
          name: cvp_queue_depth
        target:
          type: AverageValue
          averageValue: "2"
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 60
      policies:
        - type: Pods
          value: 2
          periodSeconds: 120
    scaleDown:
      # A GPU replica is slow to come back (image pull, CUDA warm-up): scale down slowly.
      stabilizationWindowSeconds: 600
      policies:
        - type: Pods
          value: 1
          periodSeconds: 300
