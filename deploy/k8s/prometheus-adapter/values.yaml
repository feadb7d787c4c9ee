# Values for the prometheus-community/prometheus-adapter Helm chart:
#   helm upgrade --install prometheus-adapter prometheus-community/prometheus-adapter \
#     -n monitoring -f deploy/k8s/prometheus-adapter/values.yaml \
#     --set prometheus.url=http://prometheus-operated.monitoring.svc
# rules.custom must equal rules.yaml (scripts/check-deploy.sh checks it).
prometheus:
  port: 9090
rules:
  default: true
  custom:
    - seriesQuery: 'cvp_queue_depth{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: namespace}
          pod: {resource: pod}
      name:
        matches: "^cvp_queue_depth$"
        as: "cvp_queue_depth"
      metricsQuery: 'max by (<<.GroupBy>>) (max_over_time(<<.Series>>{<<.LabelMatchers>>}[1m]))'
