# Alerts for the cvp-server fleet. Runbook: deploy/README.md, section "Alerts".
groups:
  - name: cvp.alerts
    rules:
      - alert: CvpReplicaDown
        expr: up{job="cvp-server"} == 0
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "cvp-server replica {{ $labels.instance }} is not being scraped"
          description: "Prometheus has failed to scrape {{ $labels.namespace }}/{{ $labels.pod }} ({{ $labels.instance }}) for 2 minutes; the replica is down or its metrics port is unreachable."
      - alert: CvpFleetDown
        expr: absent(up{job="cvp-server"} == 1)
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "No cvp-server replica is up"
          description: "No target of job cvp-server has been scraped successfully for 5 minutes: planning is unavailable."
      - alert: CvpLatencyP95High
        # Target: p95 of a whole plan below 60 s (5 factors x 300 steps is about 30 s on an L40S).
        expr: job_method:cvp_request_duration_seconds:p95_5m > 60
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "cvp p95 plan latency {{ $value | humanizeDuration }} (method {{ $labels.method }})"
          description: "The 95th percentile of cvp_request_duration_seconds has been above the 60 s target for 10 minutes. Check queue depth and batch fill; scale out if the queue is long."
      - alert: CvpErrorRatioHigh
        expr: job:cvp_request_errors:ratio_rate5m > 0.05 and on (job) job:cvp_requests:rate5m > 0
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of cvp plans fail on the server side"
          description: "More than 5% of finished plans ended internal, unavailable, deadline_exceeded or resource_exhausted over the last 10 minutes."
      - alert: CvpQueueSaturated
        expr: instance:cvp_queue_fill:ratio > 0.8
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "cvp-server {{ $labels.instance }} queue {{ $value | humanizePercentage }} full"
          description: "cvp_queue_depth has stayed above 80% of max_queue for 5 minutes; new plans will soon be refused with RESOURCE_EXHAUSTED. The HPA should be adding replicas: check it and the GPU pool."
      - alert: CvpSafetyRejectionsHigh
        # The gate stops plans the cell's limits forbid; many of them mean a model or a profile
        # is wrong for the cell (runbook: deploy/README.md, "Alerts").
        expr: job_profile:cvp_safety_rejected:ratio_rate5m > 0.05
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of plans rejected by safety profile {{ $labels.profile }}"
          description: "More than 5% of the plans gated by profile {{ $labels.profile }} were rejected (FAILED_PRECONDITION) over 10 minutes. cvp_safety_violations_total by kind says which limit: non_finite means the model diverged; workspace or step kinds mean the bundle and the profile disagree about the cell."
      - alert: CvpSafetyNonFiniteActions
        # A NaN/Inf action is never handed out, but it means the inverse dynamics diverged.
        expr: sum by (job, profile) (increase(cvp_safety_violations_total{kind="non_finite"}[10m])) > 0
        labels:
          severity: critical
        annotations:
          summary: "the inverse dynamics emitted NaN/Inf actions (profile {{ $labels.profile }})"
          description: "The safety gate rejected plans with non-finite actions in the last 10 minutes. The plans were not handed out; check the bundle and the device (numerical failure)."
      - alert: CvpNotBatchInvariant
        # Set once, after warm-up (absent before): 0 = the start-up check found the denoiser's
        # output depends on the batch. Expected on CUDA (cuBLAS picks kernels by shape), hence
        # info; on the CPU it means MKL's strict reproducibility mode is off.
        expr: cvp_batch_invariant == 0
        for: 5m
        labels:
          severity: info
        annotations:
          summary: "cvp-server {{ $labels.instance }} is not batch-invariant"
          description: "The start-up check of {{ $labels.namespace }}/{{ $labels.pod }} ({{ $labels.instance }}) found the denoiser batch-dependent (cvp_batch_invariant = 0): a plan run in a batch can differ in the last bits from the same plan run alone. On CUDA this is expected. On the CPU check that MKL_CBWR is unset or AUTO,STRICT in the container environment. See docs/sampler.md, \"Batch invariance on the device\"."
