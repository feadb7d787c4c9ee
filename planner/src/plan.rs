//! What a plan request asks for, in the planner's terms (the service validates it into these).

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
    /// Every method, the paper's first.
    pub const ALL: [Method; 5] = [
        Method::Compositional(MessagePassing::SyncAsync),
        Method::Compositional(MessagePassing::Sync),
        Method::Compositional(MessagePassing::Async),
        Method::DiffCollage,
        Method::Unguided,
    ];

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
    /// Replanning: start from a previous plan instead of pure noise.
    pub warm: Option<WarmStart>,
}

/// A replan's warm start from the previous plan (SDEdit-style; docs/sampler.md, "Warm starts"):
/// the prior is noised to `t* = level (N - 1)` and denoised from there, so only the sampling
/// steps at or below t* run; frames 1..=`frozen_frames` are held to the prior at every step.
#[derive(Debug, Clone, PartialEq)]
pub struct WarmStart {
    /// The previous plan's merged latents from the frame the robot is at on, `[L', C, h, w]`:
    /// the prior x0 of the new plan's first L' frames (past L', the goal; frame 0, the start).
    pub prior: crate::HostTensor,
    /// t* / (N - 1), in (0, 1]; 1 is a cold start from the prior's noise level N - 1.
    pub level: f64,
    pub frozen_frames: usize,
}

impl PlanSpec {
    pub fn merged_frames(&self, clip_frames: usize) -> usize {
        self.factors * (clip_frames - 1) + 1
    }
}

/// The options' defaults where a request leaves them out: the paper's `g_r = 0.6`, `gamma = 0.6`
/// and 3 factors (capped by the server's `--max-factors`). The server, its warm-up and the tests
/// read them here.
pub mod defaults {
    pub const FACTORS: u32 = 3;
    pub const GUIDANCE_WEIGHT: f32 = 0.6;
    pub const DISCOUNT: f32 = 0.6;
}
