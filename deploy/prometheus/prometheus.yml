# Prometheus scrape configuration for a cvp-server fleet, for a Prometheus without the Operator
# (with the Operator use deploy/k8s/components/monitoring: ServiceMonitor + PrometheusRule).
#   promtool check config deploy/prometheus/prometheus.yml
global:
  scrape_interval: 15s
  scrape_timeout: 10s
  evaluation_interval: 15s

rule_files:
  - rules/*.yml

scrape_configs:
  # Kubernetes: every pod labelled app.kubernetes.io/name=cvp-server, on its "metrics" port.
  - job_name: cvp-server
    metrics_path: /metrics
    kubernetes_sd_configs:
      - role: pod
        namespaces:
          names: [cvp]
    relabel_configs:
      - source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_name]
        regex: cvp-server
        action: keep
      - source_labels: [__meta_kubernetes_pod_container_port_name]
        regex: metrics
        action: keep
      - source_labels: [__meta_kubernetes_namespace]
        target_label: namespace
      - source_labels: [__meta_kubernetes_pod_name]
        target_label: pod
      - source_labels: [__meta_kubernetes_pod_node_name]
        target_label: node

  # Hosts outside Kubernetes (docker run on a GPU box): list them in targets/cvp-server-*.json,
  # e.g. [{"targets": ["gpu-host-1:9400"], "labels": {"pod": "gpu-host-1"}}]. They get the same
  # job label, so the rules, alerts and dashboard cover them too.
  - job_name: cvp-server-hosts
    metrics_path: /metrics
    file_sd_configs:
      - files: ["targets/cvp-server-*.json"]
        refresh_interval: 1m
    relabel_configs:
      - target_label: job
        replacement: cvp-server
