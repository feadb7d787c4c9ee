//! Algorithm 1 (compositional generation) and its baselines, batched across requests: every
//! step runs the factors of all active requests through the EMA model (with autograd) and the
//! online model in one call each, the per-request losses and their gradient w.r.t. the Tweedie
//! estimates' end frames in closed form on the host, one backward (a vector-Jacobian product
//! through the EMA model) for their sum, then the DSG updates of all requests as batched tensor
//! ops; no request's results depend on the rest of the batch (`FactorBatch`). See
//! docs/sampler.md for the exact computation.

use std::cell::RefCell;
use std::collections::HashMap;
use std::rc::Rc;
use std::time::{Duration, Instant};

use tch::{Device, Kind, Tensor};

use rayon::prelude::*;

use crate::batch::{per_factor_sums, FactorBatch};
use crate::bundle::{Bundle, TorchModule};
use crate::device::{sync, timed};
use crate::error::{PlannerError, Result};
use crate::execution::{Execution, Lanes};
use crate::guidance::{
    anchor_residuals, async_weights, boundary_residual, dsg_step, end_frames, guidance_loss,
    inner_boundary_squares, merge_factors, scatter_end_frames,
};
use crate::host::HostTensor;
use crate::layout::LatentLayout;
use crate::noise;
use crate::observation::Observation;
use crate::online_thread::{ThreadPlan, ThreadSharing};
use crate::plan::{MessagePassing, Method, PlanSpec, WarmStart};
use crate::schedule::CosineSchedule;

/// One request's sampling state between steps.
pub struct PlanState {
    pub spec: PlanSpec,
    start: Tensor,
    goal: Tensor,
    /// `[2, D]` on the host: the start and goal rows the chain residuals are anchored to.
    anchors: Vec<f32>,
    /// `[2n]`: the rows' weights in `L_async` (`guidance::async_weights`).
    async_weights: Vec<f32>,
    layout: LatentLayout,
    /// The latents in `layout`.
    x: Tensor,
    timesteps: Vec<i64>,
    step: usize,
    /// Per-factor Tweedie estimate of the last step (previews, the chain's residuals); merged
    /// only when a preview asks for it.
    factor_tweedie: Option<Tensor>,
    /// A warm start's prior chain `[L,C,h,w]`, when frames 1..=frozen are held to it.
    frozen: Option<(Tensor, usize)>,
}

impl PlanState {
    pub fn is_done(&self) -> bool {
        self.step >= self.timesteps.len()
    }
    /// Compositional (guided by message passing), as opposed to a baseline.
    pub fn is_guided(&self) -> bool {
        matches!(self.spec.method, Method::Compositional(_))
    }
    /// The merged Tweedie estimate `[L,C,h,w]` after the last step.
    pub fn merged_tweedie(&self) -> Option<Tensor> {
        let f = self.factor_tweedie.as_ref()?;
        Some(match self.layout {
            LatentLayout::Factors => merge_factors(f),
            LatentLayout::Chain => self.layout.target(f, &self.start, &self.goal),
        })
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct StepReport {
    /// 1-based step just completed.
    pub step: usize,
    pub total_steps: usize,
    pub timestep: i64,
    pub boundary_residual: f64,
    pub loss: f64,
}

#[derive(Debug, Clone, Default)]
pub struct StepTimings {
    pub ema_forward: Duration,
    /// The online forward's own duration (overlapping `ema_forward` on an `OnlineThread`).
    pub online_forward: Duration,
    pub backward: Duration,
    /// The step's wall time in model calls (overlapped forwards counted once).
    pub model_calls: Duration,
    pub factors: usize,
    pub requests: usize,
}

/// A finished plan; `L` is the latent plan's type: a CPU `Tensor` from `Sampler::finish`, a
/// `HostTensor` once it leaves the thread that owns the models.
pub struct FinishedPlan<L = Tensor> {
    /// Merged latent plan `[L,C,h,w]` on the CPU.
    pub latent_plan: L,
    /// `L-1` denormalised actions of `action_dim` values.
    pub actions: Vec<Vec<f32>>,
    pub frames_png: Vec<Vec<u8>>,
    pub boundary_residual: f64,
    pub start_residual: f64,
    pub goal_residual: f64,
    pub decode_seconds: f64,
    pub inverse_dynamics_seconds: f64,
    /// Denoising steps run (fewer than `sampling_steps` after a warm start).
    pub denoising_steps: usize,
}

impl FinishedPlan {
    /// The same plan with its latent plan copied out of libtorch.
    pub fn to_host(self) -> FinishedPlan<HostTensor> {
        FinishedPlan {
            latent_plan: HostTensor::of(&self.latent_plan),
            actions: self.actions,
            frames_png: self.frames_png,
            boundary_residual: self.boundary_residual,
            start_residual: self.start_residual,
            goal_residual: self.goal_residual,
            decode_seconds: self.decode_seconds,
            inverse_dynamics_seconds: self.inverse_dynamics_seconds,
            denoising_steps: self.denoising_steps,
        }
    }
}

pub struct Sampler {
    pub bundle: Bundle,
    /// Set by `share_threads`; without it the caller's thread count is left alone.
    threads: Option<ThreadSharing>,
    /// Layouts of recent batch compositions (a batch keeps its composition for many steps).
    layouts: RefCell<HashMap<Vec<usize>, Rc<FactorBatch>>>,
}

/// Factor tensors of several requests as one `[F, ...]` batch (no copy for a single request).
fn cat_factors(mut parts: Vec<Tensor>) -> Tensor {
    if parts.len() == 1 {
        parts.pop().expect("one part")
    } else {
        Tensor::cat(&parts, 0)
    }
}

/// The two forwards' results: the EMA output, and the online one (its time added to
/// `timings`), or the EMA value again for a bundle with one denoiser.
fn forward_outputs(
    x0: Result<Tensor>,
    online: Option<(Result<Tensor>, Duration)>,
    timings: &mut StepTimings,
) -> Result<(Tensor, Tensor)> {
    let x0 = x0?;
    let target = match online {
        Some((out, d)) => {
            timings.online_forward += d;
            out?
        }
        None => x0.detach(),
    };
    Ok((x0, target))
}

/// A step's timings, counted for `states`, and a report slot for each.
fn step_outputs(states: &[&mut PlanState]) -> (StepTimings, Vec<Option<Result<StepReport>>>) {
    let timings = StepTimings {
        factors: states.iter().map(|s| s.spec.factors).sum(),
        requests: states.len(),
        ..Default::default()
    };
    (timings, (0..states.len()).map(|_| None).collect())
}

/// States with their indices, split into those `first` picks and the rest.
type Indexed<'a> = Vec<(usize, &'a mut PlanState)>;
fn split_states<'a>(
    states: &'a mut [&mut PlanState],
    first: impl Fn(&PlanState) -> bool,
) -> (Indexed<'a>, Indexed<'a>) {
    states
        .iter_mut()
        .map(|s| &mut **s)
        .enumerate()
        .partition(|(_, s)| first(s))
}

impl Sampler {
    pub fn new(bundle: Bundle) -> Self {
        Self {
            bundle,
            threads: None,
            layouts: RefCell::default(),
        }
    }

    /// From now on the sampler sets the calling thread's libtorch threads as `plan` says, and
    /// runs the online forward of small guided steps on a thread of its own. The tokenizer
    /// always runs with all the threads: its convolutions round differently at other counts,
    /// and a request's latents must not depend on the batch it will join (the denoisers and
    /// the step's other ops give the same bits at 1 and 2 threads, `tests/serving.rs`). Returns
    /// the plan in use: no overlap for a bundle without an online module.
    pub fn share_threads(&mut self, plan: ThreadPlan) -> ThreadPlan {
        self.threads = None; // the old online thread ends first
        let threads = ThreadSharing::new(plan, self.bundle.online.as_ref(), self.bundle.device);
        let plan = threads.plan();
        self.threads = Some(threads);
        plan
    }

    pub fn thread_plan(&self) -> Option<ThreadPlan> {
        self.threads.as_ref().map(ThreadSharing::plan)
    }

    /// Drops the tensors of a guided step of `factors` (the EMA forward's autograd graph, whose
    /// nodes outlive the backward): on the online thread after its next forward when such steps
    /// overlap, so that freeing them stays off the step's path, else here.
    pub fn release(&self, tensors: Vec<Tensor>, factors: usize) {
        match &self.threads {
            Some(threads) => threads.release(tensors, factors),
            None => drop(tensors),
        }
    }

    fn use_all_threads(&self) {
        if let Some(threads) = &self.threads {
            threads.use_all();
        }
    }

    /// Back to the idle state after a step that did not finish (a panic in a tensor op, e.g. a
    /// device out of memory): all the threads on the caller's, nothing left for the online one.
    pub fn recover(&self) {
        self.use_all_threads();
    }

    /// The two denoiser forwards of a guided step on `x_in` (which requires grad): the EMA
    /// Tweedie estimate with its autograd graph, and the online one without (the EMA value
    /// again for a bundle with one denoiser). Adds to `timings`' forward and model-call times.
    pub fn denoise(
        &self,
        x_in: &Tensor,
        t_in: &Tensor,
        timings: &mut StepTimings,
    ) -> Result<(Tensor, Tensor)> {
        let device = self.device();
        let t0 = Instant::now();
        let factors = x_in.size()[0] as usize;
        let online_thread = self.threads.as_ref().and_then(|t| t.overlapping(factors));
        let pending = online_thread.map(|w| w.submit(x_in, t_in));
        let (x0, d) = timed(device, || self.bundle.ema.run(&[x_in, t_in]));
        timings.ema_forward += d;
        let online = match pending {
            Some(pending) => Some(pending.wait()),
            None => (self.bundle.online.as_ref())
                .map(|m| timed(device, || tch::no_grad(|| m.run(&[x_in, t_in])))),
        };
        timings.model_calls += t0.elapsed();
        forward_outputs(x0, online, timings)
    }

    fn layout(&self, states: &[&mut PlanState]) -> Rc<FactorBatch> {
        let factors: Vec<usize> = states.iter().map(|s| s.spec.factors).collect();
        let frame_numel = self.frame_numel();
        let mut layouts = self.layouts.borrow_mut();
        if layouts.len() >= 64 && !layouts.contains_key(&factors) {
            layouts.clear();
        }
        layouts
            .entry(factors)
            .or_insert_with_key(|f| Rc::new(FactorBatch::new(f, frame_numel, self.bundle.device)))
            .clone()
    }

    fn device(&self) -> Device {
        self.bundle.device
    }

    /// `D = C*h*w`, the values of one latent frame.
    fn frame_numel(&self) -> usize {
        self.bundle.latent_shape().iter().product::<i64>() as usize
    }

    fn frame_shape(&self) -> Vec<i64> {
        self.bundle.latent_shape().to_vec()
    }

    /// Observations -> diffusion latents `[C,h,w]`, images through one batched encoder call.
    pub fn encode(&self, observations: &[&Observation]) -> Result<Vec<Tensor>> {
        self.use_all_threads();
        let device = self.device();
        let shape = self.frame_shape();
        let pixels: Vec<Tensor> = observations
            .iter()
            .filter_map(|o| match o {
                Observation::Pixels { height, width, chw } => {
                    Some(Tensor::from_slice(chw).view([3, *height as i64, *width as i64]))
                }
                Observation::Latent(_) => None,
            })
            .collect();
        let mut encoded = if pixels.is_empty() {
            Vec::new().into_iter()
        } else {
            let tok = self.bundle.tokenizer.as_ref().ok_or_else(|| {
                PlannerError::invalid(
                    "start",
                    "this bundle has no tokenizer: give latent observations",
                )
            })?;
            let batch = Tensor::stack(&pixels, 0).to_device(device);
            let z = tch::no_grad(|| tok.encoder.run(&[&batch]))? * tok.latent_scale;
            z.unbind(0).into_iter()
        };
        observations
            .iter()
            .map(|o| match o {
                Observation::Pixels { .. } => Ok(encoded.next().expect("one latent per image")),
                Observation::Latent(v) => Ok(Tensor::from_slice(v)
                    .view(shape.as_slice())
                    .to_device(device)),
            })
            .collect()
    }

    /// Initial state: `z_T ~ N(0, I)` over the merged chain, split into overlapping factors.
    pub fn start(&self, spec: PlanSpec, start: Tensor, goal: Tensor) -> Result<PlanState> {
        let frame_numel = self.frame_numel();
        for (field, latent) in [("start", &start), ("goal", &goal)] {
            if latent.numel() != frame_numel {
                return Err(PlannerError::invalid(
                    field,
                    format!(
                        "a latent frame has {frame_numel} values ({:?}), got {}",
                        self.frame_shape(),
                        latent.numel()
                    ),
                ));
            }
        }
        let t = self.bundle.clip_frames() as i64;
        let n = spec.factors as i64;
        let mut shape = vec![spec.merged_frames(t as usize) as i64];
        shape.extend(self.frame_shape());
        let z = noise::draw(spec.seed, noise::INITIAL_STREAM, &shape, self.device());
        let layout = LatentLayout::of(spec.method);
        let mut timesteps = self.bundle.schedule.timesteps(spec.sampling_steps);
        let mut frozen = None;
        let z = match &spec.warm {
            None => z,
            Some(w) => {
                let (prior, t_star) = self.warm_prior(w, &start, &goal, shape[0])?;
                timesteps.retain(|&s| s <= t_star);
                if timesteps.is_empty() {
                    timesteps.push(0);
                }
                let a = self.bundle.schedule.alpha_bar(timesteps[0]);
                let x = &prior * a.sqrt() + z * (1.0 - a).sqrt();
                if w.frozen_frames > 0 {
                    frozen = Some((prior, w.frozen_frames));
                }
                x
            }
        };
        let x = layout.from_chain(z, n, t);
        let anchors = Vec::<f32>::try_from(
            Tensor::stack(&[&start, &goal], 0)
                .to_kind(Kind::Float)
                .flatten(0, -1),
        )?;
        let async_weights = async_weights(spec.factors, spec.discount);
        Ok(PlanState {
            spec,
            start,
            goal,
            anchors,
            async_weights,
            layout,
            x,
            timesteps,
            step: 0,
            factor_tweedie: None,
            frozen,
        })
    }

    /// A warm start's prior chain `[L,C,h,w]` (the previous plan's frames, then the goal; frame
    /// 0 the start) and t*.
    fn warm_prior(
        &self,
        w: &WarmStart,
        start: &Tensor,
        goal: &Tensor,
        frames: i64,
    ) -> Result<(Tensor, i64)> {
        let mut shape = w.prior.shape.clone();
        let frame = self.frame_shape();
        if shape.len() != 4 || shape[1..] != frame[..] || shape[0] < 1 || shape[0] > frames {
            return Err(PlannerError::invalid(
                "replan.previous.latent_plan",
                format!("shape {shape:?}, expected [1..={frames}, {frame:?}]"),
            ));
        }
        let prior = Tensor::from_slice(&w.prior.data)
            .to_device(self.device())
            .reshape(&shape);
        let pad = frames - shape[0];
        let goal = goal.to_kind(Kind::Float).reshape(&frame).unsqueeze(0);
        let chain = if pad > 0 {
            shape[0] = pad;
            Tensor::cat(&[prior, goal.expand(&shape, false)], 0)
        } else {
            prior
        };
        chain
            .get(0)
            .copy_(&start.to_kind(Kind::Float).reshape(&frame));
        let n = self.bundle.schedule.train_steps() as f64;
        let t_star = (w.level.clamp(0.0, 1.0) * (n - 1.0)).round() as i64;
        Ok((chain, t_star))
    }

    /// What a step needs of the bundle (no tensors, so the replay lanes can share it).
    fn models(&self) -> StepModels<'_> {
        StepModels {
            ema: &self.bundle.ema,
            online: self.bundle.online.as_deref(),
            schedule: &self.bundle.schedule,
            frame_numel: self.frame_numel(),
            frame_shape: self.bundle.latent_shape(),
            clip_frames: self.bundle.clip_frames() as i64,
            device: self.device(),
        }
    }

    /// How this sampler executes its steps (`share_threads`; fast until then).
    pub fn execution(&self) -> Execution {
        self.threads
            .as_ref()
            .map_or(Execution::Fast, |t| t.plan().execution)
    }

    /// One diffusion step for every state (none may be done). The outer error is a failure of
    /// the whole batch (a model call failed); the inner ones fail single requests (NaN/Inf, and
    /// in replay-exact execution a failed model call too).
    pub fn step(
        &self,
        states: &mut [&mut PlanState],
    ) -> Result<(Vec<Result<StepReport>>, StepTimings)> {
        assert!(
            states.iter().all(|s| !s.is_done()),
            "step() on a finished plan"
        );
        match self.threads.as_ref().and_then(ThreadSharing::lanes) {
            Some(lanes) => Ok(self.step_each(lanes, states)),
            None => self.step_batched(states),
        }
    }

    /// Replay-exact: guided requests' model calls on fixed-shape blocks (`BlockForwards`) and
    /// their DSG request by request; baselines, and every request without blocks, each on its
    /// own (`StepModels::step_alone`), spread over the lanes.
    fn step_each(
        &self,
        lanes: &Lanes,
        states: &mut [&mut PlanState],
    ) -> (Vec<Result<StepReport>>, StepTimings) {
        let models = self.models();
        let block = self.thread_plan().map_or(0, |p| p.replay_block_factors);
        let t0 = Instant::now();
        let (mut timings, mut reports) = step_outputs(states);
        let (mut guided, mut alone) = split_states(states, |s| block > 0 && s.is_guided());
        if !guided.is_empty() {
            let mut group: Vec<&mut PlanState> = guided.iter_mut().map(|(_, s)| &mut **s).collect();
            let factors: Vec<usize> = group.iter().map(|s| s.spec.factors).collect();
            let batch = FactorBatch::new(&factors, models.frame_numel, models.device);
            let forwards = BlockForwards {
                models: &models,
                lanes,
                block,
                graphs: RefCell::default(),
            };
            match models.guided_step(&forwards, &batch, &mut group, &mut timings) {
                Ok(out) => {
                    for ((i, _), r) in guided.iter().zip(out) {
                        reports[*i] = Some(r);
                    }
                }
                Err(e) => {
                    let e = e.to_string();
                    for (i, _) in &guided {
                        reports[*i] = Some(Err(PlannerError::Device(format!(
                            "a batched model call failed: {e}"
                        ))));
                    }
                }
            }
        }
        let each: Vec<(Result<StepReport>, StepTimings)> = lanes.install(|| {
            alone
                .par_iter_mut()
                .map(|(_, s)| models.step_alone(s))
                .collect()
        });
        for ((i, _), (report, t)) in alone.iter().zip(each) {
            timings.ema_forward += t.ema_forward;
            timings.online_forward += t.online_forward;
            timings.backward += t.backward;
            reports[*i] = Some(report);
        }
        // The lanes' model calls overlap: the step's wall time stands for them.
        timings.model_calls = t0.elapsed();
        let reports = reports
            .into_iter()
            .map(|r| r.expect("every state stepped"))
            .collect();
        (reports, timings)
    }

    /// Fast: the factors of all guided requests in one batch, all plain ones in another.
    fn step_batched(
        &self,
        states: &mut [&mut PlanState],
    ) -> Result<(Vec<Result<StepReport>>, StepTimings)> {
        let models = self.models();
        let (mut timings, mut reports) = step_outputs(states);
        let (mut guided, mut plain) = split_states(states, PlanState::is_guided);
        if !guided.is_empty() {
            let mut group: Vec<&mut PlanState> = guided.iter_mut().map(|(_, s)| &mut **s).collect();
            let batch = self.layout(&group);
            let out = models.guided_step(self, &batch, &mut group, &mut timings)?;
            for ((i, _), r) in guided.iter().zip(out) {
                reports[*i] = Some(r);
            }
        }
        if !plain.is_empty() {
            let mut group: Vec<&mut PlanState> = plain.iter_mut().map(|(_, s)| &mut **s).collect();
            let batch = self.layout(&group);
            let out = models.plain_step(&batch, &mut group, &mut timings)?;
            for ((i, _), r) in plain.iter().zip(out) {
                reports[*i] = Some(r);
            }
        }
        Ok((
            reports
                .into_iter()
                .map(|r| r.expect("every state stepped"))
                .collect(),
            timings,
        ))
    }

    /// Merged plan, actions and optional decoded frames: one batched inverse-dynamics call
    /// (fast), or one per plan (replay-exact, so that its actions are its own too).
    pub fn finish(&self, states: &[&PlanState], decode: &[bool]) -> Result<Vec<FinishedPlan>> {
        if self.execution() == Execution::ReplayExact && states.len() > 1 {
            let mut out = Vec::with_capacity(states.len());
            for (s, d) in states.iter().zip(decode) {
                out.extend(self.finish(&[*s], &[*d])?);
            }
            return Ok(out);
        }
        self.use_all_threads();
        let _guard = tch::no_grad_guard();
        let device = self.device();
        let plans: Vec<Tensor> = states.iter().map(|s| s.layout.chain(&s.x)).collect();
        let idm = &self.bundle.inverse_dynamics;
        let (actions, idm_time) = timed(device, || -> Result<Tensor> {
            let cur: Vec<Tensor> = plans
                .iter()
                .map(|p| p.narrow(0, 0, p.size()[0] - 1))
                .collect();
            let next: Vec<Tensor> = plans
                .iter()
                .map(|p| p.narrow(0, 1, p.size()[0] - 1))
                .collect();
            let a = idm
                .model
                .run(&[&Tensor::cat(&cur, 0), &Tensor::cat(&next, 0)])?;
            Ok((a + 1.0) * 0.5 * &idm.action_range + &idm.action_min)
        });
        let actions = actions?.to_device(Device::Cpu);
        let idm_seconds = idm_time.as_secs_f64() / states.len().max(1) as f64;

        let models = self.models();
        let mut out = Vec::with_capacity(states.len());
        let mut offset = 0;
        for ((s, plan), want_frames) in states.iter().zip(&plans).zip(decode) {
            let pairs = plan.size()[0] - 1;
            let a = actions.narrow(0, offset, pairs);
            offset += pairs;
            let rows = Vec::<Vec<f32>>::try_from(a)?;
            let (frames_png, decode_seconds) = if *want_frames {
                let t0 = Instant::now();
                (self.decode_frames(plan)?, t0.elapsed().as_secs_f64())
            } else {
                (Vec::new(), 0.0)
            };
            let view = models.factor_view(s);
            let factors = s.layout.boundary_factors(&view, s.factor_tweedie.as_ref());
            let (start_residual, goal_residual) = anchor_residuals(&view, &s.start, &s.goal);
            out.push(FinishedPlan {
                latent_plan: plan.to_device(Device::Cpu),
                actions: rows,
                frames_png,
                boundary_residual: boundary_residual(&factors),
                start_residual,
                goal_residual,
                decode_seconds,
                inverse_dynamics_seconds: idm_seconds,
                denoising_steps: s.timesteps.len(),
            });
        }
        Ok(out)
    }

    /// Decodes merged latent frames `[L,C,h,w]` to PNGs (empty for state-space bundles).
    pub fn decode_frames(&self, plan: &Tensor) -> Result<Vec<Vec<u8>>> {
        self.use_all_threads();
        let Some(tok) = &self.bundle.tokenizer else {
            return Ok(Vec::new());
        };
        let images =
            tch::no_grad(|| tok.decoder.run(&[&(plan / tok.latent_scale)]))?.to_device(Device::Cpu);
        images
            .unbind(0)
            .iter()
            .map(crate::observation::frame_to_png)
            .collect()
    }

    /// The start-up check of the configured execution. Fast: whether the denoisers give
    /// bit-identical rows for the first factors at batch sizes 1, 2 and `max_factors` on this
    /// device (the EMA forward, its input gradient for a fixed vector-Jacobian product, and the
    /// online forward), the condition for plans that do not depend on what else shares their
    /// batch (the rest of a fast step is per-request by construction). Replay-exact: first
    /// whether a factor's bits in a block do not depend on its position (else the blocks are
    /// given up for one call per request), then whether the calls for requests of 1, 2 and 3
    /// factors give the same bits run one at a time and all at once on the lanes (a call's bits
    /// depend on its own shape and inputs only, not on the lane or what runs beside it).
    pub fn denoiser_is_batch_invariant(&self, max_factors: usize) -> Result<bool> {
        let models = self.models();
        if let Some((sharing, lanes)) = (self.threads.as_ref()).and_then(|t| Some((t, t.lanes()?)))
        {
            let block = sharing.plan().replay_block_factors;
            if block > 0 && !models.blocks_are_position_invariant(lanes, block)? {
                tracing::warn!(
                    block,
                    "replay-exact execution: a factor's bits depend on its position in a block \
                     of this many factors on this device; every request's calls run on their \
                     own instead (--replay-block-factors 0)"
                );
                sharing.unblock();
            }
            let sizes = [1usize, 2, 3];
            let alone: Vec<Vec<Tensor>> = sizes
                .iter()
                .map(|&n| lanes.install(|| models.check_rows(&models, n)))
                .collect::<Result<_>>()?;
            let together: Vec<Vec<Tensor>> = lanes.install(|| {
                sizes
                    .par_iter()
                    .map(|&n| models.check_rows(&models, n))
                    .collect::<Result<_>>()
            })?;
            return Ok(alone
                .iter()
                .flatten()
                .zip(together.iter().flatten())
                .all(|(a, b)| a.equal(b)));
        }
        let full = models.check_rows(self, max_factors)?;
        for n in [1, 2].into_iter().filter(|&n| n < max_factors) {
            for (part, all) in models.check_rows(self, n)?.iter().zip(&full) {
                if !part.equal(&all.narrow(0, 0, n as i64)) {
                    return Ok(false);
                }
            }
        }
        Ok(true)
    }

    /// Runs one request start to finish in-process (the reference point for serving overhead).
    pub fn plan(
        &self,
        spec: PlanSpec,
        start: &Observation,
        goal: &Observation,
        decode: bool,
    ) -> Result<FinishedPlan> {
        let mut latents = self.encode(&[start, goal])?.into_iter();
        let (s, g) = (latents.next().unwrap(), latents.next().unwrap());
        let mut state = self.start(spec, s, g)?;
        while !state.is_done() {
            let (mut reports, _) = self.step(&mut [&mut state])?;
            reports.pop().expect("one report")?;
        }
        Ok(self.finish(&[&state], &[decode])?.pop().expect("one plan"))
    }
}

/// How a guided step runs its two denoiser forwards and frees the EMA forward's graph: batched
/// (`Sampler`: the thread plan's overlap) or for one request on the replay lanes (`StepModels`).
trait Forwards {
    fn denoise(
        &self,
        x_in: &Tensor,
        t_in: &Tensor,
        timings: &mut StepTimings,
    ) -> Result<(Tensor, Tensor)>;
    fn release(&self, tensors: Vec<Tensor>, factors: usize);
    /// The input gradient `d(sum(x0 * vjp))/d x_in` through the EMA forward's graph.
    fn backward(
        &self,
        x0: &Tensor,
        vjp: &Tensor,
        x_in: &Tensor,
        device: Device,
        timings: &mut StepTimings,
    ) -> Result<Tensor> {
        let (grad, d) = timed(device, || {
            let objective = tch::with_grad(|| (x0 * vjp).sum(Kind::Float));
            Tensor::f_run_backward(&[&objective], &[x_in], false, false)
        });
        timings.backward += d;
        timings.model_calls += d;
        Ok(grad?.pop().expect("one input"))
    }
    /// Whether the DSG update runs request by request (replay-exact) or batched.
    fn per_request_dsg(&self) -> bool {
        false
    }
}

impl Forwards for Sampler {
    fn denoise(
        &self,
        x_in: &Tensor,
        t_in: &Tensor,
        timings: &mut StepTimings,
    ) -> Result<(Tensor, Tensor)> {
        Sampler::denoise(self, x_in, t_in, timings)
    }
    fn release(&self, tensors: Vec<Tensor>, factors: usize) {
        Sampler::release(self, tensors, factors)
    }
}

/// What a step needs of the bundle: the denoisers, the schedule and the shapes. Holds no
/// tensor, so that the replay lanes share it.
struct StepModels<'a> {
    ema: &'a TorchModule,
    online: Option<&'a TorchModule>,
    schedule: &'a CosineSchedule,
    /// `D = C*h*w`.
    frame_numel: usize,
    /// `[C, h, w]`.
    frame_shape: [i64; 3],
    clip_frames: i64,
    device: Device,
}

/// For one request on the lanes: the EMA forward (with autograd) and the online forward side by
/// side when a lane is free (`rayon::join`), each with the lane's one libtorch thread, so that
/// the bits are the same wherever and beside whatever they run.
impl Forwards for StepModels<'_> {
    fn denoise(
        &self,
        x_in: &Tensor,
        t_in: &Tensor,
        timings: &mut StepTimings,
    ) -> Result<(Tensor, Tensor)> {
        let (device, ema, online) = (self.device, self.ema, self.online);
        let (x_ema, t_ema) = (x_in.shallow_clone(), t_in.shallow_clone());
        let (x_online, t_online) = (x_in.detach(), t_in.shallow_clone());
        let t0 = Instant::now();
        let ((x0, d), online) = rayon::join(
            move || timed(device, || tch::with_grad(|| ema.run(&[&x_ema, &t_ema]))),
            move || {
                online.map(|m| timed(device, || tch::no_grad(|| m.run(&[&x_online, &t_online]))))
            },
        );
        timings.ema_forward += d;
        timings.model_calls += t0.elapsed();
        forward_outputs(x0, online, timings)
    }
    fn release(&self, tensors: Vec<Tensor>, _factors: usize) {
        drop(tensors);
    }
}

/// Replay-exact model calls on fixed-shape blocks: the step's factors, in order, cut into
/// blocks of `block` factors (the last one padded with zeros), every block a fresh `[block, T, C,
/// h, w]` tensor whose calls run on a lane with one thread. Every call then has the same shape
/// whatever the batch, and the start-up check has shown that a factor's bits do not depend on its
/// position in a block (the models treat batch rows independently, and a kernel's arithmetic
/// for a row does not depend on the row's index; `Sampler::denoiser_is_batch_invariant`).
struct BlockForwards<'a> {
    models: &'a StepModels<'a>,
    lanes: &'a Lanes,
    block: usize,
    /// Each block's input and EMA output (with its graph), from `denoise` to `backward`.
    graphs: RefCell<Vec<(Tensor, Tensor)>>,
}

impl BlockForwards<'_> {
    /// `x [F, ...]` as blocks of `block` rows, zero-padded, each its own allocation.
    fn blocks(&self, x: &Tensor) -> Vec<Tensor> {
        let f = x.size()[0];
        let b = self.block as i64;
        (0..(f + b - 1) / b)
            .map(|k| {
                let rows = x.narrow(0, k * b, b.min(f - k * b));
                let mut pad = rows.size();
                pad[0] = b - pad[0];
                Tensor::cat(
                    &[
                        &rows,
                        &Tensor::zeros(&pad[..], (rows.kind(), rows.device())),
                    ],
                    0,
                )
            })
            .collect()
    }

    /// Block outputs back to `[F, ...]`.
    fn unblock(parts: &[Tensor], f: i64) -> Tensor {
        Tensor::cat(parts, 0).narrow(0, 0, f)
    }
}

impl Forwards for BlockForwards<'_> {
    fn denoise(
        &self,
        x_in: &Tensor,
        t_in: &Tensor,
        timings: &mut StepTimings,
    ) -> Result<(Tensor, Tensor)> {
        let f = x_in.size()[0];
        let inputs: Vec<(Tensor, Tensor)> = self
            .blocks(&x_in.detach())
            .into_iter()
            .zip(self.blocks(t_in))
            .map(|(x, t)| (x.set_requires_grad(true), t))
            .collect();
        let models = self.models;
        let t0 = Instant::now();
        type Out = (Tensor, Result<(Tensor, Tensor)>, StepTimings);
        let outputs: Vec<Out> = self.lanes.install(|| {
            inputs
                .into_par_iter()
                .map(|(x, t)| {
                    let mut timings = StepTimings::default();
                    let out = models.denoise(&x, &t, &mut timings);
                    (x, out, timings)
                })
                .collect()
        });
        timings.model_calls += t0.elapsed();
        let (mut graphs, mut values, mut targets) = (vec![], vec![], vec![]);
        for (x, out, t) in outputs {
            timings.ema_forward += t.ema_forward;
            timings.online_forward += t.online_forward;
            let (x0, target) = out?;
            values.push(x0.detach());
            targets.push(target);
            graphs.push((x, x0));
        }
        *self.graphs.borrow_mut() = graphs;
        Ok((Self::unblock(&values, f), Self::unblock(&targets, f)))
    }

    fn backward(
        &self,
        _x0: &Tensor,
        vjp: &Tensor,
        _x_in: &Tensor,
        device: Device,
        timings: &mut StepTimings,
    ) -> Result<Tensor> {
        let f = vjp.size()[0];
        let graphs = self.graphs.take();
        let jobs: Vec<((Tensor, Tensor), Tensor)> =
            graphs.into_iter().zip(self.blocks(vjp)).collect();
        let t0 = Instant::now();
        let grads: Vec<Result<Tensor>> = self.lanes.install(|| {
            jobs.into_par_iter()
                .map(|((x, x0), vjp)| {
                    let objective = tch::with_grad(|| (&x0 * &vjp).sum(Kind::Float));
                    let grad = Tensor::f_run_backward(&[&objective], &[&x], false, false);
                    sync(device);
                    Ok(grad?.pop().expect("one input"))
                })
                .collect()
        });
        let d = t0.elapsed();
        timings.backward += d;
        timings.model_calls += d;
        let grads = grads.into_iter().collect::<Result<Vec<_>>>()?;
        Ok(Self::unblock(&grads, f))
    }

    fn release(&self, tensors: Vec<Tensor>, _factors: usize) {
        drop(tensors);
        drop(self.graphs.take());
    }

    fn per_request_dsg(&self) -> bool {
        true
    }
}

impl StepModels<'_> {
    /// One request's step, alone (replay-exact): its tensors meet no other request's in any op,
    /// so its shapes, and with one thread per call its bits, are its own.
    fn step_alone(&self, state: &mut PlanState) -> (Result<StepReport>, StepTimings) {
        let mut timings = StepTimings {
            factors: state.spec.factors,
            requests: 1,
            ..Default::default()
        };
        let batch = FactorBatch::new(&[state.spec.factors], self.frame_numel, self.device);
        let mut one = [state];
        let out = match one[0].spec.method {
            Method::Compositional(_) => self.guided_step(self, &batch, &mut one, &mut timings),
            _ => self.plain_step(&batch, &mut one, &mut timings),
        };
        let report = out.and_then(|mut reports| reports.pop().expect("one report"));
        (report, timings)
    }

    /// Deterministic, varied inputs of the start-up check: `n` factors (the first `n` of any
    /// larger check's) and their timesteps.
    fn check_inputs(&self, n: usize) -> (Tensor, Tensor) {
        let mut shape = vec![n as i64, self.clip_frames];
        shape.extend(self.frame_shape);
        let numel: i64 = shape.iter().product();
        let x = (Tensor::arange(numel, (Kind::Float, self.device)) * 0.37)
            .sin()
            .view(shape.as_slice());
        let train_steps = self.schedule.train_steps() as i64;
        let t =
            (Tensor::arange(n as i64, (Kind::Int64, self.device)) * 97 + 13).remainder(train_steps);
        (x, t)
    }

    /// The start-up check's calls on `n` factors (`check_inputs`).
    fn check_rows(&self, forwards: &impl Forwards, n: usize) -> Result<Vec<Tensor>> {
        let (x, t) = self.check_inputs(n);
        self.check_calls(forwards, &x, &t)
    }

    /// The EMA forward, its input gradient for a vector-Jacobian product that follows the
    /// output, and the online forward, both forwards as the steps run them.
    fn check_calls(&self, forwards: &impl Forwards, x: &Tensor, t: &Tensor) -> Result<Vec<Tensor>> {
        let x = x.copy().set_requires_grad(true);
        let (out, online_out) = forwards.denoise(&x, t, &mut StepTimings::default())?;
        let _guard = tch::no_grad_guard();
        let w = (out.sin() * 0.5).detach();
        let grad = forwards.backward(&out, &w, &x, self.device, &mut StepTimings::default())?;
        let mut v = vec![out.detach(), grad];
        if self.online.is_some() {
            v.push(online_out);
        }
        Ok(v)
    }

    /// Whether a factor's bits in a block of `block` factors do not depend on its position:
    /// the check's calls on a block and on the same block rotated by one factor, side by side
    /// on the lanes, agree row for row (a rotation by one, passing for every row, covers every
    /// position).
    fn blocks_are_position_invariant(&self, lanes: &Lanes, block: usize) -> Result<bool> {
        let (x, t) = self.check_inputs(block);
        let inputs = vec![
            (x.shallow_clone(), t.shallow_clone()),
            (x.roll([1], [0]), t.roll([1], [0])),
        ];
        let out: Vec<Result<Vec<Tensor>>> = lanes.install(|| {
            inputs
                .into_par_iter()
                .map(|(x, t)| self.check_calls(self, &x, &t))
                .collect()
        });
        let mut out = out.into_iter();
        let (plain, rotated) = (out.next().expect("two")?, out.next().expect("two")?);
        Ok(plain
            .iter()
            .zip(&rotated)
            .all(|(p, r)| p.roll([1], [0]).equal(r)))
    }

    fn factor_view(&self, state: &PlanState) -> Tensor {
        (state.layout).factors(&state.x, state.spec.factors as i64, self.clip_frames)
    }

    fn timestep_rows(&self, states: &[&mut PlanState]) -> Tensor {
        let rows: Vec<i64> = states
            .iter()
            .flat_map(|s| std::iter::repeat_n(s.timesteps[s.step], s.spec.factors))
            .collect();
        Tensor::from_slice(&rows).to_device(self.device)
    }

    /// Checks a request's step and commits it. `inner_squares` is the sum of squared inner-boundary
    /// mismatches of its Tweedie estimate; `finite` whether `x_new` is finite.
    fn advance(
        &self,
        state: &mut PlanState,
        x_new: Tensor,
        inner_squares: f64,
        finite: bool,
        loss: f64,
    ) -> Result<StepReport> {
        let n = state.spec.factors;
        let boundary_numel = (n.saturating_sub(1) * self.frame_numel) as f64;
        let report = StepReport {
            step: state.step + 1,
            total_steps: state.timesteps.len(),
            timestep: state.timesteps[state.step],
            boundary_residual: if n < 2 {
                0.0
            } else {
                (inner_squares / boundary_numel).sqrt()
            },
            loss,
        };
        if !finite || !loss.is_finite() {
            return Err(PlannerError::NonFinite(format!(
                "non-finite values at step {} (t = {}); the request's inputs or the model diverged",
                report.step, report.timestep
            )));
        }
        state.x = x_new;
        state.step += 1;
        self.hold_frozen(state);
        Ok(report)
    }

    /// Frames 1..=F of a warm start held to its prior, noised to the level the next step starts
    /// from (the prior itself after the last step): RePaint-style inpainting of the frozen prefix.
    fn hold_frozen(&self, state: &mut PlanState) {
        let Some((prior, count)) = &state.frozen else {
            return;
        };
        let count = *count as i64;
        let a = match state.timesteps.get(state.step) {
            Some(&t) => self.schedule.alpha_bar(t),
            None => 1.0f64,
        };
        let held = prior.narrow(0, 1, count);
        let z = noise::draw(
            state.spec.seed,
            noise::frozen_stream(state.step),
            &held.size(),
            self.device,
        );
        let frames = (held * a.sqrt() + z * (1.0 - a).sqrt()).to_kind(state.x.kind());
        let _guard = tch::no_grad_guard();
        match state.layout {
            LatentLayout::Chain => {
                state.x.narrow(0, 1, count).detach().copy_(&frames);
            }
            LatentLayout::Factors => {
                // Chain frame m lies in factor i at m - i*(T-1); a boundary frame in two factors.
                let t = state.x.size()[1];
                for (i, chain_at, frame_at, len) in frozen_spans(count, t, state.x.size()[0]) {
                    state
                        .x
                        .get(i)
                        .narrow(0, frame_at, len)
                        .detach()
                        .copy_(&frames.narrow(0, chain_at - 1, len));
                }
            }
        }
    }

    /// Per request, whether its factors of `x_new` `[F, ...]` are all finite (one device -> host
    /// copy of the per-factor sums).
    fn finite_requests(batch: &FactorBatch, x_new: &Tensor) -> Result<Vec<bool>> {
        let sums = Vec::<f32>::try_from(per_factor_sums(x_new))?;
        Ok(batch
            .ranges()
            .map(|range| sums[range].iter().all(|v| v.is_finite()))
            .collect())
    }

    fn coefficients(&self, state: &PlanState) -> crate::schedule::DdimCoefficients {
        let t = state.timesteps[state.step];
        let t_prev = state.timesteps.get(state.step + 1).copied().unwrap_or(-1);
        self.schedule.ddim(t, t_prev)
    }

    /// Compositional requests: EMA forward with autograd, online forward without, the losses and
    /// their closed-form gradient on the host, one backward through the EMA model, then DSG of all
    /// requests as batched tensor ops and the checks (`FactorBatch`).
    fn guided_step(
        &self,
        forwards: &impl Forwards,
        batch: &FactorBatch,
        states: &mut [&mut PlanState],
        timings: &mut StepTimings,
    ) -> Result<Vec<Result<StepReport>>> {
        let device = self.device;
        let x_t = cat_factors(states.iter().map(|s| s.x.shallow_clone()).collect());
        let x_in = x_t.detach().set_requires_grad(true);
        let t_in = self.timestep_rows(states);
        let (x0, x0_target) = forwards.denoise(&x_in, &t_in, timings)?;
        let passing: Vec<MessagePassing> = states
            .iter()
            .map(|s| match s.spec.method {
                Method::Compositional(mp) => mp,
                _ => unreachable!("guided_step on a baseline request"),
            })
            .collect();
        let _guard = tch::no_grad_guard();
        // The losses' values and their gradient w.r.t. the Tweedie estimates' end frames, on the
        // host in closed form (guidance.rs); the model's vector-Jacobian product takes it back
        // to `x_t`.
        let x0_value = x0.detach();
        let ends = end_frames(&x0_value)?;
        let anchors: Vec<f32> = states
            .iter()
            .flat_map(|s| s.anchors.iter().copied())
            .collect();
        let row_weights: Vec<f32> = states
            .iter()
            .flat_map(|s| s.async_weights.iter().copied())
            .collect();
        let (losses, ends_grad) = guidance_loss(
            batch,
            &passing,
            &ends,
            &end_frames(&x0_target)?,
            &anchors,
            &row_weights,
        );
        let vjp = scatter_end_frames(&ends_grad, &x0_value);
        let grad = forwards.backward(&x0, &vjp, &x_in, device, timings)?;

        drop(vjp);
        forwards.release(vec![x0, x_in], batch.total_factors());
        let x0 = x0_value;
        let inner = inner_boundary_squares(batch, &ends);
        if forwards.per_request_dsg() {
            // Each request's update on its own tensors (copies, so that no op sees another
            // request's values or offsets), with the same ops as a batch of one.
            let mut out = Vec::with_capacity(states.len());
            for (i, s) in states.iter_mut().enumerate() {
                let one = FactorBatch::new(&[s.spec.factors], self.frame_numel, device);
                let (x0_i, grad_i) = (batch.slice(&x0, i).copy(), batch.slice(&grad, i).copy());
                let x_t_i = s.x.shallow_clone();
                let update = self.dsg_update(&one, &mut [&mut **s], (&x_t_i, &x0_i, &grad_i));
                let (x_new, finite) = match update {
                    Ok((x_new, mut finite)) => (x_new, finite.pop().expect("one request")),
                    Err(e) => {
                        out.push(Err(e));
                        continue;
                    }
                };
                s.factor_tweedie = Some(x0_i);
                out.push(self.advance(s, x_new, inner[i], finite, losses[i]));
            }
            return Ok(out);
        }
        let (x_new, finite) = self.dsg_update(batch, states, (&x_t, &x0, &grad))?;
        let mut out = Vec::with_capacity(states.len());
        for (i, s) in states.iter_mut().enumerate() {
            s.factor_tweedie = Some(batch.slice(&x0, i));
            out.push(self.advance(s, batch.slice(&x_new, i), inner[i], finite[i], losses[i]));
        }
        Ok(out)
    }

    /// DSG of `states` (laid out as `batch`, their factors `x_t`) from their Tweedie estimates
    /// and guidance gradient, and whether each request's new factors are finite.
    fn dsg_update(
        &self,
        batch: &FactorBatch,
        states: &mut [&mut PlanState],
        (x_t, x0, grad): (&Tensor, &Tensor, &Tensor),
    ) -> Result<(Tensor, Vec<bool>)> {
        let device = self.device;
        let coefficients: Vec<_> = states.iter().map(|s| self.coefficients(s)).collect();
        let eps = cat_factors(
            states
                .iter()
                .map(|s| noise::draw(s.spec.seed, noise::step_stream(s.step), &s.x.size(), device))
                .collect(),
        );
        let guidance_weights: Vec<f64> = states.iter().map(|s| s.spec.guidance_weight).collect();
        let x_new = dsg_step(batch, &coefficients, x_t, x0, grad, &eps, &guidance_weights)?;
        let finite = Self::finite_requests(batch, &x_new)?;
        Ok((x_new, finite))
    }

    /// Unguided and DiffCollage requests: one EMA forward without autograd.
    fn plain_step(
        &self,
        batch: &FactorBatch,
        states: &mut [&mut PlanState],
        timings: &mut StepTimings,
    ) -> Result<Vec<Result<StepReport>>> {
        let device = self.device;
        let _guard = tch::no_grad_guard();
        let x_in = cat_factors(states.iter().map(|s| self.factor_view(s)).collect());
        let t_in = self.timestep_rows(states);
        let (x0, d) = timed(device, || self.ema.run(&[&x_in, &t_in]));
        let x0 = x0?;
        timings.ema_forward += d;
        timings.model_calls += d;
        let mut x_news = Vec::with_capacity(states.len());
        for (i, s) in states.iter_mut().enumerate() {
            let x0_i = batch.slice(&x0, i);
            let c = self.coefficients(s);
            let eps = noise::draw(s.spec.seed, noise::step_stream(s.step), &s.x.size(), device);
            let target = s.layout.target(&x0_i, &s.start, &s.goal);
            let x_new = c.mean(&s.x, &target) + &eps * c.sigma;
            s.factor_tweedie = Some(x0_i);
            x_news.push(x_new);
        }
        // Residuals and finiteness as for guided requests; no loss.
        let inner = inner_boundary_squares(batch, &end_frames(&x0)?);
        let clip_frames = self.clip_frames;
        let x_factors = cat_factors(
            (states.iter().zip(&x_news))
                .map(|(s, x)| s.layout.factors(x, s.spec.factors as i64, clip_frames))
                .collect(),
        );
        let finite = Self::finite_requests(batch, &x_factors)?;
        Ok(states
            .iter_mut()
            .zip(x_news)
            .enumerate()
            .map(|(i, (s, x_new))| self.advance(s, x_new, inner[i], finite[i], 0.0))
            .collect())
    }
}

/// Where chain frames 1..=`count` lie in `factors` factors of `clip_frames` frames: per factor
/// `(factor, first chain frame, its frame in the factor, frames)`. Factor i holds chain frames
/// i*(T-1) ..= i*(T-1)+T-1, so a boundary frame lies in two factors.
fn frozen_spans(count: i64, clip_frames: i64, factors: i64) -> Vec<(i64, i64, i64, i64)> {
    let stride = clip_frames - 1;
    (0..factors)
        .filter_map(|i| {
            let first = (i * stride).max(1);
            let last = (i * stride + stride).min(count);
            (first <= last).then(|| (i, first, first - i * stride, last - first + 1))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::observation::Observation;

    fn demo() -> Sampler {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../bundles/demo");
        Sampler::new(Bundle::load(dir, Device::Cpu).unwrap())
    }

    fn spec(method: Method, seed: u64) -> PlanSpec {
        PlanSpec {
            method,
            factors: 2,
            sampling_steps: 3,
            guidance_weight: 0.6,
            discount: 0.6,
            seed,
            warm: None,
        }
    }

    fn latents(s: &Sampler, v: f32) -> Observation {
        let numel: i64 = s.bundle.latent_shape().iter().product();
        Observation::Latent(vec![v; numel as usize])
    }

    #[test]
    fn every_method_takes_its_steps_and_ends_in_one_action_per_frame_pair() {
        let s = demo();
        let (start, goal) = (latents(&s, -0.5), latents(&s, 0.5));
        for method in Method::ALL {
            let spec = spec(method, 1);
            let frames = spec.merged_frames(s.bundle.clip_frames());
            let mut latents = s.encode(&[&start, &goal]).unwrap().into_iter();
            let mut state = s
                .start(
                    spec.clone(),
                    latents.next().unwrap(),
                    latents.next().unwrap(),
                )
                .unwrap();
            assert!(
                state.merged_tweedie().is_none(),
                "no estimate before a step"
            );
            for k in 1..=3 {
                let (reports, timings) = s.step(&mut [&mut state]).unwrap();
                assert_eq!(reports[0].as_ref().unwrap().step, k);
                assert_eq!((timings.requests, timings.factors), (1, 2));
            }
            assert!(state.is_done());
            assert_eq!(state.merged_tweedie().unwrap().size()[0], frames as i64);
            let plan = s.finish(&[&state], &[false]).unwrap().pop().unwrap();
            assert_eq!(plan.actions.len(), frames - 1, "{method:?}");
            assert!(plan
                .actions
                .iter()
                .all(|a| a.len() == s.bundle.action_dim()));
            assert_eq!(plan.latent_plan.size()[0], frames as i64);
            // The same seed gives the same plan.
            let again = s.plan(spec, &start, &goal, false).unwrap();
            assert!(again.latent_plan.equal(&plan.latent_plan), "{method:?}");
        }
    }

    #[test]
    fn a_chain_plans_ends_are_its_start_and_goal() {
        let s = demo();
        let (start, goal) = (latents(&s, -0.5), latents(&s, 0.5));
        let plan = s
            .plan(spec(Method::DiffCollage, 2), &start, &goal, false)
            .unwrap();
        let shape = s.bundle.latent_shape();
        let end = |i: i64| Vec::<f32>::try_from(plan.latent_plan.get(i).flatten(0, -1)).unwrap();
        let (Observation::Latent(a), Observation::Latent(b)) = (&start, &goal) else {
            unreachable!()
        };
        assert_eq!(shape.iter().product::<i64>() as usize, a.len());
        // x_0 of the last DDIM step is the inpainted target: its ends are the anchors.
        assert!(end(0).iter().zip(a).all(|(x, y)| (x - y).abs() < 1e-4));
        assert!(end(-1).iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-4));
    }

    #[test]
    fn frozen_frames_map_to_every_factor_that_holds_them() {
        // T = 8: factor 0 holds chain frames 0..=7, factor 1 7..=14, factor 2 14..=21.
        assert_eq!(frozen_spans(3, 8, 3), vec![(0, 1, 1, 3)]);
        assert_eq!(frozen_spans(7, 8, 3), vec![(0, 1, 1, 7), (1, 7, 0, 1)]);
        assert_eq!(frozen_spans(10, 8, 3), vec![(0, 1, 1, 7), (1, 7, 0, 4)]);
        assert_eq!(
            frozen_spans(14, 8, 3),
            vec![(0, 1, 1, 7), (1, 7, 0, 8), (2, 14, 0, 1)]
        );
    }

    #[test]
    fn a_frozen_prefix_longer_than_a_clip_is_the_priors_frames_in_every_method() {
        let s = demo();
        let (start, goal) = (latents(&s, -0.5), latents(&s, 0.5));
        let t = s.bundle.clip_frames() as i64;
        let frozen = t as usize + 2; // past the first factor's last frame
        for method in Method::ALL {
            let previous = s.plan(spec(method, 3), &start, &goal, false).unwrap();
            let prior = crate::HostTensor::of(&previous.latent_plan);
            let warm = WarmStart {
                prior,
                level: 0.5,
                frozen_frames: frozen,
            };
            let mut spec = spec(method, 4);
            spec.warm = Some(warm);
            let plan = s.plan(spec, &start, &goal, false).unwrap();
            let held = |p: &Tensor| p.narrow(0, 1, frozen as i64).to_kind(Kind::Float);
            assert!(
                held(&plan.latent_plan).equal(&held(&previous.latent_plan)),
                "{method:?}: frames 1..={frozen} are the prior's, bit for bit"
            );
        }
    }
}
