apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: cvp-server
  labels:
    app.kubernetes.io/name: cvp-server
spec:
  # job="cvp-server" (the Service's app.kubernetes.io/name), as the alert rules expect.
  jobLabel: app.kubernetes.io/name
  selector:
    matchLabels:
      app.kubernetes.io/name: cvp-server
      app.kubernetes.io/component: api
  endpoints:
    - port: metrics
      path: /metrics
      interval: 15s
      scrapeTimeout: 10s
      relabelings:
        - sourceLabels: [__meta_kubernetes_pod_node_name]
          targetLabel: node
