# prometheus-adapter configuration (the file its --config flag reads, i.e. the adapter's
# ConfigMap): exposes cvp_queue_depth per pod on custom.metrics.k8s.io for the HPA in
# deploy/k8s/components/monitoring/hpa.yaml. values.yaml carries the same rule for the
# prometheus-community/prometheus-adapter Helm chart (scripts/check-deploy.sh keeps them equal).
rules:
  - seriesQuery: 'cvp_queue_depth{namespace!="",pod!=""}'
    resources:
      overrides:
        namespace: {resource: namespace}
        pod: {resource: pod}
    name:
      matches: "^cvp_queue_depth$"
      as: "cvp_queue_depth"
    # The largest queue seen over the last minute, so a queue that fills and drains between two
    # HPA syncs still counts.
    metricsQuery: 'max by (<<.GroupBy>>) (max_over_time(<<.Series>>{<<.LabelMatchers>>}[1m]))'
