# Monitoring and autoscaling for clusters with the Prometheus Operator and prometheus-adapter:
# ServiceMonitor, PrometheusRule (the same groups as deploy/prometheus/rules, checked by
# scripts/check-deploy.sh) and an HPA on cvp_queue_depth (adapter rule in ../../prometheus-adapter).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
resources:
  - servicemonitor.yaml
  - prometheusrule.yaml
  - hpa.yaml
patches:
  # The HPA owns the replica count; a fixed spec.replicas would reset it on every apply.
  - target:
      group: apps
      version: v1
      kind: Deployment
      name: cvp-server
    patch: |-
      - op: remove
        path: /spec/replicas
