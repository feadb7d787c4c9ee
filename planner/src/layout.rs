//! How a plan's latents are held between steps: as `n` overlapping factors `[n,T,C,h,w]` (the
//! paper's compositional method and the unguided baseline), or as the merged chain `[L,C,h,w]`
//! (DiffCollage/GSC: joint denoising in noisy space, averaged overlaps, start/goal inpainting).
//! The sampler calls these methods where the two differ.

use tch::Tensor;

use crate::guidance::{merge_factors, split_factors};
use crate::plan::Method;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LatentLayout {
    Factors,
    Chain,
}

impl LatentLayout {
    pub fn of(method: Method) -> Self {
        match method {
            Method::DiffCollage => Self::Chain,
            Method::Compositional(_) | Method::Unguided => Self::Factors,
        }
    }

    /// The initial noise, drawn over the merged chain `z` (`[L,C,h,w]`), in this layout.
    pub fn from_chain(self, z: Tensor, factors: i64, clip_frames: i64) -> Tensor {
        match self {
            Self::Factors => split_factors(&z, factors, clip_frames),
            Self::Chain => z,
        }
    }

    /// Latents `x` of this layout as factors `[n,T,C,h,w]`: what the denoiser sees.
    pub fn factors(self, x: &Tensor, factors: i64, clip_frames: i64) -> Tensor {
        match self {
            Self::Factors => x.shallow_clone(),
            Self::Chain => split_factors(x, factors, clip_frames),
        }
    }

    /// Latents `x` of this layout as the merged plan `[L,C,h,w]`.
    pub fn chain(self, x: &Tensor) -> Tensor {
        match self {
            Self::Factors => merge_factors(x),
            Self::Chain => x.shallow_clone(),
        }
    }

    /// The Tweedie estimate an unguided step moves toward, in this layout, from the per-factor
    /// `x0`: `x0` itself, or for the chain its overlaps averaged and its end frames inpainted with
    /// the start and goal.
    pub fn target(self, x0: &Tensor, start: &Tensor, goal: &Tensor) -> Tensor {
        match self {
            Self::Factors => x0.shallow_clone(),
            Self::Chain => {
                let merged = merge_factors(x0);
                let l = merged.size()[0];
                Tensor::cat(
                    &[
                        start.unsqueeze(0),
                        merged.narrow(0, 1, l - 2),
                        goal.unsqueeze(0),
                    ],
                    0,
                )
            }
        }
    }

    /// The factors whose boundary disagreement a finished plan reports: its own (`x`), or for the
    /// chain, which agrees with itself by construction, the last step's per-factor estimate.
    pub fn boundary_factors(self, x_factors: &Tensor, factor_tweedie: Option<&Tensor>) -> Tensor {
        match (self, factor_tweedie) {
            (Self::Chain, Some(t)) => t.shallow_clone(),
            _ => x_factors.shallow_clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn both_layouts_hold_the_same_chain() {
        let (n, t) = (3, 4);
        let z = Tensor::randn([n * (t - 1) + 1, 2, 2, 2], (Kind::Float, Device::Cpu));
        for layout in [LatentLayout::Factors, LatentLayout::Chain] {
            let x = layout.from_chain(z.shallow_clone(), n, t);
            assert!(layout.chain(&x).equal(&z), "{layout:?}");
            assert!(
                layout.factors(&x, n, t).equal(&split_factors(&z, n, t)),
                "{layout:?}"
            );
        }
    }

    #[test]
    fn the_chains_target_is_inpainted_with_start_and_goal() {
        let (n, t) = (2, 3);
        let x0 = Tensor::randn([n, t, 2, 2, 2], (Kind::Float, Device::Cpu));
        let (start, goal) = (
            Tensor::zeros([2, 2, 2], (Kind::Float, Device::Cpu)),
            Tensor::ones([2, 2, 2], (Kind::Float, Device::Cpu)),
        );
        let chain = LatentLayout::Chain.target(&x0, &start, &goal);
        let merged = merge_factors(&x0);
        assert_eq!(chain.size(), merged.size());
        assert!(chain.get(0).equal(&start));
        assert!(chain.get(-1).equal(&goal));
        assert!(chain.narrow(0, 1, 3).equal(&merged.narrow(0, 1, 3)));
        assert!(LatentLayout::Factors.target(&x0, &start, &goal).equal(&x0));
    }
}
