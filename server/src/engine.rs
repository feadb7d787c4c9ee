//! The engine: one OS thread owns the models (tch types never leave it) and runs an
//! iteration-level batching loop; requests join and leave between diffusion steps. The async
//! side talks to it through channels (`EngineHandle`).

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use cvp_planner::observation::Observation;
use cvp_planner::{
    Bundle, Device, Execution, FinishedPlan, Method, PlanSpec, PlanState, Sampler, StepReport,
    ThreadPlan,
};
use cvp_proto::v1 as pb;
use tokio::sync::{mpsc, oneshot};

use crate::error::ServiceError;
use crate::metrics as m;
use crate::validation::ValidPlanRequest;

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

/// Above this many factors a step runs the denoisers one after the other with all the threads:
/// on this project's 2-core box, overlapped over one after the other, one 3-factor request took
/// a median 0.96, 8 requests of 3 factors 1.04 (docs/benchmarks.md, "Run-to-run variation").
pub const DEFAULT_OVERLAP_MAX_FACTORS: usize = 8;

/// Hands `sampler` its thread plan: `threads` libtorch threads (default: libtorch's), and, in
/// fast execution, the denoisers overlapped in steps of at most `overlap_max_factors` factors
/// (default: 8 on the CPU with at least 2 threads, else never); in replay-exact execution,
/// `threads` lanes. Returns the plan in use.
pub fn configure_threads(
    sampler: &mut Sampler,
    threads: Option<i32>,
    overlap_max_factors: Option<usize>,
    execution: Execution,
    replay_block_factors: usize,
) -> ThreadPlan {
    let threads = threads.unwrap_or_else(tch::get_num_threads).max(1);
    let overlap_max_factors =
        overlap_max_factors.unwrap_or(if sampler.bundle.device == Device::Cpu && threads >= 2 {
            DEFAULT_OVERLAP_MAX_FACTORS
        } else {
            0
        });
    sampler.share_threads(ThreadPlan {
        threads,
        overlap_max_factors,
        execution,
        replay_block_factors,
    })
}

/// What the engine sends back for one request: progress..., then exactly one `Done` or `Failed`.
#[derive(Debug)]
pub enum EngineEvent {
    Started,
    Progress(pb::Progress),
    Preview(pb::Preview),
    Done(Box<pb::PlanResult>),
    Failed(ServiceError),
}

pub struct Job {
    pub request: ValidPlanRequest,
    pub accepted_at: Instant,
    pub deadline: Option<Instant>,
    pub events: mpsc::UnboundedSender<EngineEvent>,
    pub span: tracing::Span,
}

impl Job {
    fn fail(&self, e: ServiceError) {
        let _ = self.events.send(EngineEvent::Failed(e));
    }
    fn expired(&self, now: Instant) -> Option<ServiceError> {
        let d = self.deadline?;
        (now >= d).then(|| ServiceError::DeadlineExceeded {
            elapsed_ms: now.duration_since(self.accepted_at).as_millis(),
            deadline_ms: d.duration_since(self.accepted_at).as_millis(),
        })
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

/// A started engine (`start`).
pub struct Started {
    pub handle: EngineHandle,
    /// The warm-up's findings once the engine is ready, or the load error.
    pub ready: oneshot::Receiver<anyhow::Result<WarmUp>>,
    /// Resolves (with an error: nothing is ever sent) when the engine thread ends, which before
    /// every handle is dropped means it failed.
    pub exited: oneshot::Receiver<()>,
    pub thread: std::thread::JoinHandle<()>,
}

/// Starts the engine thread: it loads the bundle, warms every module up at the batch sizes it
/// will use, then reports ready (or the load error) through `Started::ready`.
pub fn start(config: EngineConfig) -> Started {
    let (tx, rx) = mpsc::unbounded_channel();
    let (ready_tx, ready_rx) = oneshot::channel();
    let (alive, exited) = oneshot::channel::<()>();
    let abort = Arc::new(AtomicBool::new(false));
    let aborted = abort.clone();
    let thread = std::thread::Builder::new()
        .name("cvp-engine".into())
        .spawn(move || {
            let _alive = alive; // dropped when this thread ends, however it ends
                                // Before the bundle's first forward (its load validates each module).
            cvp_planner::configure_thread(config.threads.unwrap_or_else(tch::get_num_threads));
            let loaded = Bundle::load(&config.bundle, config.device)
                .map(Sampler::new)
                .map(|mut s| {
                    let plan = configure_threads(
                        &mut s,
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
                    s
                })
                .and_then(|s| {
                    let report = warm_up(&s, config.max_batch_factors)?;
                    Ok((s, report))
                });
            match loaded {
                Ok((sampler, report)) => {
                    let _ = ready_tx.send(Ok(report));
                    let replay_exact = report.replay_exact();
                    let memory = DeviceMemory::new(config.device);
                    Engine {
                        memory,
                        sampler,
                        rx,
                        abort: aborted,
                        config,
                        pending: VecDeque::new(),
                        active: Vec::new(),
                        replay_exact,
                    }
                    .run();
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(anyhow::anyhow!("{e}")));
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

/// What the warm-up found out about the device.
#[derive(Debug, Clone, Copy)]
pub struct WarmUp {
    /// The start-up check of `execution` passed (`Sampler::denoiser_is_batch_invariant`).
    pub batch_invariant: bool,
    /// The thread plan's `overlap_max_factors` (0: the denoisers never overlap).
    pub overlap_max_factors: usize,
    pub execution: Execution,
    /// The replay-exact blocks in use (0: one call per request, also after a failed check).
    pub replay_block_factors: usize,
}

impl WarmUp {
    /// Whether every plan is replay-exact: the execution guarantees it and its check passed.
    pub fn replay_exact(&self) -> bool {
        self.execution == Execution::ReplayExact && self.batch_invariant
    }
}

/// One forward/backward of every module at the batch sizes it will see (the encoder on a
/// start/goal pair, the denoisers at 1 and `max_batch_factors` factors), so the first real
/// request is not slow (allocator and kernel caches warm), and the batch-invariance check.
fn warm_up(sampler: &Sampler, max_batch_factors: usize) -> cvp_planner::Result<WarmUp> {
    // A start/goal pair, as admission encodes it (one call per request).
    let observation = match &sampler.bundle.tokenizer {
        Some(tok) => Observation::Pixels {
            height: tok.input_height,
            width: tok.input_width,
            chw: vec![0.0; (3 * tok.input_height * tok.input_width) as usize],
        },
        None => {
            let numel: i64 = sampler.bundle.latent_shape().iter().product();
            Observation::Latent(vec![0.0; numel as usize])
        }
    };
    let latents = sampler.encode(&[&observation, &observation])?;
    let spec = |method, factors| PlanSpec {
        method,
        factors,
        sampling_steps: 2,
        guidance_weight: 0.6,
        discount: 0.6,
        seed: 0,
    };
    let guided = Method::Compositional(cvp_planner::MessagePassing::SyncAsync);
    for factors in [1, max_batch_factors.max(1)] {
        let mut a = sampler.start(
            spec(guided, factors),
            latents[0].shallow_clone(),
            latents[1].shallow_clone(),
        )?;
        let mut b = sampler.start(
            spec(Method::Unguided, factors),
            latents[0].shallow_clone(),
            latents[1].shallow_clone(),
        )?;
        sampler.step(&mut [&mut a])?;
        sampler.step(&mut [&mut b])?;
        sampler.finish(&[&a], &[sampler.bundle.tokenizer.is_some()])?;
    }
    let batch_invariant = sampler.denoiser_is_batch_invariant(max_batch_factors.max(1))?;
    Ok(WarmUp {
        batch_invariant,
        overlap_max_factors: sampler.thread_plan().map_or(0, |p| p.overlap_max_factors),
        execution: sampler.execution(),
        replay_block_factors: (sampler.thread_plan())
            .filter(|p| p.execution == Execution::ReplayExact)
            .map_or(0, |p| p.replay_block_factors),
    })
}

struct Active {
    job: Job,
    state: PlanState,
    admitted_at: Instant,
    encode_seconds: f64,
    sent_progress: bool,
}

struct Engine {
    sampler: Sampler,
    rx: mpsc::UnboundedReceiver<Job>,
    abort: Arc<AtomicBool>,
    config: EngineConfig,
    pending: VecDeque<Job>,
    active: Vec<Active>,
    memory: Option<DeviceMemory>,
    /// `WarmUp::replay_exact`, reported in every plan's stats.
    replay_exact: bool,
}

/// `cvp_device_memory_used_bytes` from NVML (loaded at run time; absent on CPU-only machines).
struct DeviceMemory {
    nvml: nvml_wrapper::Nvml,
    index: u32,
    label: String,
    last: Instant,
}

impl DeviceMemory {
    fn new(device: Device) -> Option<Self> {
        let Device::Cuda(i) = device else { return None };
        match nvml_wrapper::Nvml::init() {
            Ok(nvml) => Some(Self {
                nvml,
                index: i as u32,
                label: format!("cuda:{i}"),
                last: Instant::now() - Duration::from_secs(60),
            }),
            Err(e) => {
                tracing::warn!(error = %e, "NVML unavailable: no cvp_device_memory_used_bytes");
                None
            }
        }
    }

    fn update(&mut self) {
        if self.last.elapsed() < Duration::from_secs(1) {
            return;
        }
        self.last = Instant::now();
        if let Ok(info) = self
            .nvml
            .device_by_index(self.index)
            .and_then(|d| d.memory_info())
        {
            metrics::gauge!(m::DEVICE_MEMORY, "device" => self.label.clone()).set(info.used as f64);
        }
    }
}

impl Engine {
    fn run(mut self) {
        loop {
            if self.active.is_empty() && self.pending.is_empty() {
                match self.rx.blocking_recv() {
                    Some(job) => self.pending.push_back(job),
                    None => return, // every handle dropped: shut down
                }
            }
            while let Ok(job) = self.rx.try_recv() {
                self.pending.push_back(job);
            }
            if self.abort.load(Ordering::SeqCst) {
                self.fail_all(|| {
                    ServiceError::Unavailable(
                        "the server stopped: its drain grace period ended before this plan finished"
                            .into(),
                    )
                });
            }
            // A panic in a tensor op (e.g. the device out of memory) fails the requests of that
            // batch, not the server.
            let iteration = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                self.iterate();
            }));
            if let Err(panic) = iteration {
                let what = cvp_planner::panic_message(panic.as_ref());
                tracing::error!(error = %what, requests = self.active.len(), "the engine panicked; failing the requests of its batch");
                self.fail_active(|| {
                    ServiceError::Internal(format!(
                        "the engine failed in this request's batch: {what}"
                    ))
                });
            }
            metrics::gauge!(m::ACTIVE_REQUESTS).set(self.active.len() as f64);
            if let Some(mem) = &mut self.memory {
                mem.update();
            }
        }
    }

    /// One iteration: requests leave, join, and the batch takes a step. A request the
    /// iteration holds when it panics (being admitted or finished) drops its event sender, which
    /// its stream reports as an INTERNAL error; those in `active` are failed by `run`.
    fn iterate(&mut self) {
        self.drop_gone(Instant::now());
        self.admit();
        if !self.active.is_empty() {
            self.step();
        }
    }

    fn dequeued(&self, n: usize) {
        metrics::gauge!(m::QUEUE_DEPTH).decrement(n as f64);
    }

    /// Fails every queued and running request.
    fn fail_all(&mut self, error: impl Fn() -> ServiceError) {
        self.dequeued(self.pending.len());
        for job in self.pending.drain(..) {
            job.fail(error());
        }
        self.fail_active(error);
    }

    /// Fails the running requests (the batch), and puts the sampler back in its idle state.
    fn fail_active(&mut self, error: impl Fn() -> ServiceError) {
        for a in self.active.drain(..) {
            a.job.fail(error());
        }
        self.sampler.recover();
    }

    /// Skips requests whose client went away (receiver closed) and fails expired ones.
    fn drop_gone(&mut self, now: Instant) {
        let before = self.pending.len();
        self.pending.retain(|job| {
            if job.events.is_closed() {
                return false;
            }
            if let Some(e) = job.expired(now) {
                job.fail(e);
                return false;
            }
            true
        });
        self.dequeued(before - self.pending.len());
        self.active.retain(|a| {
            if a.job.events.is_closed() {
                tracing::debug!(parent: &a.job.span, "client gone; leaving the batch");
                return false;
            }
            if let Some(e) = a.job.expired(now) {
                a.job.fail(e);
                return false;
            }
            true
        });
    }

    /// Moves queued requests into the batch while the factor budget allows (FIFO), encoding
    /// their start/goal observations in one tokenizer call.
    fn admit(&mut self) {
        let mut budget = self
            .config
            .max_batch_factors
            .saturating_sub(self.active.iter().map(|a| a.state.factors()).sum());
        let mut jobs = Vec::new();
        while let Some(job) = self.pending.front() {
            let f = job.request.spec.factors;
            if f <= budget || (self.active.is_empty() && jobs.is_empty()) {
                budget = budget.saturating_sub(f);
                jobs.push(self.pending.pop_front().unwrap());
            } else {
                break;
            }
        }
        if jobs.is_empty() {
            return;
        }
        self.dequeued(jobs.len());
        for job in jobs {
            // One encoder call per request (its start and goal): convolutions are not
            // batch-invariant, and a request's latents must not depend on what arrived with it.
            let t0 = Instant::now();
            let latents = self
                .sampler
                .encode(&[&job.request.start, &job.request.goal]);
            let encode_seconds = t0.elapsed().as_secs_f64();
            let state = latents.and_then(|latents| {
                let mut latents = latents.into_iter();
                let (s, g) = (latents.next().unwrap(), latents.next().unwrap());
                self.sampler.start(job.request.spec.clone(), s, g)
            });
            let state = match state {
                Ok(state) => state,
                Err(e) => {
                    job.fail(e.into());
                    continue;
                }
            };
            metrics::histogram!(m::QUEUE_DURATION)
                .record(t0.duration_since(job.accepted_at).as_secs_f64());
            let _ = job.events.send(EngineEvent::Started);
            self.active.push(Active {
                job,
                state,
                admitted_at: t0,
                encode_seconds,
                sent_progress: false,
            });
        }
    }

    fn step(&mut self) {
        #[cfg(test)]
        tests::inject_panic(self.active.iter().map(|a| a.state.spec.seed));
        let step_span = tracing::debug_span!("batch_step", requests = self.active.len());
        for a in &self.active {
            step_span.follows_from(a.job.span.id());
        }
        let _enter = step_span.enter();
        let t0 = Instant::now();
        let mut states: Vec<&mut PlanState> =
            self.active.iter_mut().map(|a| &mut a.state).collect();
        let result = self.sampler.step(&mut states);
        let (reports, timings) = match result {
            Ok(r) => r,
            Err(e) => {
                tracing::error!(error = %e, "batched step failed; failing every request in the batch");
                self.fail_active(|| {
                    ServiceError::Internal(format!("batched model call failed: {e}"))
                });
                return;
            }
        };
        metrics::histogram!(m::STEP_DURATION).record(t0.elapsed().as_secs_f64());
        metrics::histogram!(m::FORWARD, "model" => "ema").record(timings.ema_forward.as_secs_f64());
        if !timings.online_forward.is_zero() {
            metrics::histogram!(m::FORWARD, "model" => "online")
                .record(timings.online_forward.as_secs_f64());
        }
        if !timings.backward.is_zero() {
            metrics::histogram!(m::BACKWARD).record(timings.backward.as_secs_f64());
        }
        metrics::histogram!(m::BATCH_FACTORS).record(timings.factors as f64);
        metrics::histogram!(m::BATCH_REQUESTS).record(timings.requests as f64);

        let mut keep = Vec::with_capacity(self.active.len());
        let mut finished = Vec::new();
        for (mut a, report) in self.active.drain(..).zip(reports) {
            match report {
                Err(e) => {
                    tracing::warn!(parent: &a.job.span, error = %e, "request failed");
                    a.job.fail(e.into());
                }
                Ok(r) => {
                    let k = a.job.request.preview_every;
                    if k > 0 && r.step % k == 0 && r.step < r.total_steps {
                        if let Some(p) = preview(&self.sampler, &a.state, &r) {
                            let _ = a.job.events.send(EngineEvent::Preview(p));
                        }
                    }
                    let k = a.job.request.progress_every;
                    if k > 0 && (r.step % k == 0 || r.step == r.total_steps) {
                        let _ = a.job.events.send(EngineEvent::Progress(progress(&r)));
                        if !a.sent_progress {
                            a.sent_progress = true;
                            metrics::histogram!(m::FIRST_PROGRESS)
                                .record(a.job.accepted_at.elapsed().as_secs_f64());
                        }
                    }
                    if a.state.is_done() {
                        finished.push(a);
                    } else {
                        keep.push(a);
                    }
                }
            }
        }
        self.active = keep;
        if !finished.is_empty() {
            self.finish(finished);
        }
    }

    fn finish(&mut self, finished: Vec<Active>) {
        let states: Vec<&PlanState> = finished.iter().map(|a| &a.state).collect();
        let decode: Vec<bool> = finished
            .iter()
            .map(|a| a.job.request.return_frames)
            .collect();
        let outcome = self.sampler.finish(&states, &decode);
        #[cfg(test)]
        let outcome = tests::inject_finish_failure(&states, outcome);
        match outcome {
            // One request's failure (decoding its frames, say) fails that request only: the
            // others finish again one by one (their frames then decoded alone).
            Err(e) if finished.len() > 1 => {
                tracing::warn!(error = %e, requests = finished.len(), "batched finish failed; finishing each plan alone");
                for a in finished {
                    self.finish(vec![a]);
                }
            }
            Err(e) => {
                for a in &finished {
                    a.job.fail(ServiceError::Internal(format!(
                        "finishing the plan failed: {e}"
                    )));
                }
            }
            Ok(plans) => {
                for (a, plan) in finished.into_iter().zip(plans) {
                    let result = plan_result(&self.sampler, &a, plan, self.replay_exact);
                    metrics::histogram!(m::FINAL_BOUNDARY_RESIDUAL, "method" => a.state.spec.method.label())
                        .record(result.stats.as_ref().map(|s| s.boundary_residual as f64).unwrap_or(0.0));
                    let _ = a.job.events.send(EngineEvent::Done(Box::new(result)));
                }
            }
        }
    }
}

fn progress(r: &StepReport) -> pb::Progress {
    pb::Progress {
        step: r.step as u32,
        total_steps: r.total_steps as u32,
        timestep: r.timestep as i32,
        boundary_residual: r.boundary_residual as f32,
        loss: r.loss as f32,
    }
}

pub fn to_proto_tensor(t: &tch::Tensor) -> pb::Tensor {
    let t = t
        .to_device(Device::Cpu)
        .to_kind(tch::Kind::Float)
        .contiguous();
    let mut data = vec![0f32; t.numel()];
    t.copy_data(&mut data, t.numel());
    pb::Tensor {
        shape: t.size(),
        data,
    }
}

fn preview(sampler: &Sampler, state: &PlanState, r: &StepReport) -> Option<pb::Preview> {
    let tweedie = state.merged_tweedie()?;
    let frames_png = sampler.decode_frames(&tweedie).unwrap_or_default();
    Some(pb::Preview {
        step: r.step as u32,
        latent_plan: Some(to_proto_tensor(&tweedie)),
        frames_png,
    })
}

fn plan_result(
    sampler: &Sampler,
    a: &Active,
    plan: FinishedPlan,
    replay_exact: bool,
) -> pb::PlanResult {
    let spec = &a.state.spec;
    let rate = sampler.bundle.inverse_dynamics.control_rate_hz;
    let sampling_seconds = a.admitted_at.elapsed().as_secs_f64()
        - a.encode_seconds
        - plan.decode_seconds
        - plan.inverse_dynamics_seconds;
    let (method, message_passing) = crate::service::method_to_proto(spec.method);
    pb::PlanResult {
        request_id: a.job.request.request_id.clone(),
        actions: plan
            .actions
            .into_iter()
            .enumerate()
            .map(|(k, values)| pb::Action {
                time_s: k as f64 / rate,
                values,
            })
            .collect(),
        action_layout: sampler.bundle.inverse_dynamics.action_layout.clone(),
        frames_png: plan.frames_png,
        latent_plan: Some(to_proto_tensor(&plan.latent_plan)),
        stats: Some(pb::PlanStats {
            queue_seconds: a
                .admitted_at
                .duration_since(a.job.accepted_at)
                .as_secs_f64(),
            encode_seconds: a.encode_seconds,
            sampling_seconds,
            decode_seconds: plan.decode_seconds,
            inverse_dynamics_seconds: plan.inverse_dynamics_seconds,
            total_seconds: a.job.accepted_at.elapsed().as_secs_f64(),
            boundary_residual: plan.boundary_residual as f32,
            start_residual: plan.start_residual as f32,
            goal_residual: plan.goal_residual as f32,
            seed: spec.seed,
            method: method as i32,
            message_passing: message_passing as i32,
            sampling_steps: spec.sampling_steps as u32,
            factors: spec.factors as u32,
            replay_exact,
        }),
        bundle_hash: sampler.bundle.hash.clone(),
    }
}

/// Deadline from the `grpc-timeout` header, by the rule of tonic's own timer (its
/// `try_parse_grpc_timeout`, which every server call also passes through), so that the two read
/// every value alike: `<value><unit>` with the value at most 8 characters that parse as a `u64`
/// (digits, or a `+` and digits, which tonic accepts although the gRPC spec says digits) and the
/// unit one of H M S m u n; anything else is ignored by both, as if absent. Where both apply, ours
/// fires first and answers DEADLINE_EXCEEDED (`service::within_deadline`).
pub fn parse_grpc_timeout(value: &str) -> Option<Duration> {
    if !value.is_ascii() || value.is_empty() {
        return None;
    }
    let (digits, unit) = value.split_at(value.len() - 1);
    if digits.len() > 8 {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Makes the next step holding the request with this seed panic, once (keyed by seed, as
    /// tests run side by side in one process).
    static PANIC_IN_STEP_OF_SEED: std::sync::atomic::AtomicU64 =
        std::sync::atomic::AtomicU64::new(u64::MAX);

    pub(super) fn inject_panic(mut seeds: impl Iterator<Item = u64>) {
        let seed = PANIC_IN_STEP_OF_SEED.load(Ordering::SeqCst);
        if seeds.any(|s| s == seed) {
            PANIC_IN_STEP_OF_SEED.store(u64::MAX, Ordering::SeqCst);
            panic!("a panic injected by the test");
        }
    }
    /// Fails `Sampler::finish` of any batch holding the request with this seed.
    static FAIL_FINISH_OF_SEED: std::sync::atomic::AtomicU64 =
        std::sync::atomic::AtomicU64::new(u64::MAX);

    pub(super) fn inject_finish_failure<T>(
        states: &[&PlanState],
        outcome: cvp_planner::Result<T>,
    ) -> cvp_planner::Result<T> {
        let seed = FAIL_FINISH_OF_SEED.load(Ordering::SeqCst);
        match states.iter().any(|s| s.spec.seed == seed) {
            true => Err(cvp_planner::PlannerError::Device(format!(
                "an injected finish failure (seed {seed})"
            ))),
            false => outcome,
        }
    }

    fn job(seed: u64) -> (Job, mpsc::UnboundedReceiver<EngineEvent>) {
        let numel = 4 * 4 * 4; // the demo bundle's latent frame [C=4, 4, 4]
        let (events, rx) = mpsc::unbounded_channel();
        let request = ValidPlanRequest {
            request_id: format!("seed-{seed}"),
            spec: PlanSpec {
                method: Method::Compositional(cvp_planner::MessagePassing::SyncAsync),
                factors: 2,
                sampling_steps: 4,
                guidance_weight: 0.6,
                discount: 0.6,
                seed,
            },
            start: Observation::Latent(vec![-0.5; numel]),
            goal: Observation::Latent(vec![0.5; numel]),
            preview_every: 0,
            progress_every: 1,
            return_frames: false,
        };
        let job = Job {
            request,
            accepted_at: Instant::now(),
            deadline: None,
            events,
            span: tracing::Span::none(),
        };
        (job, rx)
    }

    /// The events up to and including the terminal one.
    fn terminal(rx: &mut mpsc::UnboundedReceiver<EngineEvent>) -> EngineEvent {
        loop {
            let e = rx
                .blocking_recv()
                .expect("a terminal event before the sender drops");
            if matches!(e, EngineEvent::Done(_) | EngineEvent::Failed(_)) {
                return e;
            }
        }
    }

    /// An engine on the demo bundle (the denoisers overlapped), once it is ready.
    fn demo_engine() -> (EngineHandle, std::thread::JoinHandle<()>) {
        let Started {
            handle,
            ready,
            thread,
            ..
        } = start(EngineConfig {
            bundle: PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../bundles/demo"),
            device: Device::Cpu,
            max_batch_factors: 8,
            threads: Some(2),
            overlap_max_factors: None,
            execution: Execution::Fast,
            replay_block_factors: 0,
        });
        ready.blocking_recv().unwrap().unwrap();
        (handle, thread)
    }

    #[test]
    fn a_panic_in_a_step_fails_its_batch_and_the_engine_serves_on() {
        let (engine, thread) = demo_engine();
        PANIC_IN_STEP_OF_SEED.store(1, Ordering::SeqCst);
        let (a, mut a_events) = job(1);
        engine.submit(a).unwrap();
        match terminal(&mut a_events) {
            EngineEvent::Failed(ServiceError::Internal(m)) => {
                assert!(m.contains("a panic injected by the test"), "{m}")
            }
            other => panic!("expected an INTERNAL failure, got {other:?}"),
        }
        assert!(
            a_events.blocking_recv().is_none(),
            "one terminal event, then nothing"
        );
        // The next request, overlapped denoisers and all, runs as if nothing happened.
        let (b, mut b_events) = job(2);
        engine.submit(b).unwrap();
        assert!(matches!(terminal(&mut b_events), EngineEvent::Done(_)));
        // Aborted: queued and new requests fail with UNAVAILABLE.
        engine.abort_all();
        let (c, mut c_events) = job(3);
        engine.submit(c).unwrap();
        match terminal(&mut c_events) {
            EngineEvent::Failed(e @ ServiceError::Unavailable(_)) => {
                assert!(e.to_string().contains("drain grace period"), "{e}")
            }
            other => panic!("expected UNAVAILABLE, got {other:?}"),
        }
        drop(engine);
        thread.join().unwrap();
    }

    #[test]
    fn a_failure_finishing_one_plan_fails_it_alone() {
        let (engine, thread) = demo_engine();
        FAIL_FINISH_OF_SEED.store(7, Ordering::SeqCst);
        // A long plan keeps the engine stepping, so that 7 and 8 wait for the same step
        // boundary, join together, and finish in the same step.
        let (mut long, mut long_events) = job(6);
        long.request.spec.sampling_steps = 200;
        engine.submit(long).unwrap();
        assert!(matches!(
            long_events.blocking_recv(),
            Some(EngineEvent::Started)
        ));
        let (a, mut a_events) = job(7);
        let (b, mut b_events) = job(8);
        engine.submit(a).unwrap();
        engine.submit(b).unwrap();
        match terminal(&mut a_events) {
            EngineEvent::Failed(ServiceError::Internal(m)) => {
                assert!(m.contains("an injected finish failure (seed 7)"), "{m}")
            }
            other => panic!("expected an INTERNAL failure, got {other:?}"),
        }
        assert!(matches!(terminal(&mut b_events), EngineEvent::Done(_)));
        assert!(matches!(terminal(&mut long_events), EngineEvent::Done(_)));
        FAIL_FINISH_OF_SEED.store(u64::MAX, Ordering::SeqCst);
        drop(engine);
        thread.join().unwrap();
    }

    #[test]
    fn grpc_timeout_header_parses_by_tonics_rule() {
        let secs = Duration::from_secs;
        for (value, want) in [
            // Every unit.
            ("2H", Some(secs(7200))),
            ("3M", Some(secs(180))),
            ("5S", Some(secs(5))),
            ("100m", Some(Duration::from_millis(100))),
            ("7u", Some(Duration::from_micros(7))),
            ("9n", Some(Duration::from_nanos(9))),
            ("0S", Some(secs(0))),
            // At most 8 characters of value, no overflow at the largest.
            ("99999999H", Some(secs(99_999_999 * 3600))),
            ("00000005S", Some(secs(5))),
            ("123456789S", None),
            ("18446744073709551615S", None),
            // Signs: `+` parses as a u64 (tonic's timer applies it too), `-` does not.
            ("+5S", Some(secs(5))),
            ("+0000005S", Some(secs(5))),
            ("-5S", None),
            // Junk.
            ("", None),
            ("S", None),
            ("12", None),
            ("x", None),
            ("5s", None),
            ("5 S", None),
            ("5.5S", None),
            ("0x5S", None),
            ("5é", None),
            ("5SS", None),
        ] {
            assert_eq!(parse_grpc_timeout(value), want, "grpc-timeout: {value:?}");
        }
    }
}
