# Recording rules for the cvp-server fleet (metric names: docs/operations.md).
# Naming: level:metric:operations. job="cvp-server" is every replica; per replica the series
# keep namespace/pod (Kubernetes) and instance (any scrape).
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
      # Fraction of the admission queue in use; 64 = max_queue in server.toml
      # (scripts/check-deploy.sh keeps the two equal).
      - record: instance:cvp_queue_fill:ratio
        expr: cvp_queue_depth / 64

      # --- batch fill: factors per batched step / max_batch_factors (32 in server.toml) ----
      - record: instance:cvp_batch_factors:avg_rate5m
        expr: >-
          sum by (job, namespace, pod, instance) (rate(cvp_batch_factors_sum[5m]))
          / sum by (job, namespace, pod, instance) (rate(cvp_batch_factors_count[5m]))
      - record: instance:cvp_batch_fill:ratio_rate5m
        expr: instance:cvp_batch_factors:avg_rate5m / 32
      - record: job:cvp_batch_fill:ratio_rate5m
        expr: >-
          sum by (job) (rate(cvp_batch_factors_sum[5m]))
          / sum by (job) (rate(cvp_batch_factors_count[5m])) / 32
