# GENERATED from deploy/prometheus/rules/*.yml by scripts/check-deploy.sh --update-prometheusrule; do not edit.
apiVersion: monitoring.coreos.com/v1
kind: PrometheusRule
metadata:
  name: cvp-server
  labels:
    app.kubernetes.io/name: cvp-server
spec:
  groups:
  - name: cvp.alerts
    rules:
    - alert: CvpReplicaDown
      expr: up{job="cvp-server"} == 0
      for: 2m
      labels:
        severity: warning
      annotations:
        summary: cvp-server replica {{ $labels.instance }} is not being scraped
        description: Prometheus has failed to scrape {{ $labels.namespace }}/{{ $labels.pod }} ({{ $labels.instance }}) for
          2 minutes; the replica is down or its metrics port is unreachable.
    - alert: CvpFleetDown
      expr: absent(up{job="cvp-server"} == 1)
      for: 5m
      labels:
        severity: critical
      annotations:
        summary: No cvp-server replica is up
        description: 'No target of job cvp-server has been scraped successfully for 5 minutes: planning is unavailable.'
    - alert: CvpLatencyP95High
      expr: job_method:cvp_request_duration_seconds:p95_5m > 60
      for: 10m
      labels:
        severity: warning
      annotations:
        summary: cvp p95 plan latency {{ $value | humanizeDuration }} (method {{ $labels.method }})
        description: The 95th percentile of cvp_request_duration_seconds has been above the 60 s target for 10 minutes. Check
          queue depth and batch fill; scale out if the queue is long.
    - alert: CvpErrorRatioHigh
      expr: job:cvp_request_errors:ratio_rate5m > 0.05 and on (job) job:cvp_requests:rate5m > 0
      for: 10m
      labels:
        severity: warning
      annotations:
        summary: '{{ $value | humanizePercentage }} of cvp plans fail on the server side'
        description: More than 5% of finished plans ended internal, unavailable, deadline_exceeded or resource_exhausted over
          the last 10 minutes.
    - alert: CvpQueueSaturated
      expr: instance:cvp_queue_fill:ratio > 0.8
      for: 5m
      labels:
        severity: warning
      annotations:
        summary: cvp-server {{ $labels.instance }} queue {{ $value | humanizePercentage }} full
        description: 'cvp_queue_depth has stayed above 80% of max_queue for 5 minutes; new plans will soon be refused with
          RESOURCE_EXHAUSTED. The HPA should be adding replicas: check it and the GPU pool.'
    - alert: CvpSafetyRejectionsHigh
      expr: job_profile:cvp_safety_rejected:ratio_rate5m > 0.05
      for: 10m
      labels:
        severity: warning
      annotations:
        summary: '{{ $value | humanizePercentage }} of plans rejected by safety profile {{ $labels.profile }}'
        description: 'More than 5% of the plans gated by profile {{ $labels.profile }} were rejected (FAILED_PRECONDITION)
          over 10 minutes. cvp_safety_violations_total by kind says which limit: non_finite means the model diverged; workspace
          or step kinds mean the bundle and the profile disagree about the cell.'
    - alert: CvpSafetyNonFiniteActions
      expr: sum by (job, profile) (increase(cvp_safety_violations_total{kind="non_finite"}[10m])) > 0
      labels:
        severity: critical
      annotations:
        summary: the inverse dynamics emitted NaN/Inf actions (profile {{ $labels.profile }})
        description: The safety gate rejected plans with non-finite actions in the last 10 minutes. The plans were not handed
          out; check the bundle and the device (numerical failure).
    - alert: CvpNotBatchInvariant
      expr: cvp_batch_invariant == 0
      for: 5m
      labels:
        severity: info
      annotations:
        summary: cvp-server {{ $labels.instance }} is not batch-invariant
        description: 'The start-up check of {{ $labels.namespace }}/{{ $labels.pod }} ({{ $labels.instance }}) found the denoiser
          batch-dependent (cvp_batch_invariant = 0): a plan run in a batch can differ in the last bits from the same plan
          run alone. On CUDA this is expected. On the CPU check that MKL_CBWR is unset or AUTO,STRICT in the container environment.
          See docs/sampler.md, "Batch invariance on the device".'
  - name: cvp.recording
    rules:
    - record: instance:cvp_requests:rate5m
      expr: sum by (job, namespace, pod, instance) (rate(cvp_requests_total[5m]))
    - record: job_method_outcome:cvp_requests:rate5m
      expr: sum by (job, method, outcome) (rate(cvp_requests_total[5m]))
    - record: job:cvp_requests:rate5m
      expr: sum by (job) (rate(cvp_requests_total[5m]))
    - record: job:cvp_request_errors:rate5m
      expr: sum by (job) (rate(cvp_requests_total{outcome=~"internal|unavailable|deadline_exceeded|resource_exhausted"}[5m]))
        or job:cvp_requests:rate5m * 0
    - record: job:cvp_request_errors:ratio_rate5m
      expr: job:cvp_request_errors:rate5m / job:cvp_requests:rate5m
    - record: job_profile_outcome:cvp_safety_plans:rate5m
      expr: sum by (job, profile, policy, outcome) (rate(cvp_safety_plans_total[5m]))
    - record: job_kind:cvp_safety_violations:rate5m
      expr: sum by (job, kind, profile, policy) (rate(cvp_safety_violations_total[5m]))
    - record: job_profile:cvp_safety_rejected:ratio_rate5m
      expr: "(sum by (job, profile) (rate(cvp_safety_plans_total{outcome=\"rejected\"}[5m]))\n  or sum by (job, profile) (rate(cvp_safety_plans_total[5m]))\
        \ * 0)\n/ sum by (job, profile) (rate(cvp_safety_plans_total[5m]))"
    - record: job_profile:cvp_safety_clipped:ratio_rate5m
      expr: "(sum by (job, profile) (rate(cvp_safety_plans_total{outcome=\"clipped\"}[5m]))\n  or sum by (job, profile) (rate(cvp_safety_plans_total[5m]))\
        \ * 0)\n/ sum by (job, profile) (rate(cvp_safety_plans_total[5m]))"
    - record: job_method:cvp_request_duration_seconds:p50_5m
      expr: histogram_quantile(0.50, sum by (job, method, le) (rate(cvp_request_duration_seconds_bucket[5m])))
    - record: job_method:cvp_request_duration_seconds:p95_5m
      expr: histogram_quantile(0.95, sum by (job, method, le) (rate(cvp_request_duration_seconds_bucket[5m])))
    - record: job_method:cvp_request_duration_seconds:p99_5m
      expr: histogram_quantile(0.99, sum by (job, method, le) (rate(cvp_request_duration_seconds_bucket[5m])))
    - record: instance:cvp_request_duration_seconds:p95_5m
      expr: histogram_quantile(0.95, sum by (job, namespace, pod, instance, le) (rate(cvp_request_duration_seconds_bucket[5m])))
    - record: job:cvp_queue_duration_seconds:p95_5m
      expr: histogram_quantile(0.95, sum by (job, le) (rate(cvp_queue_duration_seconds_bucket[5m])))
    - record: job:cvp_step_duration_seconds:p95_5m
      expr: histogram_quantile(0.95, sum by (job, le) (rate(cvp_step_duration_seconds_bucket[5m])))
    - record: job:cvp_queue_depth:sum
      expr: sum by (job) (cvp_queue_depth)
    - record: job:cvp_queue_depth:max
      expr: max by (job) (cvp_queue_depth)
    - record: instance:cvp_queue_fill:ratio
      expr: cvp_queue_depth / on (job, namespace, pod, instance) group_left cvp_max_queue
    - record: instance:cvp_batch_factors:avg_rate5m
      expr: sum by (job, namespace, pod, instance) (rate(cvp_batch_factors_sum[5m])) / sum by (job, namespace, pod, instance)
        (rate(cvp_batch_factors_count[5m]))
    - record: instance:cvp_batch_fill:ratio_rate5m
      expr: instance:cvp_batch_factors:avg_rate5m / on (job, namespace, pod, instance) cvp_max_batch_factors
    - record: job:cvp_batch_fill:ratio_rate5m
      expr: sum by (job) (sum by (job, namespace, pod, instance) (rate(cvp_batch_factors_sum[5m])) / on (job, namespace, pod,
        instance) cvp_max_batch_factors) / sum by (job) (sum by (job, namespace, pod, instance) (rate(cvp_batch_factors_count[5m]))
        and on (job, namespace, pod, instance) cvp_max_batch_factors)
