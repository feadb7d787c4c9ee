apiVersion: apps/v1
kind: Deployment
metadata:
  name: cvp-server
spec:
  strategy:
    rollingUpdate:
      # A GPU pool usually has no spare GPU for a surge pod: replace one replica at a time
      # (the PodDisruptionBudget allows one down). With a cluster autoscaler, maxSurge: 1 and
      # maxUnavailable: 0 keep full capacity during a rollout instead.
      maxSurge: 0
      maxUnavailable: 1
  template:
    spec:
      # Labels from NVIDIA GPU feature discovery (GPU operator). Edit the product list to the
      # pool's cards; the toleration matches the usual taint on GPU nodes.
      nodeSelector:
        nvidia.com/gpu.present: "true"
      affinity:
        nodeAffinity:
          requiredDuringSchedulingIgnoredDuringExecution:
            nodeSelectorTerms:
              - matchExpressions:
                  - key: nvidia.com/gpu.product
                    operator: In
                    values: ["NVIDIA-L40S", "NVIDIA-L40"]
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: cvp-server
          resources:
            requests:
              cpu: "4"
              memory: 16Gi
              nvidia.com/gpu: 1
            limits:
              memory: 32Gi
              nvidia.com/gpu: 1
