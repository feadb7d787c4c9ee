# Voluntary disruptions (node drains, upgrades) take at most one replica at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: cvp-server
  labels:
    app.kubernetes.io/name: cvp-server
spec:
  maxUnavailable: 1
  unhealthyPodEvictionPolicy: AlwaysAllow
  selector:
    matchLabels:
      app.kubernetes.io/name: cvp-server
