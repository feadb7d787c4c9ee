//! The gRPC `Planner` service: admission (semaphore permit per response stream), validation at
//! the edge, and translation of engine events into the streamed API.

use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Instant;

use cvp_proto::v1::{self as pb, planner_server::Planner};
use futures::Stream;
use tokio::sync::{mpsc, OwnedSemaphorePermit, Semaphore};
use tonic::{Request, Response, Status};

use crate::convert;
use crate::deadline::{within_deadline, Timing};
use crate::engine::{EngineEvent, EngineHandle, Job, PreviewSlot, WarmUp};
use crate::error::ServiceError;
use crate::metrics::{self as m, Outcome};
use crate::safety::{self, SafetyRequest};
use crate::schedule::{self, Schedule};
use crate::validation::Limits;

/// What the server knows once the engine is ready: the bundle's limits and description, and the
/// warm-up's findings. Until then plans and GetModelInfo answer UNAVAILABLE.
pub struct Loaded {
    pub limits: Limits,
    /// The bundle's description; the warm-up's fields filled in.
    pub info: pb::ModelInfo,
    pub warm_up: WarmUp,
}

/// Server-wide state shared by the service, health and shutdown logic.
pub struct Shared {
    pub engine: EngineHandle,
    /// Permits = requests queued or running; past it, RESOURCE_EXHAUSTED at once.
    pub admission: Arc<Semaphore>,
    pub max_in_flight: usize,
    /// Set once the engine is ready.
    pub loaded: OnceLock<Loaded>,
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

const DRAINING: &str = "the server is draining and accepts no new plans";

/// Lives as long as the response stream: holds the admission permit and records the outcome
/// (a stream dropped before its terminal event counts as `cancelled`, or `deadline_exceeded`
/// when dropped at its deadline). Taken before validation, so that requests being validated are
/// bounded by the permits too.
struct RequestGuard {
    method: &'static str,
    timing: Timing,
    /// Handed to the engine: only those count in the request-duration histogram.
    submitted: bool,
    in_flight: Arc<AtomicUsize>,
    outcome: Option<Outcome>,
    /// The admission permit; released when the stream ends or is dropped (at its deadline too,
    /// while its image decode may still run: that holds only its decode slot).
    _permit: OwnedSemaphorePermit,
}

impl Drop for RequestGuard {
    fn drop(&mut self) {
        let outcome = self
            .outcome
            .unwrap_or(if self.timing.past_deadline(Instant::now()) {
                Outcome::DeadlineExceeded
            } else {
                Outcome::Cancelled
            });
        m::count_request(self.method, outcome);
        if self.submitted {
            metrics::histogram!(m::REQUEST_DURATION, "method" => self.method)
                .record(self.timing.arrived.elapsed().as_secs_f64());
        }
        self.in_flight.fetch_sub(1, Ordering::SeqCst);
    }
}

pub fn count_rejected(method: &'static str, e: &ServiceError) {
    m::count_request(method, e.outcome());
}

struct Accepted {
    accepted: pb::Accepted,
    events: mpsc::UnboundedReceiver<EngineEvent>,
    preview: Arc<PreviewSlot>,
    finish: Finish,
    guard: RequestGuard,
}

/// What `submit` hands back: the first event, where the engine's events come, and what the
/// finished plan needs.
type Submitted = (
    pb::Accepted,
    mpsc::UnboundedReceiver<EngineEvent>,
    Arc<PreviewSlot>,
    Finish,
);

/// What a finished plan goes through in the service: its safety gate and its schedule.
#[derive(Clone)]
struct Finish {
    gate: SafetyRequest,
    schedule: Schedule,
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
            timing,
            submitted: false,
            in_flight: s.in_flight.clone(),
            outcome: None,
            _permit: permit,
        };
        match self.submit(request, stream, &mut guard).await {
            Ok((accepted, events, preview, finish)) => Ok(Accepted {
                accepted,
                events,
                preview,
                finish,
                guard,
            }),
            Err(e) => {
                guard.outcome = Some(e.outcome());
                Err(e)
            }
        }
    }

    async fn submit(
        &self,
        request: Request<pb::PlanRequest>,
        stream: bool,
        guard: &mut RequestGuard,
    ) -> Result<Submitted, ServiceError> {
        let s = &self.shared;
        // Again after the in-flight count: a drain that started in between waits for none.
        if s.draining.load(Ordering::SeqCst) {
            return Err(ServiceError::Unavailable(DRAINING.into()));
        }
        let Some(loaded) = s.loaded.get() else {
            return Err(ServiceError::Unavailable(
                "the engine is not ready (still warming up)".into(),
            ));
        };
        let limits = loaded.limits.clone();
        let body = request.into_inner();
        // Image decoding is CPU work: keep it off the async workers. It holds its decode slot, so
        // that decodes still running after their calls were dropped (at the deadline, say) stay
        // bounded by the slots (one per core), while the admission permit goes with the call.
        let slot = s
            .decode_slots
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| ServiceError::Unavailable("the server is stopping".into()))?;
        let mut valid = tokio::task::spawn_blocking(move || {
            let _slot = slot;
            limits.validate(body)
        })
        .await
        .map_err(|e| ServiceError::Internal(format!("validation task failed: {e}")))??;
        if !stream {
            (valid.progress_every, valid.preview_every) = (0, 0);
        }
        let method = valid.spec.method.label();
        guard.method = method;
        let accepted = convert::accepted(&valid, &loaded.info, loaded.warm_up.replay_exact());
        let spec = &valid.spec;
        let span = tracing::info_span!("plan", request_id = %valid.request_id, method, factors = spec.factors, steps = spec.sampling_steps);
        span.in_scope(|| tracing::info!(seed = spec.seed, "accepted"));
        let (tx, events) = mpsc::unbounded_channel();
        let preview = Arc::new(PreviewSlot::default());
        let finish = Finish {
            gate: valid.safety.clone(),
            schedule: valid.schedule.clone(),
        };
        s.engine.submit(Job {
            request: valid,
            timing: guard.timing,
            events: tx,
            preview: preview.clone(),
            span,
        })?;
        guard.submitted = true;
        Ok((accepted, events, preview, finish))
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

/// Engine event -> API event; `None` for a preview already sent (a later one took its place).
/// A finished plan passes the safety gate here (previews carry no actions) and is scheduled.
fn to_event(
    event: EngineEvent,
    guard: &mut RequestGuard,
    loaded: &Loaded,
    preview: &PreviewSlot,
    finish: &Finish,
) -> Option<Result<pb::PlanEvent, Status>> {
    use pb::plan_event::Event;
    let event = match event {
        EngineEvent::Progress(r) => Event::Progress(convert::progress(&r)),
        EngineEvent::Preview => Event::Preview(convert::preview(preview.take()?)),
        EngineEvent::Done(mut out) => {
            let frozen = out.spec.warm.as_ref().map_or(0, |w| w.frozen_frames);
            let verdict = loaded
                .limits
                .safety
                .apply(&finish.gate, &mut out.plan.actions, frozen);
            if !safety::passes(&verdict) {
                tracing::warn!(request_id = %out.request_id, "{}", verdict.summary());
                let e = ServiceError::Unsafe(Box::new(verdict));
                guard.outcome = Some(e.outcome());
                return Some(Err(e.into()));
            }
            guard.outcome = Some(Outcome::Ok);
            Event::Result(convert::plan_result(
                *out,
                &loaded.info,
                &verdict,
                &finish.schedule,
            ))
        }
        EngineEvent::Failed(e) => {
            guard.outcome = Some(e.outcome());
            return Some(Err(e.into()));
        }
    };
    Some(Ok(pb::PlanEvent { event: Some(event) }))
}

const ENGINE_STOPPED: &str = "engine stopped before the plan finished";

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
            preview,
            finish,
            guard,
        } = within_deadline(timing, self.accept_or_log(request, timing, true)).await?;
        let first = pb::PlanEvent {
            event: Some(pb::plan_event::Event::Accepted(accepted)),
        };
        let shared = self.shared.clone();
        let stream = futures::stream::unfold(
            (Some(first), events, guard, false),
            move |(first, mut events, mut guard, done)| {
                let (shared, preview, finish) = (shared.clone(), preview.clone(), finish.clone());
                async move {
                    if let Some(f) = first {
                        return Some((Ok(f), (None, events, guard, false)));
                    }
                    if done {
                        return None;
                    }
                    let item = loop {
                        match (events.recv().await, shared.loaded.get()) {
                            (Some(e), Some(loaded)) => {
                                match to_event(e, &mut guard, loaded, &preview, &finish) {
                                    Some(item) => break item,
                                    None => continue,
                                }
                            }
                            _ => {
                                guard.outcome = Some(Outcome::Internal);
                                break Err(Status::internal(ENGINE_STOPPED));
                            }
                        }
                    };
                    let done = guard.outcome.is_some();
                    Some((item, (None, events, guard, done)))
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
                preview,
                finish,
                ..
            } = self.accept_or_log(request, timing, false).await?;
            let loaded = self.shared.loaded.get().expect("accepted, so loaded");
            while let Some(e) = events.recv().await {
                if let Some(pb::plan_event::Event::Result(r)) =
                    to_event(e, &mut guard, loaded, &preview, &finish)
                        .transpose()?
                        .and_then(|e| e.event)
                {
                    return Ok(r);
                }
            }
            guard.outcome = Some(Outcome::Internal);
            Err(Status::internal(ENGINE_STOPPED))
        };
        // Validation included: dropping `plan` at the deadline drops its guard (counted
        // `deadline_exceeded`) and its event receiver, and the engine drops the plan next step.
        within_deadline(timing, plan).await.map(Response::new)
    }

    async fn sync_clock(
        &self,
        request: Request<pb::SyncClockRequest>,
    ) -> Result<Response<pb::SyncClockReply>, Status> {
        let server_receive_ns = schedule::server_now_ns();
        Ok(Response::new(pb::SyncClockReply {
            client_send_ns: request.into_inner().client_send_ns,
            server_receive_ns,
            server_send_ns: schedule::server_now_ns(),
        }))
    }

    async fn get_model_info(
        &self,
        _: Request<pb::GetModelInfoRequest>,
    ) -> Result<Response<pb::ModelInfo>, Status> {
        // During warm-up the check's findings are unknown: UNAVAILABLE (retried), as for plans,
        // rather than placeholder values while health says NOT_SERVING.
        match self.shared.loaded.get() {
            Some(loaded) => Ok(Response::new(loaded.info.clone())),
            None => Err(ServiceError::Unavailable(
                "the server is warming up (health NOT_SERVING); retry".into(),
            )
            .into()),
        }
    }
}
