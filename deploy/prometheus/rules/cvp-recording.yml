# Recording rules for the cvp-server fleet (metric names: docs/operations.md).
# Naming: level:metric:operations. job="cvp-server" is every replica; per replica the series
# keep namespace/pod (Kubernetes) and instance (any scrape). The fills divide by the limits each
# replica exports (cvp_max_queue, cvp_max_batch_factors), so no constant here has to follow
# server.toml.
groups:
  - name: cvp.recording
    rules:
      # --- request rate -------------------------------------------------------------------
      - record: instance:cvp_requests:rate5m
        expr: sum by (job, namespace, pod, instance) (rate(cvp_requests_total[5m]))
      - record: job_method_outcome:cvp_requests:rate5m
        expr: sum by (job, method, outcome) (rate(cvp_requests_total[5m]))
      - record: job:cvp_requests:rate5m
        expr: sum by (job) (rate(cvp_requests_total[5m]))
      # Server-side failures: overload (resource_exhausted), timeouts, internal errors, drain.
      # invalid_argument, cancelled and unauthenticated are the caller's and do not count.
      - record: job:cvp_request_errors:rate5m
        expr: >-
          sum by (job) (rate(cvp_requests_total{outcome=~"internal|unavailable|deadline_exceeded|resource_exhausted"}[5m]))
          or job:cvp_requests:rate5m * 0
      - record: job:cvp_request_errors:ratio_rate5m
        expr: job:cvp_request_errors:rate5m / job:cvp_requests:rate5m

      # --- safety gate (docs/operations.md, "Action safety gate") ---------------------------
      - record: job_profile_outcome:cvp_safety_plans:rate5m
        expr: sum by (job, profile, policy, outcome) (rate(cvp_safety_plans_total[5m]))
      - record: job_kind:cvp_safety_violations:rate5m
        expr: sum by (job, kind, profile, policy) (rate(cvp_safety_violations_total[5m]))
      # Shares of gated plans that were rejected / clipped, per profile (0, not absent, for a
      # profile that never rejects / clips).
      - record: job_profile:cvp_safety_rejected:ratio_rate5m
        expr: >-
          (sum by (job, profile) (rate(cvp_safety_plans_total{outcome="rejected"}[5m]))
            or sum by (job, profile) (rate(cvp_safety_plans_total[5m])) * 0)
          / sum by (job, profile) (rate(cvp_safety_plans_total[5m]))
      - record: job_profile:cvp_safety_clipped:ratio_rate5m
        expr: >-
          (sum by (job, profile) (rate(cvp_safety_plans_total{outcome="clipped"}[5m]))
            or sum by (job, profile) (rate(cvp_safety_plans_total[5m])) * 0)
          / sum by (job, profile) (rate(cvp_safety_plans_total[5m]))

      # --- latency (accept to terminal event) ---------------------------------------------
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

      # --- queue depth --------------------------------------------------------------------
      - record: job:cvp_queue_depth:sum
        expr: sum by (job) (cvp_queue_depth)
      - record: job:cvp_queue_depth:max
        expr: max by (job) (cvp_queue_depth)
      # Fraction of the admission queue in use: depth / the replica's own max_queue, which the
      # server exports as cvp_max_queue (set after warm-up, no labels of its own). Both series
      # carry only target labels; matching on the replica's identity (instead of on every label)
      # keeps working if either side gains a label, and group_left keeps cvp_queue_depth's
      # labels (service, endpoint, node ...) on the result, as before.
      - record: instance:cvp_queue_fill:ratio
        expr: cvp_queue_depth / on (job, namespace, pod, instance) group_left cvp_max_queue

      # --- batch fill: factors per batched step / max_batch_factors (cvp_max_batch_factors) --
      - record: instance:cvp_batch_factors:avg_rate5m
        expr: >-
          sum by (job, namespace, pod, instance) (rate(cvp_batch_factors_sum[5m]))
          / sum by (job, namespace, pod, instance) (rate(cvp_batch_factors_count[5m]))
      - record: instance:cvp_batch_fill:ratio_rate5m
        expr: instance:cvp_batch_factors:avg_rate5m / on (job, namespace, pod, instance) cvp_max_batch_factors
      # Fleet batch fill: the mean over all batched steps of each step's fill, i.e. every
      # replica's factors/s divided by its own budget, summed, over the fleet's steps/s. With one
      # budget B on every replica this is exactly (mean factors per step) / B; while replicas
      # differ (a rollout changing max_batch_factors) each step still counts against the budget it
      # ran under, where dividing by max by (job) (cvp_max_batch_factors) would understate the
      # fill of the smaller-budget replicas. A replica without the gauge (a server that predates
      # it) is left out of both sums.
      - record: job:cvp_batch_fill:ratio_rate5m
        expr: >-
          sum by (job) (sum by (job, namespace, pod, instance) (rate(cvp_batch_factors_sum[5m]))
          / on (job, namespace, pod, instance) cvp_max_batch_factors)
          / sum by (job) (sum by (job, namespace, pod, instance) (rate(cvp_batch_factors_count[5m]))
          and on (job, namespace, pod, instance) cvp_max_batch_factors)
