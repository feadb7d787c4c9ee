//! Every metric described once, with its unit (docs/operations.md lists them).

use std::net::SocketAddr;
use std::sync::OnceLock;

use metrics::{describe_counter, describe_gauge, describe_histogram, Unit};
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder};

pub const REQUESTS: &str = "cvp_requests_total";
pub const REQUEST_DURATION: &str = "cvp_request_duration_seconds";
pub const QUEUE_DURATION: &str = "cvp_queue_duration_seconds";
pub const FIRST_PROGRESS: &str = "cvp_time_to_first_progress_seconds";
pub const STEP_DURATION: &str = "cvp_step_duration_seconds";
pub const FORWARD: &str = "cvp_denoiser_forward_seconds";
pub const BACKWARD: &str = "cvp_denoiser_backward_seconds";
pub const BATCH_FACTORS: &str = "cvp_batch_factors";
pub const BATCH_REQUESTS: &str = "cvp_batch_requests";
pub const QUEUE_DEPTH: &str = "cvp_queue_depth";
pub const ACTIVE_REQUESTS: &str = "cvp_active_requests";
pub const FINAL_BOUNDARY_RESIDUAL: &str = "cvp_final_boundary_residual";
pub const BUNDLE_INFO: &str = "cvp_bundle_info";
pub const DEVICE_MEMORY: &str = "cvp_device_memory_used_bytes";
pub const BATCH_INVARIANT: &str = "cvp_batch_invariant";
pub const MAX_BATCH_FACTORS: &str = "cvp_max_batch_factors";
pub const MAX_QUEUE: &str = "cvp_max_queue";
pub const SAFETY_VIOLATIONS: &str = "cvp_safety_violations_total";
pub const SAFETY_PLANS: &str = "cvp_safety_plans_total";

/// The `outcome` label of `cvp_requests_total`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Ok,
    InvalidArgument,
    ResourceExhausted,
    DeadlineExceeded,
    /// The client went away (or its stream was dropped) before the terminal event.
    Cancelled,
    Unavailable,
    Unauthenticated,
    /// The safety gate rejected the plan (FAILED_PRECONDITION).
    FailedPrecondition,
    Internal,
}

impl Outcome {
    pub fn label(self) -> &'static str {
        match self {
            Self::Ok => "ok",
            Self::InvalidArgument => "invalid_argument",
            Self::ResourceExhausted => "resource_exhausted",
            Self::DeadlineExceeded => "deadline_exceeded",
            Self::Cancelled => "cancelled",
            Self::Unavailable => "unavailable",
            Self::Unauthenticated => "unauthenticated",
            Self::FailedPrecondition => "failed_precondition",
            Self::Internal => "internal",
        }
    }
}

/// Counts one finished (or refused) plan request.
pub fn count_request(method: &'static str, outcome: Outcome) {
    metrics::counter!(REQUESTS, "method" => method, "outcome" => outcome.label()).increment(1);
}

/// Counts a safety verdict: the plan by outcome, and each violation by kind.
pub fn count_safety(v: &cvp_safety::Verdict) {
    let (profile, policy) = (v.profile.clone(), v.policy.label());
    metrics::counter!(SAFETY_PLANS, "profile" => profile.clone(), "policy" => policy, "outcome" => v.outcome.label())
        .increment(1);
    for x in &v.violations {
        metrics::counter!(SAFETY_VIOLATIONS, "kind" => x.kind.label(), "profile" => profile.clone(), "policy" => policy)
            .increment(1);
    }
}

fn describe() {
    describe_counter!(
        REQUESTS,
        Unit::Count,
        "Finished plan requests by method and outcome"
    );
    describe_histogram!(
        REQUEST_DURATION,
        Unit::Seconds,
        "Plan request duration, arrival (request headers) to terminal event"
    );
    describe_histogram!(
        QUEUE_DURATION,
        Unit::Seconds,
        "Time from arrival to the first engine step"
    );
    describe_histogram!(
        FIRST_PROGRESS,
        Unit::Seconds,
        "Time from arrival to the first progress event"
    );
    describe_histogram!(
        STEP_DURATION,
        Unit::Seconds,
        "One batched diffusion step over all active requests"
    );
    describe_histogram!(FORWARD, Unit::Seconds, "One batched denoiser forward");
    describe_histogram!(BACKWARD, Unit::Seconds, "One batched guidance backward");
    describe_histogram!(BATCH_FACTORS, Unit::Count, "Factors in one batched step");
    describe_histogram!(BATCH_REQUESTS, Unit::Count, "Requests in one batched step");
    describe_gauge!(QUEUE_DEPTH, Unit::Count, "Requests waiting for the engine");
    describe_gauge!(
        ACTIVE_REQUESTS,
        Unit::Count,
        "Requests in the running batch"
    );
    describe_histogram!(
        FINAL_BOUNDARY_RESIDUAL,
        "Boundary RMS disagreement of finished plans, in latent units (dimensionless)"
    );
    describe_gauge!(BUNDLE_INFO, Unit::Count, "Loaded bundle (value 1)");
    describe_gauge!(DEVICE_MEMORY, Unit::Bytes, "CUDA memory in use");
    describe_gauge!(
        BATCH_INVARIANT,
        Unit::Count,
        "1 when the start-up check found the denoiser batch-invariant on this device"
    );
    describe_gauge!(
        MAX_BATCH_FACTORS,
        Unit::Count,
        "Configured factor budget of one batch"
    );
    describe_counter!(
        SAFETY_PLANS,
        Unit::Count,
        "Finished plans through the safety gate by profile, policy and outcome (passed, annotated, clipped, rejected)"
    );
    describe_counter!(
        SAFETY_VIOLATIONS,
        Unit::Count,
        "Safety limits broken by finished plans (before clipping), by kind, profile and policy"
    );
    describe_gauge!(
        MAX_QUEUE,
        Unit::Count,
        "Configured limit of requests in flight (queued + running)"
    );
}

static INSTALLED: OnceLock<Result<(), String>> = OnceLock::new();

/// Installs the global recorder and the `/metrics` HTTP listener once per process (tests may
/// start several servers in one process; they share it). Must run inside a tokio runtime.
pub fn install(addr: Option<SocketAddr>) -> anyhow::Result<()> {
    INSTALLED
        .get_or_init(|| {
            let seconds = [
                0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0,
                120.0, 300.0,
            ];
            let counts = [1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0];
            let residual = [1e-4, 1e-3, 1e-2, 0.05, 0.1, 0.25, 0.5, 1.0, 2.0];
            let builder = PrometheusBuilder::new()
                .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), &seconds)
                .and_then(|b| {
                    b.set_buckets_for_metric(Matcher::Prefix("cvp_batch_".into()), &counts)
                })
                .and_then(|b| {
                    b.set_buckets_for_metric(
                        Matcher::Full(FINAL_BOUNDARY_RESIDUAL.into()),
                        &residual,
                    )
                })
                .map_err(|e| e.to_string())?;
            match addr {
                Some(a) => {
                    // The exporter (listener included: it registers with the runtime it is
                    // built in) lives on its own thread and runtime, so it outlives whichever
                    // runtime called install; tests start servers on short-lived runtimes.
                    let (tx, rx) = std::sync::mpsc::channel();
                    std::thread::Builder::new()
                        .name("cvp-metrics".into())
                        .spawn(move || {
                            let rt = tokio::runtime::Builder::new_current_thread()
                                .enable_all()
                                .build()
                                .expect("metrics runtime");
                            let built =
                                rt.block_on(async { builder.with_http_listener(a).build() });
                            match built {
                                Ok((recorder, exporter)) => {
                                    let _ = tx.send(Ok(recorder));
                                    if let Err(e) = rt.block_on(exporter) {
                                        tracing::error!(error = ?e, "metrics exporter stopped");
                                    }
                                }
                                Err(e) => {
                                    let _ = tx.send(Err(e.to_string()));
                                }
                            }
                        })
                        .map_err(|e| e.to_string())?;
                    let recorder = rx.recv().map_err(|e| e.to_string())??;
                    metrics::set_global_recorder(recorder).map_err(|e| e.to_string())?;
                }
                None => {
                    builder.install_recorder().map_err(|e| e.to_string())?;
                }
            }
            describe();
            Ok(())
        })
        .clone()
        .map_err(|e| anyhow::anyhow!("metrics exporter: {e}"))
}
