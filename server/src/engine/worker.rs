//! The batching loop: between steps requests leave (gone, expired), join (the scheduler's
//! rule), and the batch takes one step; finished plans leave with their result.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use tokio::sync::mpsc;

use super::backend::Backend;
use super::device_memory::DeviceMemory;
use super::scheduler::{stays, Queue};
use super::{EngineEvent, Job, PlanOutput, PlanPreview, PlanTimings};
use crate::error::ServiceError;
use crate::metrics as m;

struct Active<S> {
    job: Job,
    state: S,
    admitted_at: Instant,
    encode_seconds: f64,
    sent_progress: bool,
}

pub struct Worker<B: Backend> {
    backend: B,
    rx: mpsc::UnboundedReceiver<Job>,
    abort: Arc<AtomicBool>,
    max_batch_factors: usize,
    queue: Queue,
    active: Vec<Active<B::State>>,
    memory: Option<DeviceMemory>,
    /// `WarmUp::replay_exact`, reported in every plan's stats.
    replay_exact: bool,
}

fn dequeued(n: usize) {
    metrics::gauge!(m::QUEUE_DEPTH).decrement(n as f64);
}

impl<B: Backend> Worker<B> {
    pub fn new(
        backend: B,
        rx: mpsc::UnboundedReceiver<Job>,
        abort: Arc<AtomicBool>,
        max_batch_factors: usize,
        replay_exact: bool,
    ) -> Self {
        Self {
            backend,
            rx,
            abort,
            max_batch_factors,
            queue: Queue::default(),
            active: Vec::new(),
            memory: None,
            replay_exact,
        }
    }

    pub fn with_memory(mut self, memory: Option<DeviceMemory>) -> Self {
        self.memory = memory;
        self
    }

    /// Runs until every handle is dropped.
    pub fn run(mut self) {
        loop {
            if self.active.is_empty() && self.queue.is_empty() {
                match self.rx.blocking_recv() {
                    Some(job) => self.queue.push(job),
                    None => return, // every handle dropped: shut down
                }
            }
            while let Ok(job) = self.rx.try_recv() {
                self.queue.push(job);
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
        let now = Instant::now();
        dequeued(self.queue.evict(now));
        self.active.retain(|a| stays(&a.job, now));
        self.admit();
        if !self.active.is_empty() {
            self.step();
        }
    }

    /// Fails every queued and running request.
    fn fail_all(&mut self, error: impl Fn() -> ServiceError) {
        let queued = self.queue.take_all();
        dequeued(queued.len());
        for job in queued {
            job.fail(error());
        }
        self.fail_active(error);
    }

    /// Fails the running requests (the batch), and puts the backend back in its idle state.
    fn fail_active(&mut self, error: impl Fn() -> ServiceError) {
        for a in self.active.drain(..) {
            a.job.fail(error());
        }
        self.backend.recover();
    }

    /// Moves the admissible queued requests into the batch, encoding each one's observations.
    fn admit(&mut self) {
        let running_factors = self.active.iter().map(|a| B::spec(&a.state).factors).sum();
        let jobs =
            self.queue
                .take_admissible(self.active.len(), running_factors, self.max_batch_factors);
        dequeued(jobs.len());
        for job in jobs {
            let t0 = Instant::now();
            let latents = self.backend.encode(&job.request.start, &job.request.goal);
            let encode_seconds = t0.elapsed().as_secs_f64();
            let state = latents.and_then(|l| self.backend.start(job.request.spec.clone(), l));
            let state = match state {
                Ok(state) => state,
                Err(e) => {
                    job.fail(e.into());
                    continue;
                }
            };
            metrics::histogram!(m::QUEUE_DURATION)
                .record(t0.duration_since(job.timing.arrived).as_secs_f64());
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
        let step_span = tracing::debug_span!("batch_step", requests = self.active.len());
        for a in &self.active {
            step_span.follows_from(a.job.span.id());
        }
        let _enter = step_span.enter();
        let t0 = Instant::now();
        let mut states: Vec<&mut B::State> = self.active.iter_mut().map(|a| &mut a.state).collect();
        let (reports, timings) = match self.backend.step(&mut states) {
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
            let r = match report {
                Err(e) => {
                    tracing::warn!(parent: &a.job.span, error = %e, "request failed");
                    a.job.fail(e.into());
                    continue;
                }
                Ok(r) => r,
            };
            let k = a.job.request.preview_every;
            if k > 0 && r.step % k == 0 && r.step < r.total_steps {
                if let Some((latent_plan, frames_png)) = self.backend.preview(&a.state) {
                    let preview = PlanPreview {
                        step: r.step,
                        latent_plan,
                        frames_png,
                    };
                    if a.job.preview.put(preview) {
                        let _ = a.job.events.send(EngineEvent::Preview);
                    }
                }
            }
            let k = a.job.request.progress_every;
            if k > 0 && (r.step % k == 0 || r.step == r.total_steps) {
                let _ = a.job.events.send(EngineEvent::Progress(r));
                if !a.sent_progress {
                    a.sent_progress = true;
                    metrics::histogram!(m::FIRST_PROGRESS)
                        .record(a.job.timing.arrived.elapsed().as_secs_f64());
                }
            }
            if B::is_done(&a.state) {
                finished.push(a);
            } else {
                keep.push(a);
            }
        }
        self.active = keep;
        if !finished.is_empty() {
            self.finish(finished);
        }
    }

    fn finish(&mut self, finished: Vec<Active<B::State>>) {
        let states: Vec<&B::State> = finished.iter().map(|a| &a.state).collect();
        let decode: Vec<bool> = finished
            .iter()
            .map(|a| a.job.request.return_frames)
            .collect();
        match self.backend.finish(&states, &decode) {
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
                for (a, mut plan) in finished.into_iter().zip(plans) {
                    let spec = B::spec(&a.state).clone();
                    // A replan's frozen prefix: the previous plan's actions, bit for bit.
                    let frozen = &a.job.request.frozen_actions;
                    if let Some(head) = plan.actions.get_mut(..frozen.len()) {
                        head.clone_from_slice(frozen);
                    }
                    metrics::histogram!(m::FINAL_BOUNDARY_RESIDUAL, "method" => spec.method.label())
                        .record(plan.boundary_residual);
                    let timings = PlanTimings {
                        queue_seconds: a
                            .admitted_at
                            .duration_since(a.job.timing.arrived)
                            .as_secs_f64(),
                        encode_seconds: a.encode_seconds,
                        sampling_seconds: a.admitted_at.elapsed().as_secs_f64()
                            - a.encode_seconds
                            - plan.decode_seconds
                            - plan.inverse_dynamics_seconds,
                        total_seconds: a.job.timing.arrived.elapsed().as_secs_f64(),
                    };
                    let output = PlanOutput {
                        request_id: a.job.request.request_id.clone(),
                        spec,
                        plan,
                        timings,
                        replay_exact: self.replay_exact,
                    };
                    let _ = a.job.events.send(EngineEvent::Done(Box::new(output)));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::cell::Cell;

    use cvp_planner::observation::Observation;
    use cvp_planner::{FinishedPlan, HostTensor, PlanSpec, PlannerError, StepReport, StepTimings};

    use super::*;
    use crate::engine::scheduler::tests::job;
    use crate::engine::{start_with, EngineHandle, Ready, WarmUp};

    /// Counts steps; panics in the step of a batch holding `panic_seed` (once), and fails the
    /// finish of any batch holding `fail_finish_seed`.
    struct Fake {
        panic_seed: Cell<Option<u64>>,
        fail_finish_seed: Option<u64>,
    }

    struct FakeState {
        spec: PlanSpec,
        steps_done: usize,
    }

    impl Backend for Fake {
        type Latents = ();
        type State = FakeState;

        fn encode(&self, _: &Observation, _: &Observation) -> cvp_planner::Result<()> {
            Ok(())
        }
        fn start(&self, spec: PlanSpec, _: ()) -> cvp_planner::Result<FakeState> {
            Ok(FakeState {
                spec,
                steps_done: 0,
            })
        }
        fn step(
            &self,
            states: &mut [&mut FakeState],
        ) -> cvp_planner::Result<(Vec<cvp_planner::Result<StepReport>>, StepTimings)> {
            if let Some(seed) = self.panic_seed.get() {
                if states.iter().any(|s| s.spec.seed == seed) {
                    self.panic_seed.set(None);
                    panic!("a panic injected by the test");
                }
            }
            // Slow enough that requests submitted together meet at a step boundary.
            std::thread::sleep(std::time::Duration::from_millis(2));
            let reports = states
                .iter_mut()
                .map(|s| {
                    s.steps_done += 1;
                    Ok(StepReport {
                        step: s.steps_done,
                        total_steps: s.spec.sampling_steps,
                        timestep: 0,
                        boundary_residual: 0.0,
                        loss: 0.0,
                    })
                })
                .collect();
            Ok((reports, StepTimings::default()))
        }
        fn preview(&self, s: &FakeState) -> Option<(HostTensor, Vec<Vec<u8>>)> {
            let latent_plan = HostTensor {
                shape: vec![s.steps_done as i64],
                data: Vec::new(),
            };
            Some((latent_plan, vec![vec![0; 1 << 10]]))
        }
        fn finish(
            &self,
            states: &[&FakeState],
            _: &[bool],
        ) -> cvp_planner::Result<Vec<FinishedPlan<HostTensor>>> {
            if let Some(seed) = self.fail_finish_seed {
                if states.iter().any(|s| s.spec.seed == seed) {
                    return Err(PlannerError::Device(format!(
                        "an injected finish failure (seed {seed})"
                    )));
                }
            }
            Ok(states
                .iter()
                .map(|s| FinishedPlan {
                    latent_plan: HostTensor::default(),
                    actions: vec![vec![s.spec.seed as f32]; s.spec.factors],
                    frames_png: Vec::new(),
                    boundary_residual: 0.0,
                    start_residual: 0.0,
                    goal_residual: 0.0,
                    decode_seconds: 0.0,
                    inverse_dynamics_seconds: 0.0,
                    denoising_steps: 0,
                })
                .collect())
        }
        fn recover(&self) {}
        fn spec(state: &FakeState) -> &PlanSpec {
            &state.spec
        }
        fn is_done(state: &FakeState) -> bool {
            state.steps_done >= state.spec.sampling_steps
        }
    }

    fn engine(fake: Fake) -> (EngineHandle, std::thread::JoinHandle<()>) {
        let started = start_with(
            8,
            move || {
                let ready = Ready {
                    manifest: toml::from_str(include_str!("../../../bundles/demo/bundle.toml"))?,
                    bundle_hash: "fake".into(),
                    warm_up: WarmUp {
                        batch_invariant: true,
                        overlap_max_factors: 0,
                        execution: cvp_planner::Execution::ReplayExact,
                        replay_block_factors: 0,
                    },
                };
                Ok((fake, ready))
            },
            || None,
        );
        started.ready.blocking_recv().unwrap().unwrap();
        (started.handle, started.thread)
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

    #[test]
    fn a_panic_in_a_step_fails_its_batch_and_the_engine_serves_on() {
        let (engine, thread) = engine(Fake {
            panic_seed: Cell::new(Some(1)),
            fail_finish_seed: None,
        });
        let (a, mut a_events) = job(1, 2);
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
        // The next request runs as if nothing happened.
        let (b, mut b_events) = job(2, 2);
        engine.submit(b).unwrap();
        match terminal(&mut b_events) {
            EngineEvent::Done(out) => {
                assert_eq!(out.request_id, "seed-2");
                assert!(out.replay_exact);
                assert_eq!(out.plan.actions, vec![vec![2.0]; 2]);
            }
            other => panic!("expected a plan, got {other:?}"),
        }
        // Aborted: queued and new requests fail with UNAVAILABLE.
        engine.abort_all();
        let (c, mut c_events) = job(3, 2);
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
        let (engine, thread) = engine(Fake {
            panic_seed: Cell::new(None),
            fail_finish_seed: Some(7),
        });
        // A long plan keeps the engine stepping, so that 7 and 8 wait for the same step
        // boundary, join together, and finish in the same step.
        let (mut long, mut long_events) = job(6, 2);
        long.request.spec.sampling_steps = 200;
        engine.submit(long).unwrap();
        assert!(matches!(
            long_events.blocking_recv(),
            Some(EngineEvent::Progress(_))
        ));
        let (a, mut a_events) = job(7, 2);
        let (b, mut b_events) = job(8, 2);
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
        drop(engine);
        thread.join().unwrap();
    }

    #[test]
    fn requests_join_between_steps_within_the_budget() {
        let (engine, thread) = engine(Fake {
            panic_seed: Cell::new(None),
            fail_finish_seed: None,
        });
        // Budget 8: a 6-factor plan runs; a 4-factor one waits for it, a 2-factor one joins.
        let (mut big, mut big_events) = job(1, 6);
        big.request.spec.sampling_steps = 50;
        engine.submit(big).unwrap();
        assert!(matches!(
            big_events.blocking_recv(),
            Some(EngineEvent::Progress(_))
        ));
        let (waits, mut waits_events) = job(2, 4);
        let (joins, mut joins_events) = job(3, 2);
        engine.submit(waits).unwrap();
        engine.submit(joins).unwrap();
        // FIFO: the 2-factor request would fit beside the big one, but does not overtake the
        // 4-factor one, which waits for the big one to finish. So by its first progress event
        // the big plan's result is already sent.
        match joins_events.blocking_recv() {
            Some(EngineEvent::Progress(r)) => assert_eq!(r.step, 1),
            other => panic!("{other:?}"),
        }
        let big_done = std::iter::from_fn(|| big_events.try_recv().ok())
            .any(|e| matches!(e, EngineEvent::Done(_)));
        assert!(big_done, "the 2-factor request overtook the queue");
        assert!(matches!(terminal(&mut waits_events), EngineEvent::Done(_)));
        assert!(matches!(terminal(&mut joins_events), EngineEvent::Done(_)));
        drop(engine);
        thread.join().unwrap();
    }

    #[test]
    fn a_reader_that_reads_nothing_holds_one_preview_at_most() {
        let (engine, thread) = engine(Fake {
            panic_seed: Cell::new(None),
            fail_finish_seed: None,
        });
        let (mut j, mut events) = job(1, 2);
        (j.request.spec.sampling_steps, j.request.preview_every) = (50, 1);
        let slot = j.preview.clone();
        engine.submit(j).unwrap();
        // Nothing read until the result: every progress event and the result are there, and one
        // preview notice whose slot holds the latest preview (step 49; none after the last).
        let mut seen = Vec::new();
        loop {
            match events.blocking_recv().expect("events") {
                EngineEvent::Done(_) => break,
                EngineEvent::Progress(r) => seen.push(r.step),
                EngineEvent::Preview => seen.push(0),
                EngineEvent::Failed(e) => panic!("{e}"),
            }
        }
        let progress: Vec<usize> = seen.iter().copied().filter(|&s| s > 0).collect();
        assert_eq!(progress, (1..=50).collect::<Vec<_>>());
        assert_eq!(
            seen.iter().filter(|&&s| s == 0).count(),
            1,
            "one preview notice"
        );
        assert_eq!(slot.take().map(|p| p.latent_plan.shape), Some(vec![49]));
        drop(engine);
        thread.join().unwrap();
    }
}
