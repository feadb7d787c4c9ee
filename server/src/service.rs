//! The gRPC `Planner` service: admission (semaphore permit per response stream), validation at
//! the edge, and translation of engine events into the streamed API.

use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use cvp_planner::{MessagePassing, Method};
use cvp_proto::v1::{self as pb, planner_server::Planner};
use futures::Stream;
use tokio::sync::{mpsc, OwnedSemaphorePermit, Semaphore};
use tonic::{Request, Response, Status};

use crate::engine::{parse_grpc_timeout, EngineEvent, EngineHandle, Job, WarmUp};
use crate::error::ServiceError;
use crate::metrics as m;
use crate::validation::Limits;

pub fn method_to_proto(method: Method) -> (pb::Method, pb::MessagePassing) {
    match method {
        Method::Compositional(mp) => (
            pb::Method::Compositional,
            match mp {
                MessagePassing::SyncAsync => pb::MessagePassing::SyncAsync,
                MessagePassing::Sync => pb::MessagePassing::Sync,
                MessagePassing::Async => pb::MessagePassing::Async,
            },
        ),
        Method::DiffCollage => (pb::Method::Diffcollage, pb::MessagePassing::Unspecified),
        Method::Unguided => (pb::Method::Unguided, pb::MessagePassing::Unspecified),
    }
}

/// Server-wide state shared by the service, health and shutdown logic.
pub struct Shared {
    pub engine: EngineHandle,
    pub limits: Limits,
    pub info: pb::ModelInfo,
    /// Permits = requests queued or running; past it, RESOURCE_EXHAUSTED at once.
    pub admission: Arc<Semaphore>,
    pub max_in_flight: usize,
    /// What the warm-up found, once it is done (the engine is ready); reported in GetModelInfo.
    pub warm_up: std::sync::OnceLock<WarmUp>,
    pub draining: AtomicBool,
    pub in_flight: Arc<AtomicUsize>,
    /// Validations (image decodes) running at once: one per core. Their memory is bounded per
    /// decode (`observation::decode_image`, `observation::resize`), so this bounds it in all,
    /// whatever `--max-queue` admits; a request waits here under its deadline.
    pub decode_slots: Arc<Semaphore>,
}

#[derive(Clone)]
pub struct PlannerService {
    pub shared: Arc<Shared>,
}

/// When a request's headers arrived, stamped by the interceptor (`lib.rs`) before its body is
/// read: the start of its deadline, as tonic's own `grpc-timeout` timer.
#[derive(Debug, Clone, Copy)]
pub struct Arrived(pub Instant);

/// A call still in its handler (all of `PlanOnce`, a `Plan` until its response) answers
/// DEADLINE_EXCEEDED this long before the client's deadline: at the deadline itself tonic's own
/// timer drops the call with CANCELLED ("Timeout expired").
const DEADLINE_MARGIN: Duration = Duration::from_millis(5);

const DRAINING: &str = "the server is draining and accepts no new plans";

/// When a request arrived and its deadline (`grpc-timeout` from then; one too far to represent
/// is none), read once per call by its handler.
#[derive(Debug, Clone, Copy)]
struct Timing {
    arrived: Instant,
    deadline: Option<Instant>,
}

impl Timing {
    fn of(request: &Request<pb::PlanRequest>) -> Self {
        let arrived = request
            .extensions()
            .get::<Arrived>()
            .map_or_else(Instant::now, |a| a.0);
        let deadline = request
            .metadata()
            .get("grpc-timeout")
            .and_then(|v| v.to_str().ok())
            .and_then(parse_grpc_timeout)
            .and_then(|d| arrived.checked_add(d));
        Self { arrived, deadline }
    }
}

/// Lives as long as the response stream: holds the admission permit and records the outcome
/// (a stream dropped before its terminal event counts as `cancelled`, or `deadline_exceeded`
/// when dropped at its deadline). Taken before validation, so that requests being validated are
/// bounded by the permits too.
struct RequestGuard {
    method: &'static str,
    accepted_at: Instant,
    deadline: Option<Instant>,
    /// Handed to the engine: only those count in the request-duration histogram.
    submitted: bool,
    in_flight: Arc<AtomicUsize>,
    outcome: Option<&'static str>,
    /// Shared with the request's image decode, which outlives a dropped call.
    permit: Arc<OwnedSemaphorePermit>,
}

impl Drop for RequestGuard {
    fn drop(&mut self) {
        let past_deadline = self
            .deadline
            .is_some_and(|d| Instant::now() + DEADLINE_MARGIN >= d);
        let outcome = self.outcome.unwrap_or(if past_deadline {
            "deadline_exceeded"
        } else {
            "cancelled"
        });
        metrics::counter!(m::REQUESTS, "method" => self.method, "outcome" => outcome).increment(1);
        if self.submitted {
            metrics::histogram!(m::REQUEST_DURATION, "method" => self.method)
                .record(self.accepted_at.elapsed().as_secs_f64());
        }
        self.in_flight.fetch_sub(1, Ordering::SeqCst);
    }
}

pub fn count_rejected(method: &'static str, e: &ServiceError) {
    metrics::counter!(m::REQUESTS, "method" => method, "outcome" => e.error_type()).increment(1);
}

struct Accepted {
    accepted: pb::Accepted,
    events: mpsc::UnboundedReceiver<EngineEvent>,
    guard: RequestGuard,
}

impl PlannerService {
    /// Admission (a draining server says UNAVAILABLE; a permit at once, or RESOURCE_EXHAUSTED),
    /// then the server's state, validation and submission to the engine. Every rejection is
    /// counted once: by its guard, or here when there is no permit.
    /// `stream`: whether the caller streams events; `PlanOnce` does not, so its plan sends none.
    async fn accept(
        &self,
        request: Request<pb::PlanRequest>,
        timing: Timing,
        stream: bool,
    ) -> Result<Accepted, ServiceError> {
        let s = &self.shared;
        if s.draining.load(Ordering::SeqCst) {
            // Before the permit: a client fails over on UNAVAILABLE, not on a full queue.
            let e = ServiceError::Unavailable(DRAINING.into());
            count_rejected("unknown", &e);
            return Err(e);
        }
        let Ok(permit) = s.admission.clone().try_acquire_owned() else {
            let e = ServiceError::ResourceExhausted(format!(
                "{} plan requests queued, running or being validated, limit {}; retry later",
                s.max_in_flight, s.max_in_flight
            ));
            count_rejected("unknown", &e);
            return Err(e);
        };
        // Counted before the drain is checked, so that a drain that starts now waits for it.
        s.in_flight.fetch_add(1, Ordering::SeqCst);
        let mut guard = RequestGuard {
            method: "unknown",
            accepted_at: timing.arrived,
            deadline: timing.deadline,
            submitted: false,
            in_flight: s.in_flight.clone(),
            outcome: None,
            permit: Arc::new(permit),
        };
        match self.submit(request, stream, &mut guard).await {
            Ok((accepted, events)) => Ok(Accepted {
                accepted,
                events,
                guard,
            }),
            Err(e) => {
                guard.outcome = Some(e.error_type());
                Err(e)
            }
        }
    }

    async fn submit(
        &self,
        request: Request<pb::PlanRequest>,
        stream: bool,
        guard: &mut RequestGuard,
    ) -> Result<(pb::Accepted, mpsc::UnboundedReceiver<EngineEvent>), ServiceError> {
        let s = &self.shared;
        // Again after the in-flight count: a drain that started in between waits for none.
        if s.draining.load(Ordering::SeqCst) {
            return Err(ServiceError::Unavailable(DRAINING.into()));
        }
        if s.warm_up.get().is_none() {
            return Err(ServiceError::Unavailable(
                "the engine is not ready (still warming up)".into(),
            ));
        }
        let limits = s.limits.clone();
        let body = request.into_inner();
        // Image decoding is CPU work: keep it off the async workers. It holds the permit too, so
        // that a call dropped meanwhile does not free its slot while the decode still runs.
        let permit = guard.permit.clone();
        let slot = s
            .decode_slots
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| ServiceError::Unavailable("the server is stopping".into()))?;
        let mut valid = tokio::task::spawn_blocking(move || {
            let _held = (permit, slot);
            limits.validate(body)
        })
        .await
        .map_err(|e| ServiceError::Internal(format!("validation task failed: {e}")))??;
        if !stream {
            (valid.progress_every, valid.preview_every) = (0, 0);
        }
        let method = valid.spec.method.label();
        guard.method = method;

        let spec = &valid.spec;
        let (pm, pmp) = method_to_proto(spec.method);
        let clip = s.info.clip_frames as usize;
        let accepted = pb::Accepted {
            request_id: valid.request_id.clone(),
            options: Some(pb::ResolvedOptions {
                method: pm as i32,
                message_passing: pmp as i32,
                factors: spec.factors as u32,
                sampling_steps: spec.sampling_steps as u32,
                guidance_weight: spec.guidance_weight as f32,
                discount: spec.discount as f32,
                seed: spec.seed,
                preview_every: valid.preview_every as u32,
                progress_every: Some(valid.progress_every as u32),
                return_frames: valid.return_frames,
            }),
            bundle_name: s.info.bundle_name.clone(),
            bundle_hash: s.info.bundle_hash.clone(),
            merged_frames: spec.merged_frames(clip) as u32,
            action_count: (spec.merged_frames(clip) - 1) as u32,
            replay_exact: s.warm_up.get().is_some_and(WarmUp::replay_exact),
        };
        let span = tracing::info_span!("plan", request_id = %valid.request_id, method, factors = spec.factors, steps = spec.sampling_steps);
        span.in_scope(|| tracing::info!(seed = spec.seed, "accepted"));
        let (tx, events) = mpsc::unbounded_channel();
        s.engine.submit(Job {
            request: valid,
            accepted_at: guard.accepted_at,
            deadline: guard.deadline,
            events: tx,
            span,
        })?;
        guard.submitted = true;
        Ok((accepted, events))
    }

    async fn accept_or_log(
        &self,
        request: Request<pb::PlanRequest>,
        timing: Timing,
        stream: bool,
    ) -> Result<Accepted, Status> {
        self.accept(request, timing, stream).await.map_err(|e| {
            tracing::info!(error = %e, "plan request rejected");
            Status::from(e)
        })
    }
}

/// `work` (a handler's part before its response), answered DEADLINE_EXCEEDED just before the
/// deadline: at the deadline tonic's own timer would drop the call with CANCELLED.
async fn within_deadline<T>(
    timing: Timing,
    work: impl Future<Output = Result<T, Status>>,
) -> Result<T, Status> {
    let Timing { arrived, deadline } = timing;
    let Some(d) = deadline else {
        return work.await;
    };
    let answer_at = d.checked_sub(DEADLINE_MARGIN).unwrap_or(d);
    tokio::time::timeout_at(answer_at.into(), work)
        .await
        .unwrap_or_else(|_| {
            Err(ServiceError::DeadlineExceeded {
                elapsed_ms: arrived.elapsed().as_millis(),
                deadline_ms: d.duration_since(arrived).as_millis(),
            }
            .into())
        })
}

/// Engine event -> API event; `None` for events the client does not see.
fn to_event(event: EngineEvent, guard: &mut RequestGuard) -> Option<Result<pb::PlanEvent, Status>> {
    use pb::plan_event::Event;
    let event = match event {
        EngineEvent::Started => return None,
        EngineEvent::Progress(p) => Event::Progress(p),
        EngineEvent::Preview(p) => Event::Preview(p),
        EngineEvent::Done(r) => {
            guard.outcome = Some("ok");
            Event::Result(*r)
        }
        EngineEvent::Failed(e) => {
            guard.outcome = Some(e.error_type());
            return Some(Err(e.into()));
        }
    };
    Some(Ok(pb::PlanEvent { event: Some(event) }))
}

type PlanStream = Pin<Box<dyn Stream<Item = Result<pb::PlanEvent, Status>> + Send>>;

#[tonic::async_trait]
impl Planner for PlannerService {
    type PlanStream = PlanStream;

    async fn plan(
        &self,
        request: Request<pb::PlanRequest>,
    ) -> Result<Response<PlanStream>, Status> {
        let timing = Timing::of(&request);
        let Accepted {
            accepted,
            events,
            guard,
        } = within_deadline(timing, self.accept_or_log(request, timing, true)).await?;
        let first = pb::PlanEvent {
            event: Some(pb::plan_event::Event::Accepted(accepted)),
        };
        let stream = futures::stream::unfold(
            (Some(first), events, guard, false),
            |(first, mut events, mut guard, done)| async move {
                if let Some(f) = first {
                    return Some((Ok(f), (None, events, guard, false)));
                }
                if done {
                    return None;
                }
                loop {
                    let item = match events.recv().await {
                        Some(e) => match to_event(e, &mut guard) {
                            Some(item) => item,
                            None => continue,
                        },
                        None => {
                            guard.outcome = Some("internal");
                            Err(Status::internal("engine stopped before the plan finished"))
                        }
                    };
                    let done = guard.outcome.is_some();
                    return Some((item, (None, events, guard, done)));
                }
            },
        );
        Ok(Response::new(Box::pin(stream)))
    }

    async fn plan_once(
        &self,
        request: Request<pb::PlanRequest>,
    ) -> Result<Response<pb::PlanResult>, Status> {
        let timing = Timing::of(&request);
        let plan = async {
            let Accepted {
                mut events,
                mut guard,
                ..
            } = self.accept_or_log(request, timing, false).await?;
            while let Some(e) = events.recv().await {
                match to_event(e, &mut guard) {
                    Some(Ok(pb::PlanEvent {
                        event: Some(pb::plan_event::Event::Result(r)),
                    })) => return Ok(r),
                    Some(Err(status)) => return Err(status),
                    _ => {}
                }
            }
            guard.outcome = Some("internal");
            Err(Status::internal("engine stopped before the plan finished"))
        };
        // Validation included: dropping `plan` at the deadline drops its guard (counted
        // `deadline_exceeded`) and its event receiver, and the engine drops the plan next step.
        within_deadline(timing, plan).await.map(Response::new)
    }

    async fn get_model_info(
        &self,
        _: Request<pb::GetModelInfoRequest>,
    ) -> Result<Response<pb::ModelInfo>, Status> {
        // During warm-up the check's findings are unknown: UNAVAILABLE (retried), as for plans,
        // rather than placeholder values while health says NOT_SERVING.
        let Some(warm) = self.shared.warm_up.get() else {
            return Err(ServiceError::Unavailable(
                "the server is warming up (health NOT_SERVING); retry".into(),
            )
            .into());
        };
        Ok(Response::new(pb::ModelInfo {
            batch_invariant: warm.batch_invariant,
            overlap_max_factors: warm.overlap_max_factors as u32,
            execution: warm.execution.label().into(),
            replay_block_factors: warm.replay_block_factors as u32,
            ..self.shared.info.clone()
        }))
    }
}
