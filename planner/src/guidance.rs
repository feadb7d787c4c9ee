//! Message passing on Tweedie estimates and Diffusion Sphere Guidance (paper §3.3).
//!
//! Factor tensors are `[n, T, C, h, w]`; `first_frame` / `last_frame` are the selectors `A_i` /
//! `B_i` applied to every factor at once (`[n, C, h, w]`); `s`, `g` are `[C, h, w]`.

use tch::Tensor;

/// `A_i x_i` for every factor.
pub fn first_frame(x: &Tensor) -> Tensor {
    x.select(1, 0)
}

/// `B_i x_i` for every factor.
pub fn last_frame(x: &Tensor) -> Tensor {
    let t = x.size()[1];
    x.select(1, t - 1)
}

/// The blocks of `Sigma^-1 x - eta` (c_i = 1) that are not identically zero, flattened:
/// `A_i x_i - B_{i-1} x_{i-1}` (with `B_0 x_0 := s`) and `B_i x_i - A_{i+1} x_{i+1}`
/// (with `A_{n+1} x_{n+1} := g`). `A_i^T` and `B_i^T` write distinct frames when T >= 2, so the
/// norm of this vector is the norm of the full residual.
fn sync_residual(x0: &Tensor, start: &Tensor, goal: &Tensor) -> Tensor {
    let n = x0.size()[0];
    let first = first_frame(x0);
    let last = last_frame(x0);
    let prev = Tensor::cat(&[start.unsqueeze(0), last.narrow(0, 0, n - 1)], 0);
    let next = Tensor::cat(&[first.narrow(0, 1, n - 1), goal.unsqueeze(0)], 0);
    Tensor::cat(
        &[(first - prev).flatten(0, -1), (last - next).flatten(0, -1)],
        0,
    )
}

/// `L_sync = ||Sigma^-1 x_{0|t} - eta||` (Eq. 11), without building `Sigma^-1`.
pub fn sync_loss(x0: &Tensor, start: &Tensor, goal: &Tensor) -> Tensor {
    sync_residual(x0, start, goal).norm()
}

/// `L_async` (Eq. 12): anchors to start and goal, forward messages `gamma^i ||sg(B_i x̂_i) -
/// A_{i+1} x_{i+1}||` and backward messages `gamma^{n-i} ||B_i x_i - sg(A_{i+1} x̂_{i+1})||`,
/// where `x̂` are the online model's estimates (targets, never differentiated).
pub fn async_loss(
    x0: &Tensor,
    x0_target: &Tensor,
    start: &Tensor,
    goal: &Tensor,
    gamma: f64,
) -> Tensor {
    let n = x0.size()[0];
    let first = first_frame(x0);
    let last = last_frame(x0);
    let anchors = (start - first.get(0)).norm() + (last.get(n - 1) - goal).norm();
    if n == 1 {
        return anchors;
    }
    let target = x0_target.detach();
    let target_first = first_frame(&target);
    let target_last = last_frame(&target);
    let per_boundary = |d: Tensor| d.flatten(1, -1).norm_scalaropt_dim(2.0, [1i64], false);
    let forward = per_boundary(target_last.narrow(0, 0, n - 1) - first.narrow(0, 1, n - 1));
    let backward = per_boundary(last.narrow(0, 0, n - 1) - target_first.narrow(0, 1, n - 1));
    let weights = |exponents: Vec<f64>| {
        Tensor::from_slice(
            &exponents
                .iter()
                .map(|e| gamma.powf(*e) as f32)
                .collect::<Vec<_>>(),
        )
        .to_device(x0.device())
    };
    let forward_w = weights((1..n).map(|i| i as f64).collect()); // gamma^i, i = 1..n-1
    let backward_w = weights((1..n).map(|i| (n - i) as f64).collect()); // gamma^{n-i}
    anchors
        + (forward * forward_w).sum(tch::Kind::Float)
        + (backward * backward_w).sum(tch::Kind::Float)
}

/// Diffusion Sphere Guidance step (Eq. 13): `d* = -r grad/||grad||`, `d_sample = sigma eps`,
/// `d_m = d_sample + g_r (d* - d_sample)`, `x_{t-1} = mu + r d_m/||d_m||`, `r = sqrt(s) sigma`,
/// with every norm over the whole request (all of its factors).
pub fn dsg_step(
    mu: &Tensor,
    grad: &Tensor,
    eps: &Tensor,
    sigma: f64,
    guidance_weight: f64,
) -> Tensor {
    if sigma == 0.0 {
        return mu.shallow_clone();
    }
    let radius = (mu.numel() as f64).sqrt() * sigma;
    let d_star = grad * (-radius) / grad.norm().clamp_min(1e-12);
    let d_sample = eps * sigma;
    let d_m = &d_sample + (d_star - &d_sample) * guidance_weight;
    mu + &d_m * radius / d_m.norm().clamp_min(1e-12)
}

/// Factors `[n, T, ...]` -> merged plan `[n(T-1)+1, ...]`, each boundary frame the mean of its
/// two copies.
pub fn merge_factors(x: &Tensor) -> Tensor {
    let size = x.size();
    let (n, t) = (size[0], size[1]);
    let first = first_frame(x);
    let last = last_frame(x);
    let mut frames = Vec::with_capacity(2 * n as usize + 1);
    frames.push(first.narrow(0, 0, 1));
    for i in 0..n {
        if i > 0 {
            frames.push(((last.get(i - 1) + first.get(i)) * 0.5).unsqueeze(0));
        }
        frames.push(x.get(i).narrow(0, 1, t - 2));
    }
    frames.push(last.narrow(0, n - 1, 1));
    Tensor::cat(&frames, 0)
}

/// Merged plan `[n(T-1)+1, ...]` -> overlapping factors `[n, T, ...]`.
pub fn split_factors(z: &Tensor, factors: i64, clip_frames: i64) -> Tensor {
    let chunks: Vec<Tensor> = (0..factors)
        .map(|i| z.narrow(0, i * (clip_frames - 1), clip_frames))
        .collect();
    Tensor::stack(&chunks, 0)
}

fn rms(d: &Tensor) -> f64 {
    if d.numel() == 0 {
        return 0.0;
    }
    f64::try_from(d.square().mean(tch::Kind::Float).sqrt()).unwrap_or(f64::NAN)
}

/// RMS of `B_i x_i - A_{i+1} x_{i+1}` over all inner boundaries (0 for a single factor).
pub fn boundary_residual(x: &Tensor) -> f64 {
    let n = x.size()[0];
    if n < 2 {
        return 0.0;
    }
    rms(&(last_frame(x).narrow(0, 0, n - 1) - first_frame(x).narrow(0, 1, n - 1)))
}

/// RMS of `A_1 x_1 - s` and of `B_n x_n - g`.
pub fn anchor_residuals(x: &Tensor, start: &Tensor, goal: &Tensor) -> (f64, f64) {
    let n = x.size()[0];
    (
        rms(&(first_frame(x).get(0) - start)),
        rms(&(last_frame(x).get(n - 1) - goal)),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    const OPTS: (Kind, Device) = (Kind::Double, Device::Cpu);

    fn max_abs(t: &Tensor) -> f64 {
        f64::try_from(t.abs().max()).unwrap()
    }

    /// Dense `Sigma^-1` and `eta` of Proposition 1 (c_i = 1) for a chain of `n` factors with `t`
    /// frames of `d` scalars, built block by block from explicit selector matrices.
    fn dense_system(n: usize, t: usize, d: usize, s: &Tensor, g: &Tensor) -> (Tensor, Tensor) {
        let m = t * d;
        let select = |frame: usize| {
            let a = Tensor::zeros([d as i64, m as i64], OPTS);
            for k in 0..d {
                let _ = a.get(k as i64).get((frame * d + k) as i64).fill_(1.0);
            }
            a
        };
        let (a, b) = (select(0), select(t - 1));
        let big = Tensor::zeros([(n * m) as i64, (n * m) as i64], OPTS);
        let eta = Tensor::zeros([(n * m) as i64], OPTS);
        let block = |i: usize, j: usize| {
            big.narrow(0, (i * m) as i64, m as i64)
                .narrow(1, (j * m) as i64, m as i64)
        };
        for i in 0..n {
            let diag = a.tr().matmul(&a) + b.tr().matmul(&b);
            block(i, i).copy_(&diag);
            if i + 1 < n {
                block(i, i + 1).copy_(&(-b.tr().matmul(&a)));
                block(i + 1, i).copy_(&(-a.tr().matmul(&b)));
            }
        }
        eta.narrow(0, 0, m as i64)
            .copy_(&a.tr().matmul(&s.flatten(0, -1)));
        eta.narrow(0, ((n - 1) * m) as i64, m as i64)
            .copy_(&b.tr().matmul(&g.flatten(0, -1)));
        (big, eta)
    }

    #[test]
    fn sync_loss_equals_dense_residual_norm_for_three_factors() {
        let (n, t, c, h, w) = (3usize, 4usize, 2i64, 1i64, 3i64);
        let d = (c * h * w) as usize;
        let x = Tensor::randn([n as i64, t as i64, c, h, w], OPTS);
        let s = Tensor::randn([c, h, w], OPTS);
        let g = Tensor::randn([c, h, w], OPTS);
        let (big, eta) = dense_system(n, t, d, &s, &g);
        let dense = (big.matmul(&x.flatten(0, -1)) - eta).norm();
        let ours = sync_loss(&x, &s, &g);
        assert!(max_abs(&(dense - ours)) < 1e-10);
    }

    #[test]
    fn async_loss_never_differentiates_targets() {
        let x = Tensor::randn([3, 4, 2, 2, 2], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let target =
            Tensor::randn([3, 4, 2, 2, 2], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let s = Tensor::randn([2, 2, 2], (Kind::Float, Device::Cpu));
        let g = Tensor::randn([2, 2, 2], (Kind::Float, Device::Cpu));
        let loss = async_loss(&x, &target, &s, &g, 0.6);
        let grads = Tensor::f_run_backward(&[&loss], &[&x, &target], false, true);
        // Gradient w.r.t. the target is undefined or zero: stop-gradient cut it from the graph.
        match grads {
            Err(_) => {}
            Ok(g) => assert!(!g[1].defined() || max_abs(&g[1]) == 0.0),
        }
        let gx = Tensor::run_backward(
            &[&async_loss(&x, &target, &s, &g, 0.6)],
            &[&x],
            false,
            false,
        );
        assert!(max_abs(&gx[0]) > 0.0);
    }

    #[test]
    fn async_loss_weights_messages_by_discount() {
        // Two factors: forward term gamma^1, backward term gamma^{2-1}; zero anchors.
        let x = Tensor::zeros([2, 2, 1, 1, 1], OPTS);
        let _ = x.get(1).get(0).fill_(1.0); // A_2 x_2 = 1, B_1 x_1 = 0
        let target = x.copy();
        let zero = Tensor::zeros([1, 1, 1], OPTS);
        let _ = x.get(1).get(1).fill_(0.0); // B_2 x_2 = g = 0
        let loss = f64::try_from(async_loss(&x, &target, &zero, &zero, 0.5)).unwrap();
        // forward: 0.5 * |0 - 1|, backward: 0.5 * |0 - 1|, anchors 0.
        assert!((loss - 1.0).abs() < 1e-12, "loss {loss}");
    }

    #[test]
    fn dsg_step_lands_on_the_sphere_of_radius_r() {
        let mu = Tensor::randn([2, 4, 3, 2, 2], OPTS);
        let grad = Tensor::randn([2, 4, 3, 2, 2], OPTS);
        let eps = Tensor::randn([2, 4, 3, 2, 2], OPTS);
        for (sigma, g_r) in [(0.3, 0.6), (1.0, 0.0), (0.05, 1.0)] {
            let x = dsg_step(&mu, &grad, &eps, sigma, g_r);
            let r = (mu.numel() as f64).sqrt() * sigma;
            let dist = f64::try_from((&x - &mu).norm()).unwrap();
            assert!(
                (dist - r).abs() < 1e-9 * r.max(1.0),
                "sigma {sigma}: {dist} vs {r}"
            );
        }
        // g_r = 1: pure steepest descent direction.
        let x = dsg_step(&mu, &grad, &eps, 0.3, 1.0);
        let dir = (&x - &mu) / (&x - &mu).norm();
        let want = -(&grad) / grad.norm();
        assert!(max_abs(&(dir - want)) < 1e-9);
        assert!(dsg_step(&mu, &grad, &eps, 0.0, 0.6).equal(&mu));
    }

    #[test]
    fn merge_and_split_round_trip_and_average_boundaries() {
        let z = Tensor::randn([3 * 3 + 1, 2, 1, 1], OPTS);
        let x = split_factors(&z, 3, 4);
        assert_eq!(x.size(), vec![3, 4, 2, 1, 1]);
        assert!(merge_factors(&x).allclose(&z, 1e-12, 1e-12, false));
        let y = x.copy();
        let _ = y.get(0).get(3).fill_(1.0);
        let _ = y.get(1).get(0).fill_(3.0);
        let merged = merge_factors(&y);
        assert_eq!(merged.size()[0], 10);
        assert!(max_abs(&(merged.get(3) - 2.0)) < 1e-12);
        assert_eq!(boundary_residual(&x), 0.0);
        assert!(boundary_residual(&y) > 0.0);
    }
}
