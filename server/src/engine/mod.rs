//! The engine: one OS thread owns the models (tch types never leave it) and runs an
//! iteration-level batching loop; requests join and leave between diffusion steps. The async
//! side talks to it through channels (`EngineHandle`).
//!
//! - `scheduler`: the pending queue and the admission rule (pure, unit-tested);
//! - `worker`: the loop, generic over a `Backend` (the sampler; a fake in the tests);
//! - `backend`: that trait and its implementation by the sampler;
//! - `warm_up`: the thread plan and the start-up checks;
//! - `device_memory`: the NVML memory gauge.

mod backend;
mod device_memory;
mod scheduler;
mod warm_up;
mod worker;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use cvp_planner::observation::Observation;
use cvp_planner::{
    Bundle, Device, Execution, FinishedPlan, HostTensor, Manifest, PlanSpec, StepReport,
};
use tokio::sync::{mpsc, oneshot};

use crate::deadline::Timing;
use crate::error::ServiceError;
use crate::metrics as m;

pub use backend::Backend;
pub use warm_up::{configure_threads, WarmUp, DEFAULT_OVERLAP_MAX_FACTORS};

#[derive(Debug, Clone)]
pub struct EngineConfig {
    pub bundle: PathBuf,
    pub device: Device,
    /// Most factors stepped together; a request larger than this still runs, alone.
    pub max_batch_factors: usize,
    /// libtorch's CPU threads (None: libtorch's default), see `configure_threads`.
    pub threads: Option<i32>,
    /// `--overlap-max-factors` (None: the default, see `configure_threads`).
    pub overlap_max_factors: Option<usize>,
    /// `--execution`.
    pub execution: Execution,
    /// `--replay-block-factors`.
    pub replay_block_factors: usize,
}

/// A plan request as validated at the edge (`validation`), what the engine runs.
#[derive(Debug, Clone)]
pub struct ValidPlanRequest {
    pub request_id: String,
    pub spec: PlanSpec,
    pub start: Observation,
    pub goal: Observation,
    pub preview_every: usize,
    /// 0: no Progress events; K: after every K-th step and the last.
    pub progress_every: usize,
    pub return_frames: bool,
    /// The gate the finished plan passes (in the service; the engine only carries it).
    pub safety: crate::safety::SafetyRequest,
    /// A replan's frozen prefix: the new plan's first actions, as the previous plan had them.
    pub frozen_actions: Vec<Vec<f32>>,
    /// When its actions run (in the service; the engine only carries it).
    pub schedule: crate::schedule::Schedule,
}

/// A preview of a running plan: its merged Tweedie estimate after `step`.
#[derive(Debug)]
pub struct PlanPreview {
    pub step: usize,
    pub latent_plan: HostTensor,
    pub frames_png: Vec<Vec<u8>>,
}

/// Where a finished plan's time went, in seconds (decode and inverse dynamics are the plan's).
#[derive(Debug, Clone, Copy, Default)]
pub struct PlanTimings {
    pub queue_seconds: f64,
    pub encode_seconds: f64,
    pub sampling_seconds: f64,
    pub total_seconds: f64,
}

/// A finished plan, as it leaves the engine.
pub struct PlanOutput {
    pub request_id: String,
    pub spec: PlanSpec,
    pub plan: FinishedPlan<HostTensor>,
    pub timings: PlanTimings,
    /// `WarmUp::replay_exact` of the engine that made it.
    pub replay_exact: bool,
}

impl std::fmt::Debug for PlanOutput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PlanOutput")
            .field("request_id", &self.request_id)
            .field("actions", &self.plan.actions.len())
            .finish_non_exhaustive()
    }
}

/// The latest preview of a plan, not yet sent: a client that reads slowly makes the engine
/// replace it, never queue another (progress events and the result are never dropped).
#[derive(Debug, Default)]
pub struct PreviewSlot(std::sync::Mutex<Option<PlanPreview>>);

impl PreviewSlot {
    /// Puts `preview` in the slot; true if it was empty (the stream has been told of none).
    pub fn put(&self, preview: PlanPreview) -> bool {
        self.0
            .lock()
            .expect("preview slot")
            .replace(preview)
            .is_none()
    }

    pub fn take(&self) -> Option<PlanPreview> {
        self.0.lock().expect("preview slot").take()
    }
}

/// What the engine sends back for one request: progress..., then exactly one `Done` or `Failed`.
#[derive(Debug)]
pub enum EngineEvent {
    Progress(StepReport),
    /// A preview waits in the job's `PreviewSlot` (the latest one when the stream takes it).
    Preview,
    Done(Box<PlanOutput>),
    Failed(ServiceError),
}

pub struct Job {
    pub request: ValidPlanRequest,
    /// Arrival and deadline (from the request's headers).
    pub timing: Timing,
    pub events: mpsc::UnboundedSender<EngineEvent>,
    pub preview: Arc<PreviewSlot>,
    pub span: tracing::Span,
}

impl Job {
    fn fail(&self, e: ServiceError) {
        let _ = self.events.send(EngineEvent::Failed(e));
    }

    /// DEADLINE_EXCEEDED once `now` is past the deadline.
    fn expired(&self, now: Instant) -> Option<ServiceError> {
        (now >= self.timing.deadline?)
            .then(|| self.timing.exceeded(now))
            .flatten()
    }
}

/// Async-side handle; cheap to clone.
#[derive(Clone)]
pub struct EngineHandle {
    tx: mpsc::UnboundedSender<Job>,
    /// Set when the drain's grace period ends: the engine fails what it holds, within a step.
    abort: Arc<AtomicBool>,
}

impl EngineHandle {
    pub fn submit(&self, job: Job) -> Result<(), ServiceError> {
        metrics::gauge!(m::QUEUE_DEPTH).increment(1.0);
        self.tx.send(job).map_err(|_| {
            metrics::gauge!(m::QUEUE_DEPTH).decrement(1.0);
            ServiceError::Unavailable("the engine has stopped".into())
        })
    }

    /// Fails every queued and running plan with UNAVAILABLE (after the current step), and every
    /// plan submitted from now on.
    pub fn abort_all(&self) {
        self.abort.store(true, Ordering::SeqCst);
    }
}

/// What the engine reports once it is ready: the loaded bundle's manifest and hash (read and
/// hashed once, by `Bundle::load`) and the warm-up's findings.
pub struct Ready {
    pub manifest: Manifest,
    pub bundle_hash: String,
    pub warm_up: WarmUp,
}

/// A started engine (`start`).
pub struct Started {
    pub handle: EngineHandle,
    /// `Ready` once the engine is ready, or the load error.
    pub ready: oneshot::Receiver<anyhow::Result<Ready>>,
    /// Resolves (with an error: nothing is ever sent) when the engine thread ends, which before
    /// every handle is dropped means it failed.
    pub exited: oneshot::Receiver<()>,
    pub thread: std::thread::JoinHandle<()>,
}

/// Starts the engine thread on `make_backend`'s backend: it loads it (the bundle), warms every
/// module up at the batch sizes it will use, then reports ready (or the load error).
fn start_with<B: Backend>(
    max_batch_factors: usize,
    make_backend: impl FnOnce() -> anyhow::Result<(B, Ready)> + Send + 'static,
    memory: impl FnOnce() -> Option<device_memory::DeviceMemory> + Send + 'static,
) -> Started {
    let (tx, rx) = mpsc::unbounded_channel();
    let (ready_tx, ready_rx) = oneshot::channel();
    let (alive, exited) = oneshot::channel::<()>();
    let abort = Arc::new(AtomicBool::new(false));
    let aborted = abort.clone();
    let thread = std::thread::Builder::new()
        .name("cvp-engine".into())
        .spawn(move || {
            let _alive = alive; // dropped when this thread ends, however it ends
            match make_backend() {
                Ok((backend, ready)) => {
                    let replay_exact = ready.warm_up.replay_exact();
                    let _ = ready_tx.send(Ok(ready));
                    worker::Worker::new(backend, rx, aborted, max_batch_factors, replay_exact)
                        .with_memory(memory())
                        .run();
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                }
            }
        })
        .expect("spawn engine thread");
    Started {
        handle: EngineHandle { tx, abort },
        ready: ready_rx,
        exited,
        thread,
    }
}

/// Starts the engine thread on the bundle of `config`.
pub fn start(config: EngineConfig) -> Started {
    let device = config.device;
    start_with(
        config.max_batch_factors,
        move || {
            // Before the bundle's first forward (its load validates each module).
            cvp_planner::configure_thread(config.threads.unwrap_or_else(tch::get_num_threads));
            let bundle = Bundle::load(&config.bundle, config.device)?;
            let (manifest, bundle_hash) = (bundle.manifest.clone(), bundle.hash.clone());
            let mut sampler = cvp_planner::Sampler::new(bundle);
            let plan = configure_threads(
                &mut sampler,
                config.threads,
                config.overlap_max_factors,
                config.execution,
                config.replay_block_factors,
            );
            tracing::info!(
                threads = plan.threads,
                overlap_max_factors = plan.overlap_max_factors,
                execution = %plan.execution,
                replay_block_factors = plan.replay_block_factors,
                "libtorch threads"
            );
            let warm_up = warm_up::warm_up(&sampler, config.max_batch_factors)?;
            Ok((
                sampler,
                Ready {
                    manifest,
                    bundle_hash,
                    warm_up,
                },
            ))
        },
        move || device_memory::DeviceMemory::new(device),
    )
}
