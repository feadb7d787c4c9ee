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

use crate::batch::{per_factor_sums, FactorBatch};
use crate::bundle::Bundle;
use crate::error::{PlannerError, Result};
use crate::guidance::{
    anchor_residuals, async_weights, boundary_residual, dsg_step, end_frames, guidance_loss,
    inner_boundary_squares, merge_factors, scatter_end_frames, split_factors,
};
use crate::noise;
use crate::observation::Observation;
use crate::online_thread::{ThreadPlan, ThreadSharing};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MessagePassing {
    SyncAsync,
    Sync,
    Async,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// Message passing on Tweedie estimates applied through DSG (the paper).
    Compositional(MessagePassing),
    /// DiffCollage/GSC: joint denoising in noisy space with averaged overlaps and inpainting.
    DiffCollage,
    /// Independent DDIM per factor, no guidance.
    Unguided,
}

impl Method {
    /// Stable label for metrics and logs.
    pub fn label(self) -> &'static str {
        match self {
            Method::Compositional(MessagePassing::SyncAsync) => "compositional_sync_async",
            Method::Compositional(MessagePassing::Sync) => "compositional_sync",
            Method::Compositional(MessagePassing::Async) => "compositional_async",
            Method::DiffCollage => "diffcollage",
            Method::Unguided => "unguided",
        }
    }
}

/// A validated plan request (ranges are checked at the service edge).
#[derive(Debug, Clone, PartialEq)]
pub struct PlanSpec {
    pub method: Method,
    pub factors: usize,
    pub sampling_steps: usize,
    /// `g_r` in [0, 1].
    pub guidance_weight: f64,
    /// `gamma` in (0, 1].
    pub discount: f64,
    pub seed: u64,
}

impl PlanSpec {
    pub fn merged_frames(&self, clip_frames: usize) -> usize {
        self.factors * (clip_frames - 1) + 1
    }
}

/// One request's sampling state between steps.
pub struct PlanState {
    pub spec: PlanSpec,
    start: Tensor,
    goal: Tensor,
    /// `[2, D]` on the host: the start and goal rows the chain residuals are anchored to.
    anchors: Vec<f32>,
    /// `[2n]`: the rows' weights in `L_async` (`guidance::async_weights`).
    async_weights: Vec<f32>,
    /// Factors `[n,T,C,h,w]`, or the merged chain `[L,C,h,w]` for DiffCollage.
    x: Tensor,
    timesteps: Vec<i64>,
    step: usize,
    /// DiffCollage: the merged, inpainted Tweedie estimate of the last step.
    tweedie: Option<Tensor>,
    /// Per-factor Tweedie estimate of the last step (previews, DiffCollage residuals); merged
    /// only when a preview asks for it.
    factor_tweedie: Option<Tensor>,
}

impl PlanState {
    pub fn is_done(&self) -> bool {
        self.step >= self.timesteps.len()
    }
    pub fn steps_done(&self) -> usize {
        self.step
    }
    pub fn total_steps(&self) -> usize {
        self.timesteps.len()
    }
    pub fn factors(&self) -> usize {
        self.spec.factors
    }
    /// The merged Tweedie estimate `[L,C,h,w]` after the last step.
    pub fn merged_tweedie(&self) -> Option<Tensor> {
        match (&self.tweedie, &self.factor_tweedie) {
            (Some(t), _) => Some(t.shallow_clone()),
            (None, Some(f)) => Some(merge_factors(f)),
            (None, None) => None,
        }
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

pub struct FinishedPlan {
    /// Merged latent plan `[L,C,h,w]` on the CPU.
    pub latent_plan: Tensor,
    /// `L-1` denormalised actions of `action_dim` values.
    pub actions: Vec<Vec<f32>>,
    pub frames_png: Vec<Vec<u8>>,
    pub boundary_residual: f64,
    pub start_residual: f64,
    pub goal_residual: f64,
    pub decode_seconds: f64,
    pub inverse_dynamics_seconds: f64,
}

pub struct Sampler {
    pub bundle: Bundle,
    /// Set by `share_threads`; without it the caller's thread count is left alone.
    threads: Option<ThreadSharing>,
    /// Layouts of recent batch compositions (a batch keeps its composition for many steps).
    layouts: RefCell<HashMap<Vec<usize>, Rc<FactorBatch>>>,
}

fn sync(device: Device) {
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

/// Factor tensors of several requests as one `[F, ...]` batch (no copy for a single request).
fn cat_factors(mut parts: Vec<Tensor>) -> Tensor {
    if parts.len() == 1 {
        parts.pop().expect("one part")
    } else {
        Tensor::cat(&parts, 0)
    }
}

pub(crate) fn timed<T>(device: Device, f: impl FnOnce() -> T) -> (T, Duration) {
    let t0 = Instant::now();
    let out = f();
    sync(device);
    (out, t0.elapsed())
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
        let x = if spec.method == Method::DiffCollage {
            z
        } else {
            split_factors(&z, n, t)
        };
        let timesteps = self.bundle.schedule.timesteps(spec.sampling_steps);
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
            x,
            timesteps,
            step: 0,
            tweedie: None,
            factor_tweedie: None,
        })
    }

    fn factor_view(&self, state: &PlanState) -> Tensor {
        if state.spec.method == Method::DiffCollage {
            split_factors(
                &state.x,
                state.spec.factors as i64,
                self.bundle.clip_frames() as i64,
            )
        } else {
            state.x.shallow_clone()
        }
    }

    fn timestep_rows(&self, states: &[&mut PlanState]) -> Tensor {
        let rows: Vec<i64> = states
            .iter()
            .flat_map(|s| std::iter::repeat_n(s.timesteps[s.step], s.spec.factors))
            .collect();
        Tensor::from_slice(&rows).to_device(self.device())
    }

    /// One diffusion step for every state (none may be done). The outer error is a failure of
    /// the whole batch (a model call failed); the inner ones fail single requests (NaN/Inf).
    pub fn step(
        &self,
        states: &mut [&mut PlanState],
    ) -> Result<(Vec<Result<StepReport>>, StepTimings)> {
        assert!(
            states.iter().all(|s| !s.is_done()),
            "step() on a finished plan"
        );
        let mut timings = StepTimings {
            factors: states.iter().map(|s| s.spec.factors).sum(),
            requests: states.len(),
            ..Default::default()
        };
        let mut reports: Vec<Option<Result<StepReport>>> =
            (0..states.len()).map(|_| None).collect();
        let (mut guided, mut plain): (Vec<(usize, &mut PlanState)>, Vec<(usize, &mut PlanState)>) =
            states
                .iter_mut()
                .map(|s| &mut **s)
                .enumerate()
                .partition(|(_, s)| matches!(s.spec.method, Method::Compositional(_)));
        if !guided.is_empty() {
            let mut group: Vec<&mut PlanState> = guided.iter_mut().map(|(_, s)| &mut **s).collect();
            let out = self.guided_step(&mut group, &mut timings)?;
            for ((i, _), r) in guided.iter().zip(out) {
                reports[*i] = Some(r);
            }
        }
        if !plain.is_empty() {
            let mut group: Vec<&mut PlanState> = plain.iter_mut().map(|(_, s)| &mut **s).collect();
            let out = self.plain_step(&mut group, &mut timings)?;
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
        let boundary_numel = (n.saturating_sub(1) * self.frame_numel()) as f64;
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
        Ok(report)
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
        self.bundle.schedule.ddim(t, t_prev)
    }

    /// Compositional requests: EMA forward with autograd, online forward without, the losses and
    /// their closed-form gradient on the host, one backward through the EMA model, then DSG of all
    /// requests as batched tensor ops and the checks (`FactorBatch`).
    fn guided_step(
        &self,
        states: &mut [&mut PlanState],
        timings: &mut StepTimings,
    ) -> Result<Vec<Result<StepReport>>> {
        let device = self.device();
        let batch = self.layout(states);
        let x_t = cat_factors(states.iter().map(|s| s.x.shallow_clone()).collect());
        let x_in = x_t.detach().set_requires_grad(true);
        let t_in = self.timestep_rows(states);
        let (x0, x0_target) = self.denoise(&x_in, &t_in, timings)?;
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
            &batch,
            &passing,
            &ends,
            &end_frames(&x0_target)?,
            &anchors,
            &row_weights,
        );
        let vjp = scatter_end_frames(&ends_grad, &x0_value);
        let (grad, d) = timed(device, || {
            let objective = tch::with_grad(|| (&x0 * &vjp).sum(Kind::Float));
            Tensor::f_run_backward(&[&objective], &[&x_in], false, false)
        });
        timings.backward += d;
        timings.model_calls += d;
        let grad = grad?.pop().expect("one input");

        drop(vjp);
        self.release(vec![x0, x_in], batch.total_factors());
        let x0 = x0_value;
        let coefficients: Vec<_> = states.iter().map(|s| self.coefficients(s)).collect();
        let eps = cat_factors(
            states
                .iter()
                .map(|s| noise::draw(s.spec.seed, noise::step_stream(s.step), &s.x.size(), device))
                .collect(),
        );
        let guidance_weights: Vec<f64> = states.iter().map(|s| s.spec.guidance_weight).collect();
        let x_new = dsg_step(
            &batch,
            &coefficients,
            &x_t,
            &x0,
            &grad,
            &eps,
            &guidance_weights,
        )?;
        let finite = Self::finite_requests(&batch, &x_new)?;
        let inner = inner_boundary_squares(&batch, &ends);
        let mut out = Vec::with_capacity(states.len());
        for (i, s) in states.iter_mut().enumerate() {
            s.factor_tweedie = Some(batch.slice(&x0, i));
            out.push(self.advance(s, batch.slice(&x_new, i), inner[i], finite[i], losses[i]));
        }
        Ok(out)
    }

    /// Unguided and DiffCollage requests: one EMA forward without autograd.
    fn plain_step(
        &self,
        states: &mut [&mut PlanState],
        timings: &mut StepTimings,
    ) -> Result<Vec<Result<StepReport>>> {
        let device = self.device();
        let _guard = tch::no_grad_guard();
        let x_in = cat_factors(states.iter().map(|s| self.factor_view(s)).collect());
        let t_in = self.timestep_rows(states);
        let (x0, d) = timed(device, || self.bundle.ema.run(&[&x_in, &t_in]));
        let x0 = x0?;
        timings.ema_forward += d;
        timings.model_calls += d;
        let batch = self.layout(states);
        let mut x_news = Vec::with_capacity(states.len());
        for (i, s) in states.iter_mut().enumerate() {
            let x0_i = batch.slice(&x0, i);
            let c = self.coefficients(s);
            let eps = noise::draw(s.spec.seed, noise::step_stream(s.step), &s.x.size(), device);
            let x_new = if s.spec.method == Method::DiffCollage {
                // Averaged overlaps (score averaging on shared frames), then start/goal inpainting.
                let merged = merge_factors(&x0_i);
                let l = merged.size()[0];
                let inpainted = Tensor::cat(
                    &[
                        s.start.unsqueeze(0),
                        merged.narrow(0, 1, l - 2),
                        s.goal.unsqueeze(0),
                    ],
                    0,
                );
                let x_new = c.mean(&s.x, &inpainted) + &eps * c.sigma;
                s.tweedie = Some(inpainted);
                x_new
            } else {
                c.mean(&s.x, &x0_i) + &eps * c.sigma
            };
            s.factor_tweedie = Some(x0_i);
            x_news.push(x_new);
        }
        // Residuals and finiteness as for guided requests; no loss.
        let inner = inner_boundary_squares(&batch, &end_frames(&x0)?);
        let clip_frames = self.bundle.clip_frames() as i64;
        let x_factors = cat_factors(
            (states.iter().zip(&x_news))
                .map(|(s, x)| match s.spec.method {
                    Method::DiffCollage => split_factors(x, s.spec.factors as i64, clip_frames),
                    _ => x.shallow_clone(),
                })
                .collect(),
        );
        let finite = Self::finite_requests(&batch, &x_factors)?;
        Ok(states
            .iter_mut()
            .zip(x_news)
            .enumerate()
            .map(|(i, (s, x_new))| self.advance(s, x_new, inner[i], finite[i], 0.0))
            .collect())
    }

    /// Merged plan, actions (one batched inverse-dynamics call) and optional decoded frames.
    pub fn finish(&self, states: &[&PlanState], decode: &[bool]) -> Result<Vec<FinishedPlan>> {
        self.use_all_threads();
        let _guard = tch::no_grad_guard();
        let device = self.device();
        let plans: Vec<Tensor> = states
            .iter()
            .map(|s| {
                if s.spec.method == Method::DiffCollage {
                    s.x.shallow_clone()
                } else {
                    merge_factors(&s.x)
                }
            })
            .collect();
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
            let factors = if s.spec.method == Method::DiffCollage {
                s.factor_tweedie
                    .as_ref()
                    .map(|t| t.shallow_clone())
                    .unwrap_or_else(|| self.factor_view(s))
            } else {
                s.x.shallow_clone()
            };
            let (start_residual, goal_residual) =
                anchor_residuals(&self.factor_view(s), &s.start, &s.goal);
            out.push(FinishedPlan {
                latent_plan: plan.to_device(Device::Cpu),
                actions: rows,
                frames_png,
                boundary_residual: boundary_residual(&factors),
                start_residual,
                goal_residual,
                decode_seconds,
                inverse_dynamics_seconds: idm_seconds,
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

    /// Whether the denoisers give bit-identical rows for the first factors at batch sizes 1, 2
    /// and `max_factors` on this device: the EMA forward and its input gradient (the guidance
    /// backward), and the online forward. The condition for plans that do not depend on what
    /// else shares their batch (the rest of a step is per-request by construction).
    pub fn denoiser_is_batch_invariant(&self, max_factors: usize) -> Result<bool> {
        let device = self.device();
        let mut shape = vec![max_factors as i64, self.bundle.clip_frames() as i64];
        shape.extend(self.frame_shape());
        let numel: i64 = shape.iter().product();
        // Deterministic, varied inputs (no generator state touched).
        let x = (Tensor::arange(numel, (Kind::Float, device)) * 0.37)
            .sin()
            .view(shape.as_slice());
        let train_steps = self.bundle.schedule.train_steps() as i64;
        let t = (Tensor::arange(max_factors as i64, (Kind::Int64, device)) * 97 + 13)
            .remainder(train_steps);
        // Outputs of every checked call on the first `n` factors, flattened.
        let rows = |n: i64| -> Result<Vec<Tensor>> {
            let (x, t) = (
                x.narrow(0, 0, n).detach().set_requires_grad(true),
                t.narrow(0, 0, n),
            );
            // Both forwards as the steps run them (on the online thread when they overlap).
            let (out, online_out) = self.denoise(&x, &t, &mut StepTimings::default())?;
            let w = (out.sin() * 0.5).detach(); // a fixed, varied vector-Jacobian product
            let grad =
                Tensor::f_run_backward(&[&(&out * &w).sum(Kind::Float)], &[&x], false, false)?
                    .pop()
                    .expect("one input");
            let mut v = vec![out.detach(), grad];
            if self.bundle.online.is_some() {
                v.push(online_out);
            }
            Ok(v)
        };
        let full = rows(max_factors as i64)?;
        for n in [1, 2].into_iter().filter(|&n| n < max_factors as i64) {
            for (part, all) in rows(n)?.iter().zip(&full) {
                if !part.equal(&all.narrow(0, 0, n)) {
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
