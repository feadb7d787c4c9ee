//! Cosine noise schedule, explicit timestep lists and DDIM (eta = 1) coefficients.

/// `alphas_cumprod` of the cosine (`squaredcos_cap_v2`) schedule over `N` training steps.
#[derive(Debug, Clone)]
pub struct CosineSchedule {
    alphas_cumprod: Vec<f64>,
}

impl CosineSchedule {
    pub fn new(train_steps: usize) -> Self {
        let abar = |u: f64| {
            ((u + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        let n = train_steps as f64;
        let mut acc = 1.0;
        let alphas_cumprod = (0..train_steps)
            .map(|i| {
                let beta = (1.0 - abar((i + 1) as f64 / n) / abar(i as f64 / n)).min(0.999);
                acc *= 1.0 - beta;
                acc
            })
            .collect();
        Self { alphas_cumprod }
    }

    pub fn train_steps(&self) -> usize {
        self.alphas_cumprod.len()
    }

    /// `abar_t`; `t = -1` means "before the first noising step" (`abar = 1`).
    pub fn alpha_bar(&self, t: i64) -> f64 {
        if t < 0 {
            1.0
        } else {
            self.alphas_cumprod[t as usize]
        }
    }

    /// Descending, evenly spaced integer timesteps from `N-1` to `0` (docs/sampler.md); never the
    /// "leading" spacing that skips the high-noise end.
    pub fn timesteps(&self, steps: usize) -> Vec<i64> {
        let n = self.train_steps() as i64;
        let k = steps as i64;
        assert!((1..=n).contains(&k), "sampling steps must be in 1..=N");
        if k == 1 {
            return vec![n - 1];
        }
        (0..k)
            .map(|i| (2 * (n - 1) * (k - 1 - i) + (k - 1)) / (2 * (k - 1)))
            .collect()
    }

    /// DDIM coefficients for the step `t -> t_prev` with eta = 1.
    pub fn ddim(&self, t: i64, t_prev: i64) -> DdimCoefficients {
        let a_t = self.alpha_bar(t);
        let a_prev = self.alpha_bar(t_prev);
        let sigma = ((1.0 - a_prev) / (1.0 - a_t)).sqrt() * (1.0 - a_t / a_prev).max(0.0).sqrt();
        let (sqrt_alpha_bar, sqrt_one_minus_alpha_bar) = (a_t.sqrt(), (1.0 - a_t).sqrt());
        let (sqrt_alpha_bar_prev, direction) = (
            a_prev.sqrt(),
            (1.0 - a_prev - sigma * sigma).max(0.0).sqrt(),
        );
        DdimCoefficients {
            sqrt_alpha_bar_prev,
            direction,
            sigma,
            x0_weight: sqrt_alpha_bar_prev - direction * sqrt_alpha_bar / sqrt_one_minus_alpha_bar,
            x_t_weight: direction / sqrt_one_minus_alpha_bar,
        }
    }
}

/// `mu = sqrt_alpha_bar_prev * x0 + direction * eps_hat`, `eps_hat = (x_t - sqrt_alpha_bar x0) /
/// sqrt_one_minus_alpha_bar`, `x_{t-1} = mu + sigma * noise` (NOTES §1; the paper's Eq. 5 writes
/// `abar_t` where `abar_prev` belongs). The mean is computed as `x0_weight * x0 + x_t_weight * x_t`,
/// the same expression with its scalars folded in float64.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DdimCoefficients {
    pub sqrt_alpha_bar_prev: f64,
    pub direction: f64,
    pub sigma: f64,
    /// `sqrt_alpha_bar_prev - direction * sqrt_alpha_bar / sqrt_one_minus_alpha_bar`.
    pub x0_weight: f64,
    /// `direction / sqrt_one_minus_alpha_bar`.
    pub x_t_weight: f64,
}

impl DdimCoefficients {
    /// The DDIM mean `mu_{t-1}` given the Tweedie estimate `x0` of `x_t`.
    pub fn mean(&self, x_t: &tch::Tensor, x0: &tch::Tensor) -> tch::Tensor {
        x0 * self.x0_weight + x_t * self.x_t_weight
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Kind, Tensor};

    #[test]
    fn cosine_schedule_matches_reference_values() {
        let s = CosineSchedule::new(500);
        assert!(
            (s.alpha_bar(299) - 0.341).abs() < 1e-3,
            "abar[299] = {}",
            s.alpha_bar(299)
        );
        assert!(s.alpha_bar(499) < 1e-6, "abar[499] = {}", s.alpha_bar(499));
        assert!(s.alpha_bar(0) > 0.999);
        assert!(
            (1..500).all(|t| s.alpha_bar(t) < s.alpha_bar(t - 1)),
            "strictly decreasing"
        );
    }

    #[test]
    fn timesteps_cover_the_whole_trained_range() {
        let s = CosineSchedule::new(500);
        for k in [1usize, 2, 7, 50, 300, 500] {
            let ts = s.timesteps(k);
            assert_eq!(ts.len(), k);
            assert_eq!(ts[0], 499, "starts from pure noise for k={k}");
            if k > 1 {
                assert_eq!(*ts.last().unwrap(), 0);
            }
            assert!(
                ts.windows(2).all(|w| w[0] > w[1]),
                "strictly descending for k={k}"
            );
        }
        assert_eq!(s.timesteps(500), (0..500).rev().collect::<Vec<_>>());
    }

    #[test]
    fn ddim_step_recovers_x0_when_eps_is_exact() {
        let s = CosineSchedule::new(500);
        let x0 = Tensor::randn([2, 3, 4], (Kind::Double, tch::Device::Cpu));
        let eps = Tensor::randn([2, 3, 4], (Kind::Double, tch::Device::Cpu));
        let ts = s.timesteps(10);
        for w in ts.windows(2) {
            let (t, t_prev) = (w[0], w[1]);
            let a = s.alpha_bar(t);
            let x_t = &x0 * a.sqrt() + &eps * (1.0 - a).sqrt();
            let c = s.ddim(t, t_prev);
            // With the exact x0 (hence exact eps) and the noise term equal to eps, the step lands
            // on the forward-process sample at t_prev for the same (x0, eps) mix of variance.
            let mu = c.mean(&x_t, &x0);
            let expected = &x0 * c.sqrt_alpha_bar_prev + &eps * c.direction;
            assert!(f64::try_from((&mu - &expected).abs().max()).unwrap() < 1e-10);
            let total_var = c.direction.powi(2) + c.sigma.powi(2);
            assert!((total_var - (1.0 - s.alpha_bar(t_prev))).abs() < 1e-10);
        }
        // Last step: x_{-1} = mu = x0 exactly.
        let c = s.ddim(ts[9], -1);
        assert_eq!(c.sigma, 0.0);
        let x_t = &x0 * s.alpha_bar(0).sqrt() + &eps * (1.0 - s.alpha_bar(0)).sqrt();
        let mu = c.mean(&x_t, &x0);
        assert!(f64::try_from((&mu - &x0).abs().max()).unwrap() < 1e-10);
    }
}
