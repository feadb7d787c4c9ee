//! The thread plan and the warm-up: every module run once at the batch sizes it will see, and
//! the start-up check of the execution mode.

use cvp_planner::observation::Observation;
use cvp_planner::plan::defaults;
use cvp_planner::{Device, Execution, MessagePassing, Method, PlanSpec, Sampler, ThreadPlan};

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
pub fn warm_up(sampler: &Sampler, max_batch_factors: usize) -> cvp_planner::Result<WarmUp> {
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
        guidance_weight: defaults::GUIDANCE_WEIGHT as f64,
        discount: defaults::DISCOUNT as f64,
        seed: 0,
        warm: None,
    };
    let guided = Method::Compositional(MessagePassing::SyncAsync);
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
