# promtool test rules deploy/prometheus/tests/cvp-rules.test.yml  (run from this directory)
rule_files:
  - ../rules/cvp-recording.yml
  - ../rules/cvp-alerts.yml
evaluation_interval: 1m

tests:
  # Two replicas: a healthy one and one that fails 1 plan in 6 on the server side and is slow.
  - interval: 1m
    input_series:
      - series: 'up{job="cvp-server", instance="a:9400", pod="cvp-a"}'
        values: '1x30'
      - series: 'up{job="cvp-server", instance="b:9400", pod="cvp-b"}'
        values: '1 1 1 1 1 0x25'
      - series: 'cvp_requests_total{job="cvp-server", instance="a:9400", pod="cvp-a", method="plan", outcome="ok"}'
        values: '0+60x30'
      - series: 'cvp_requests_total{job="cvp-server", instance="a:9400", pod="cvp-a", method="plan", outcome="internal"}'
        values: '0+12x30'
      - series: 'cvp_requests_total{job="cvp-server", instance="a:9400", pod="cvp-a", method="plan", outcome="invalid_argument"}'
        values: '0+600x30'
      # All 60 plans/min take between 60 s and 120 s: p95 inside that bucket.
      - series: 'cvp_request_duration_seconds_bucket{job="cvp-server", instance="a:9400", pod="cvp-a", method="plan", le="30"}'
        values: '0x30'
      - series: 'cvp_request_duration_seconds_bucket{job="cvp-server", instance="a:9400", pod="cvp-a", method="plan", le="60"}'
        values: '0x30'
      - series: 'cvp_request_duration_seconds_bucket{job="cvp-server", instance="a:9400", pod="cvp-a", method="plan", le="120"}'
        values: '0+60x30'
      - series: 'cvp_request_duration_seconds_bucket{job="cvp-server", instance="a:9400", pod="cvp-a", method="plan", le="+Inf"}'
        values: '0+60x30'
      - series: 'cvp_queue_depth{job="cvp-server", instance="a:9400", pod="cvp-a"}'
        values: '60x30'
      - series: 'cvp_queue_depth{job="cvp-server", instance="b:9400", pod="cvp-b"}'
        values: '4x30'
      # The configured limits each replica exports (server.toml: max_queue 64, max_batch_factors 32).
      - series: 'cvp_max_queue{job="cvp-server", instance="a:9400", pod="cvp-a"}'
        values: '64x30'
      - series: 'cvp_max_queue{job="cvp-server", instance="b:9400", pod="cvp-b"}'
        values: '64x30'
      - series: 'cvp_max_batch_factors{job="cvp-server", instance="a:9400", pod="cvp-a"}'
        values: '32x30'
      - series: 'cvp_max_batch_factors{job="cvp-server", instance="b:9400", pod="cvp-b"}'
        values: '32x30'
      - series: 'cvp_batch_invariant{job="cvp-server", instance="a:9400", pod="cvp-a"}'
        values: '1x30'
      - series: 'cvp_batch_invariant{job="cvp-server", instance="b:9400", pod="cvp-b"}'
        values: '1x30'
      # 10 steps/min with 16 factors each: half of max_batch_factors (32).
      - series: 'cvp_batch_factors_sum{job="cvp-server", instance="a:9400", pod="cvp-a"}'
        values: '0+160x30'
      - series: 'cvp_batch_factors_count{job="cvp-server", instance="a:9400", pod="cvp-a"}'
        values: '0+10x30'
    promql_expr_test:
      - expr: job:cvp_requests:rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'job:cvp_requests:rate5m{job="cvp-server"}'
            value: 11.2
      # invalid_argument is the caller's fault: 12 internal / 672 finished per minute.
      - expr: round(job:cvp_request_errors:ratio_rate5m, 0.0001)
        eval_time: 10m
        exp_samples:
          - labels: '{job="cvp-server"}'
            value: 0.0179
      - expr: job:cvp_batch_fill:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'job:cvp_batch_fill:ratio_rate5m{job="cvp-server"}'
            value: 0.5
      - expr: instance:cvp_batch_fill:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'instance:cvp_batch_fill:ratio_rate5m{job="cvp-server", instance="a:9400", pod="cvp-a"}'
            value: 0.5
      - expr: instance:cvp_queue_fill:ratio
        eval_time: 10m
        exp_samples:
          - labels: 'instance:cvp_queue_fill:ratio{job="cvp-server", instance="a:9400", pod="cvp-a"}'
            value: 0.9375
          - labels: 'instance:cvp_queue_fill:ratio{job="cvp-server", instance="b:9400", pod="cvp-b"}'
            value: 0.0625
      - expr: job:cvp_queue_depth:sum
        eval_time: 10m
        exp_samples:
          - labels: 'job:cvp_queue_depth:sum{job="cvp-server"}'
            value: 64
    alert_rule_test:
      - alertname: CvpReplicaDown
        eval_time: 6m
        exp_alerts: []
      - alertname: CvpReplicaDown
        eval_time: 8m
        exp_alerts:
          - exp_labels: {severity: warning, job: cvp-server, instance: "b:9400", pod: cvp-b}
            exp_annotations:
              summary: "cvp-server replica b:9400 is not being scraped"
              description: "Prometheus has failed to scrape /cvp-b (b:9400) for 2 minutes; the replica is down or its metrics port is unreachable."
      - alertname: CvpFleetDown
        eval_time: 20m
        exp_alerts: []
      - alertname: CvpQueueSaturated
        eval_time: 10m
        exp_alerts:
          - exp_labels: {severity: warning, job: cvp-server, instance: "a:9400", pod: cvp-a}
            exp_annotations:
              summary: "cvp-server a:9400 queue 93.75% full"
              description: "cvp_queue_depth has stayed above 80% of max_queue for 5 minutes; new plans will soon be refused with RESOURCE_EXHAUSTED. The HPA should be adding replicas: check it and the GPU pool."
      - alertname: CvpLatencyP95High
        eval_time: 5m
        exp_alerts: []
      - alertname: CvpLatencyP95High
        eval_time: 20m
        exp_alerts:
          - exp_labels: {severity: warning, job: cvp-server, method: plan}
            exp_annotations:
              summary: "cvp p95 plan latency 1m 57s (method plan)"
              description: "The 95th percentile of cvp_request_duration_seconds has been above the 60 s target for 10 minutes. Check queue depth and batch fill; scale out if the queue is long."
      # 1.8% server-side errors: below the 5% threshold.
      - alertname: CvpErrorRatioHigh
        eval_time: 20m
        exp_alerts: []
      - alertname: CvpNotBatchInvariant
        eval_time: 20m
        exp_alerts: []

  # A replica failing a third of its plans; then the whole fleet gone.
  - interval: 1m
    input_series:
      - series: 'up{job="cvp-server", instance="a:9400"}'
        values: '1x10 0x20'
      - series: 'cvp_requests_total{job="cvp-server", instance="a:9400", method="plan", outcome="ok"}'
        values: '0+20x30'
      - series: 'cvp_requests_total{job="cvp-server", instance="a:9400", method="plan", outcome="resource_exhausted"}'
        values: '0+10x30'
    promql_expr_test:
      - expr: round(job:cvp_request_errors:ratio_rate5m, 0.0001)
        eval_time: 10m
        exp_samples:
          - labels: '{job="cvp-server"}'
            value: 0.3333
    alert_rule_test:
      - alertname: CvpErrorRatioHigh
        eval_time: 20m
        exp_alerts:
          - exp_labels: {severity: warning, job: cvp-server}
            exp_annotations:
              summary: "33.33% of cvp plans fail on the server side"
              description: "More than 5% of finished plans ended internal, unavailable, deadline_exceeded or resource_exhausted over the last 10 minutes."
      - alertname: CvpFleetDown
        eval_time: 12m
        exp_alerts: []
      - alertname: CvpFleetDown
        eval_time: 17m
        exp_alerts:
          - exp_labels: {severity: critical}
            exp_annotations:
              summary: "No cvp-server replica is up"
              description: "No target of job cvp-server has been scraped successfully for 5 minutes: planning is unavailable."

  # No errors at all: the ratio is 0, not missing.
  - interval: 1m
    input_series:
      - series: 'cvp_requests_total{job="cvp-server", instance="a:9400", method="plan", outcome="ok"}'
        values: '0+5x10'
    promql_expr_test:
      - expr: job:cvp_request_errors:ratio_rate5m
        eval_time: 8m
        exp_samples:
          - labels: 'job:cvp_request_errors:ratio_rate5m{job="cvp-server"}'
            value: 0

  # Replicas with different limits (a rollout changing server.toml), as the Prometheus Operator
  # labels them (namespace, service, endpoint), and one older server without the limit gauges.
  # Each fill divides by the replica's own limit; the fleet's batch fill weights every step
  # against the budget it ran under. b is not batch-invariant from the end of its warm-up (2m).
  - interval: 1m
    input_series:
      - series: 'cvp_queue_depth{job="cvp-server", namespace="cvp", pod="cvp-a", instance="10.0.0.1:9400", service="cvp-server", endpoint="metrics"}'
        values: '16x30'
      - series: 'cvp_queue_depth{job="cvp-server", namespace="cvp", pod="cvp-b", instance="10.0.0.2:9400", service="cvp-server", endpoint="metrics"}'
        values: '18x30'
      - series: 'cvp_queue_depth{job="cvp-server", namespace="cvp", pod="cvp-c", instance="10.0.0.3:9400", service="cvp-server", endpoint="metrics"}'
        values: '60x30'
      - series: 'cvp_max_queue{job="cvp-server", namespace="cvp", pod="cvp-a", instance="10.0.0.1:9400", service="cvp-server", endpoint="metrics"}'
        values: '64x30'
      - series: 'cvp_max_queue{job="cvp-server", namespace="cvp", pod="cvp-b", instance="10.0.0.2:9400", service="cvp-server", endpoint="metrics"}'
        values: '20x30'
      - series: 'cvp_max_batch_factors{job="cvp-server", namespace="cvp", pod="cvp-a", instance="10.0.0.1:9400", service="cvp-server", endpoint="metrics"}'
        values: '32x30'
      - series: 'cvp_max_batch_factors{job="cvp-server", namespace="cvp", pod="cvp-b", instance="10.0.0.2:9400", service="cvp-server", endpoint="metrics"}'
        values: '16x30'
      - series: 'cvp_batch_invariant{job="cvp-server", namespace="cvp", pod="cvp-a", instance="10.0.0.1:9400", service="cvp-server", endpoint="metrics"}'
        values: '1x30'
      - series: 'cvp_batch_invariant{job="cvp-server", namespace="cvp", pod="cvp-b", instance="10.0.0.2:9400", service="cvp-server", endpoint="metrics"}'
        values: '_ _ 0x28'
      # a: 10 steps/min of 16 factors (16/32 = 0.5); b: 30 steps/min of 12 (12/16 = 0.75);
      # c: 10 steps/min of 10, no budget exported.
      - series: 'cvp_batch_factors_sum{job="cvp-server", namespace="cvp", pod="cvp-a", instance="10.0.0.1:9400", service="cvp-server", endpoint="metrics"}'
        values: '0+160x30'
      - series: 'cvp_batch_factors_count{job="cvp-server", namespace="cvp", pod="cvp-a", instance="10.0.0.1:9400", service="cvp-server", endpoint="metrics"}'
        values: '0+10x30'
      - series: 'cvp_batch_factors_sum{job="cvp-server", namespace="cvp", pod="cvp-b", instance="10.0.0.2:9400", service="cvp-server", endpoint="metrics"}'
        values: '0+360x30'
      - series: 'cvp_batch_factors_count{job="cvp-server", namespace="cvp", pod="cvp-b", instance="10.0.0.2:9400", service="cvp-server", endpoint="metrics"}'
        values: '0+30x30'
      - series: 'cvp_batch_factors_sum{job="cvp-server", namespace="cvp", pod="cvp-c", instance="10.0.0.3:9400", service="cvp-server", endpoint="metrics"}'
        values: '0+100x30'
      - series: 'cvp_batch_factors_count{job="cvp-server", namespace="cvp", pod="cvp-c", instance="10.0.0.3:9400", service="cvp-server", endpoint="metrics"}'
        values: '0+10x30'
    promql_expr_test:
      # group_left keeps the queue depth's own labels; c has no cvp_max_queue, so no fill.
      - expr: instance:cvp_queue_fill:ratio
        eval_time: 10m
        exp_samples:
          - labels: 'instance:cvp_queue_fill:ratio{job="cvp-server", namespace="cvp", pod="cvp-a", instance="10.0.0.1:9400", service="cvp-server", endpoint="metrics"}'
            value: 0.25
          - labels: 'instance:cvp_queue_fill:ratio{job="cvp-server", namespace="cvp", pod="cvp-b", instance="10.0.0.2:9400", service="cvp-server", endpoint="metrics"}'
            value: 0.9
      - expr: instance:cvp_batch_fill:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'instance:cvp_batch_fill:ratio_rate5m{job="cvp-server", namespace="cvp", pod="cvp-a", instance="10.0.0.1:9400"}'
            value: 0.5
          - labels: 'instance:cvp_batch_fill:ratio_rate5m{job="cvp-server", namespace="cvp", pod="cvp-b", instance="10.0.0.2:9400"}'
            value: 0.75
      # (10 steps x 0.5 + 30 steps x 0.75) / 40 steps; c is in neither sum.
      - expr: job:cvp_batch_fill:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'job:cvp_batch_fill:ratio_rate5m{job="cvp-server"}'
            value: 0.6875
    alert_rule_test:
      # c's queue (60) is not judged against anything: it exports no max_queue.
      - alertname: CvpQueueSaturated
        eval_time: 10m
        exp_alerts:
          - exp_labels: {severity: warning, job: cvp-server, namespace: cvp, pod: cvp-b, instance: "10.0.0.2:9400", service: cvp-server, endpoint: metrics}
            exp_annotations:
              summary: "cvp-server 10.0.0.2:9400 queue 90% full"
              description: "cvp_queue_depth has stayed above 80% of max_queue for 5 minutes; new plans will soon be refused with RESOURCE_EXHAUSTED. The HPA should be adding replicas: check it and the GPU pool."
      - alertname: CvpNotBatchInvariant
        eval_time: 6m
        exp_alerts: []
      - alertname: CvpNotBatchInvariant
        eval_time: 10m
        exp_alerts:
          - exp_labels: {severity: info, job: cvp-server, namespace: cvp, pod: cvp-b, instance: "10.0.0.2:9400", service: cvp-server, endpoint: metrics}
            exp_annotations:
              summary: "cvp-server 10.0.0.2:9400 is not batch-invariant"
              description: "The start-up check of cvp/cvp-b (10.0.0.2:9400) found the denoiser batch-dependent (cvp_batch_invariant = 0): a plan run in a batch can differ in the last bits from the same plan run alone. On CUDA this is expected. On the CPU check that MKL_CBWR is unset or AUTO,STRICT in the container environment. See docs/sampler.md, \"Batch invariance on the device\"."

  # The safety gate: profile demo-cell rejects 1 plan in 10 (and once a non-finite action),
  # profile lab rejects none.
  - interval: 1m
    input_series:
      - series: 'cvp_safety_plans_total{job="cvp-server", instance="a:9400", profile="demo-cell", policy="reject", outcome="rejected"}'
        values: '0+1x30'
      - series: 'cvp_safety_plans_total{job="cvp-server", instance="a:9400", profile="demo-cell", policy="reject", outcome="passed"}'
        values: '0+9x30'
      - series: 'cvp_safety_plans_total{job="cvp-server", instance="a:9400", profile="lab", policy="clip", outcome="clipped"}'
        values: '0+2x30'
      - series: 'cvp_safety_plans_total{job="cvp-server", instance="a:9400", profile="lab", policy="clip", outcome="passed"}'
        values: '0+8x30'
      - series: 'cvp_safety_violations_total{job="cvp-server", instance="a:9400", kind="non_finite", profile="demo-cell", policy="reject"}'
        values: '0x15 1x15'
    promql_expr_test:
      - expr: job_profile:cvp_safety_clipped:ratio_rate5m
        eval_time: 20m
        exp_samples:
          - labels: 'job_profile:cvp_safety_clipped:ratio_rate5m{job="cvp-server", profile="lab"}'
            value: 0.2
          - labels: 'job_profile:cvp_safety_clipped:ratio_rate5m{job="cvp-server", profile="demo-cell"}'
            value: 0
    alert_rule_test:
      - alertname: CvpSafetyRejectionsHigh
        eval_time: 20m
        exp_alerts:
          - exp_labels: {severity: warning, job: cvp-server, profile: demo-cell}
            exp_annotations:
              summary: "10% of plans rejected by safety profile demo-cell"
              description: "More than 5% of the plans gated by profile demo-cell were rejected (FAILED_PRECONDITION) over 10 minutes. cvp_safety_violations_total by kind says which limit: non_finite means the model diverged; workspace or step kinds mean the bundle and the profile disagree about the cell."
      - alertname: CvpSafetyNonFiniteActions
        eval_time: 10m
        exp_alerts: []
      - alertname: CvpSafetyNonFiniteActions
        eval_time: 20m
        exp_alerts:
          - exp_labels: {severity: critical, job: cvp-server, profile: demo-cell}
            exp_annotations:
              summary: "the inverse dynamics emitted NaN/Inf actions (profile demo-cell)"
              description: "The safety gate rejected plans with non-finite actions in the last 10 minutes. The plans were not handed out; check the bundle and the device (numerical failure)."
