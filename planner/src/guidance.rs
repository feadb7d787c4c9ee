//! Message passing on Tweedie estimates and Diffusion Sphere Guidance (paper §3.3).
//!
//! Factor tensors are `[n, T, C, h, w]` (or `[F, T, C, h, w]` for a batch of requests, see
//! `FactorBatch`); `first_frame` / `last_frame` are the selectors `A_i` / `B_i` applied to every
//! factor at once (`[n, C, h, w]`); `s`, `g` are `[C, h, w]` (`[R, C, h, w]` for a batch).

use tch::Tensor;

use crate::batch::FactorBatch;

/// `A_i x_i` for every factor.
pub fn first_frame(x: &Tensor) -> Tensor {
    x.select(1, 0)
}

/// `B_i x_i` for every factor.
pub fn last_frame(x: &Tensor) -> Tensor {
    let t = x.size()[1];
    x.select(1, t - 1)
}

/// The rows of `Sigma^-1 x_{0|t} - eta` (c_i = 1) that are not identically zero, for every request
/// of a batch: `A_1 x_1 - s` and `B_n x_n - g` (`[R, D]`), and `B_i x_i - A_{i+1} x_{i+1}` for
/// every inner boundary (`[B, D]`), `D = C*h*w`; with the selected frames they came from.
pub struct Mismatches {
    /// `A_i x_i`, `B_i x_i` of every factor, flattened: `[F, D]`.
    pub first: Tensor,
    pub last: Tensor,
    pub start: Tensor,
    pub goal: Tensor,
    pub inner: Tensor,
}

/// `x0` `[F, T, C, h, w]`, `starts`, `goals` `[R, C, h, w]`.
pub fn mismatches(batch: &FactorBatch, x0: &Tensor, starts: &Tensor, goals: &Tensor) -> Mismatches {
    let first = first_frame(x0).flatten(1, -1);
    let last = last_frame(x0).flatten(1, -1);
    Mismatches {
        start: first.index_select(0, &batch.first_factor) - starts.flatten(1, -1),
        goal: last.index_select(0, &batch.last_factor) - goals.flatten(1, -1),
        inner: inner_mismatches(batch, &first, &last),
        first,
        last,
    }
}

/// `[B, D]`: `B_i x_i - A_{i+1} x_{i+1}` for every inner boundary, from the flattened frames.
pub fn inner_mismatches(batch: &FactorBatch, first: &Tensor, last: &Tensor) -> Tensor {
    last.index_select(0, &batch.boundary_left) - first.index_select(0, &batch.boundary_right)
}

fn row_norms(rows: &Tensor) -> Tensor {
    rows.norm_scalaropt_dim(2.0, [1i64], false)
}

fn row_squares(rows: &Tensor) -> Tensor {
    rows.square().sum_dim_intlist(1, false, rows.kind())
}

/// `[R]` sum of `||B_i x_i - A_{i+1} x_{i+1}||^2` over each request's inner boundaries
/// (`Mismatches::inner`).
pub fn inner_squared_sums(batch: &FactorBatch, inner: &Tensor) -> Tensor {
    batch.sum_per_request(&batch.request_of_boundary, &row_squares(inner))
}

/// `L_sync = ||Sigma^-1 x_{0|t} - eta||` (Eq. 11) per request, without building `Sigma^-1`:
/// `A_i^T` and `B_i^T` write distinct frames when T >= 2, and each inner mismatch appears in two
/// blocks (once per side), so `L_sync^2 = |A_1 x_1 - s|^2 + |B_n x_n - g|^2 + 2 sum_i |B_i x_i -
/// A_{i+1} x_{i+1}|^2`.
pub fn sync_loss(batch: &FactorBatch, m: &Mismatches) -> Tensor {
    let squared =
        row_squares(&m.start) + row_squares(&m.goal) + inner_squared_sums(batch, &m.inner) * 2.0;
    // clamp: d sqrt(u)/du at u = 0 would be inf; the loss is then 0 and so is its gradient.
    squared.clamp_min(1e-30).sqrt()
}

/// `L_async` (Eq. 12) per request: anchors to start and goal, forward messages `gamma^i
/// ||sg(B_i x̂_i) - A_{i+1} x_{i+1}||` and backward messages `gamma^{n-i} ||B_i x_i - sg(A_{i+1}
/// x̂_{i+1})||`, where `x̂` are the online model's estimates (targets, never differentiated) and
/// `gamma` is each request's discount.
pub fn async_loss(
    batch: &FactorBatch,
    x0_target: &Tensor,
    m: &Mismatches,
    gammas: &[f64],
) -> Tensor {
    let anchors = row_norms(&m.start) + row_norms(&m.goal);
    if !batch.has_boundaries() {
        return anchors;
    }
    let (first, last) = (&m.first, &m.last);
    let target = x0_target.detach();
    let target_first = first_frame(&target).flatten(1, -1);
    let target_last = last_frame(&target).flatten(1, -1);
    let (left, right) = (&batch.boundary_left, &batch.boundary_right);
    let forward = row_norms(&(target_last.index_select(0, left) - first.index_select(0, right)));
    let backward = row_norms(&(last.index_select(0, left) - target_first.index_select(0, right)));
    let forward_w = batch.boundary_weights(|r, i| gammas[r].powf(i as f64));
    let backward_w = batch.boundary_weights(|r, i| gammas[r].powf((batch.factors()[r] - i) as f64));
    anchors
        + batch.sum_per_request(
            &batch.request_of_boundary,
            &(forward * forward_w + backward * backward_w),
        )
}

/// Diffusion Sphere Guidance step (Eq. 13) per request: `d* = -r grad/||grad||`, `d_sample =
/// sigma eps`, `d_m = d_sample + g_r (d* - d_sample)`, `x_{t-1} = mu + r d_m/||d_m||`,
/// `r = sqrt(S) sigma`, with every norm over the whole request (all of its factors). A request
/// with `sigma = 0` (its last step) gets `mu`.
pub fn dsg_step(
    batch: &FactorBatch,
    mu: &Tensor,
    grad: &Tensor,
    eps: &Tensor,
    sigmas: &[f64],
    guidance_weights: &[f64],
) -> Tensor {
    let per_factor_numel: i64 = mu.size()[1..].iter().product();
    let rows: Vec<[f64; 3]> = (batch.factors().iter().zip(sigmas).zip(guidance_weights))
        .map(|((&n, &sigma), &g_r)| {
            [
                ((n as i64 * per_factor_numel) as f64).sqrt() * sigma,
                sigma,
                g_r,
            ]
        })
        .collect();
    let [radius, sigma, g_r] = batch.per_factor_columns(&rows);
    let norm = |v: &Tensor| batch.per_factor(&batch.squared_norms(v).sqrt().clamp_min(1e-12));
    let d_star = grad * (-&radius / norm(grad));
    let d_sample = eps * &sigma;
    let d_m = &d_sample + (d_star - &d_sample) * g_r;
    let x = mu + &d_m * (radius / norm(&d_m));
    // A request at its last step (sigma = 0) gets exactly mu, whatever its gradient.
    x.where_self(&sigma.ne(0.0), mu)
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
        let _ = eta
            .narrow(0, ((n - 1) * m) as i64, m as i64)
            .g_add_(&b.tr().matmul(&g.flatten(0, -1))); // the same block when n = 1
        (big, eta)
    }

    /// A batch of requests with `factors[r]` factors each: `x` `[F,T,C,h,w]`, starts, goals.
    fn batch_of(
        factors: &[usize],
        t: i64,
        frame: [i64; 3],
    ) -> (FactorBatch, Tensor, Tensor, Tensor) {
        let b = FactorBatch::new(factors, Device::Cpu);
        let [c, h, w] = frame;
        let f = b.total_factors() as i64;
        let r = factors.len() as i64;
        (
            b,
            Tensor::randn([f, t, c, h, w], OPTS),
            Tensor::randn([r, c, h, w], OPTS),
            Tensor::randn([r, c, h, w], OPTS),
        )
    }

    #[test]
    fn sync_loss_equals_dense_residual_norm_per_request() {
        let (t, c, h, w) = (4usize, 2i64, 1i64, 3i64);
        let d = (c * h * w) as usize;
        let factors = [3usize, 1, 2];
        let (b, x, s, g) = batch_of(&factors, t as i64, [c, h, w]);
        let ours = sync_loss(&b, &mismatches(&b, &x, &s, &g));
        for (r, &n) in factors.iter().enumerate() {
            let (big, eta) = dense_system(n, t, d, &s.get(r as i64), &g.get(r as i64));
            let dense = (big.matmul(&b.slice(&x, r).flatten(0, -1)) - eta).norm();
            assert!(
                max_abs(&(dense - ours.get(r as i64))) < 1e-10,
                "request {r}"
            );
        }
    }

    #[test]
    fn async_loss_matches_the_formula_per_request() {
        let factors = [3usize, 1, 2];
        let gammas = [0.6, 0.9, 0.3];
        let (b, x, s, g) = batch_of(&factors, 4, [2, 2, 1]);
        let target = Tensor::randn(x.size(), OPTS);
        let ours = async_loss(&b, &target, &mismatches(&b, &x, &s, &g), &gammas);
        let norm = |t: Tensor| f64::try_from(t.norm()).unwrap();
        for (r, &n) in factors.iter().enumerate() {
            let (xr, tr) = (b.slice(&x, r), b.slice(&target, r));
            let (first, last) = (
                |t: &Tensor, i: usize| t.get(i as i64).get(0),
                |t: &Tensor, i: usize| t.get(i as i64).get(-1),
            );
            let mut want =
                norm(s.get(r as i64) - first(&xr, 0)) + norm(last(&xr, n - 1) - g.get(r as i64));
            for i in 1..n {
                // 1-based boundary i sits between 0-based factors i-1 and i.
                want += gammas[r].powi(i as i32) * norm(last(&tr, i - 1) - first(&xr, i));
                want += gammas[r].powi((n - i) as i32) * norm(last(&xr, i - 1) - first(&tr, i));
            }
            let got = f64::try_from(ours.get(r as i64)).unwrap();
            // The discount weights are float32.
            assert!(
                (got - want).abs() < 1e-6 * want,
                "request {r}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn async_loss_never_differentiates_targets() {
        let b = FactorBatch::new(&[3], Device::Cpu);
        let x = Tensor::randn([3, 4, 2, 2, 2], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let target =
            Tensor::randn([3, 4, 2, 2, 2], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let s = Tensor::randn([1, 2, 2, 2], (Kind::Float, Device::Cpu));
        let g = Tensor::randn([1, 2, 2, 2], (Kind::Float, Device::Cpu));
        let loss = || async_loss(&b, &target, &mismatches(&b, &x, &s, &g), &[0.6]).sum(Kind::Float);
        let grads = Tensor::f_run_backward(&[&loss()], &[&x, &target], false, true);
        // Gradient w.r.t. the target is undefined or zero: stop-gradient cut it from the graph.
        match grads {
            Err(_) => {}
            Ok(g) => assert!(!g[1].defined() || max_abs(&g[1]) == 0.0),
        }
        let gx = Tensor::run_backward(&[&loss()], &[&x], false, false);
        assert!(max_abs(&gx[0]) > 0.0);
    }

    #[test]
    fn async_loss_weights_messages_by_discount() {
        // Two factors: forward term gamma^1, backward term gamma^{2-1}; zero anchors.
        let b = FactorBatch::new(&[2], Device::Cpu);
        let x = Tensor::zeros([2, 2, 1, 1, 1], OPTS);
        let _ = x.get(1).get(0).fill_(1.0); // A_2 x_2 = 1, B_1 x_1 = 0
        let target = x.copy();
        let zero = Tensor::zeros([1, 1, 1, 1], OPTS);
        let _ = x.get(1).get(1).fill_(0.0); // B_2 x_2 = g = 0
        let m = mismatches(&b, &x, &zero, &zero);
        let loss = f64::try_from(async_loss(&b, &target, &m, &[0.5]).get(0)).unwrap();
        // forward: 0.5 * |0 - 1|, backward: 0.5 * |0 - 1|, anchors 0.
        assert!((loss - 1.0).abs() < 1e-12, "loss {loss}");
    }

    #[test]
    fn sync_loss_has_a_zero_gradient_at_zero_mismatch() {
        let b = FactorBatch::new(&[2], Device::Cpu);
        let x = Tensor::zeros([2, 3, 1, 1, 1], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let zero = Tensor::zeros([1, 1, 1, 1], (Kind::Float, Device::Cpu));
        let loss = sync_loss(&b, &mismatches(&b, &x, &zero, &zero)).sum(Kind::Float);
        let grad = Tensor::run_backward(&[&loss], &[&x], false, false)
            .pop()
            .unwrap();
        assert_eq!(max_abs(&grad), 0.0);
    }

    #[test]
    fn dsg_step_lands_each_request_on_its_sphere() {
        let factors = [2usize, 1, 3];
        let (sigmas, weights) = ([0.3, 1.0, 0.05], [0.6, 0.0, 1.0]);
        let b = FactorBatch::new(&factors, Device::Cpu);
        let shape = [6, 4, 3, 2, 2];
        let (mu, grad, eps) = (
            Tensor::randn(shape, OPTS),
            Tensor::randn(shape, OPTS),
            Tensor::randn(shape, OPTS),
        );
        let x = dsg_step(&b, &mu, &grad, &eps, &sigmas, &weights);
        for (r, &n) in factors.iter().enumerate() {
            let d = b.slice(&x, r) - b.slice(&mu, r);
            let radius = ((n * 4 * 3 * 2 * 2) as f64).sqrt() * sigmas[r];
            let dist = f64::try_from(d.norm()).unwrap();
            assert!(
                (dist - radius).abs() < 1e-6 * radius.max(1.0),
                "request {r}: {dist} vs {radius}"
            );
        }
        // g_r = 1: pure steepest descent direction (request 2).
        let d = b.slice(&x, 2) - b.slice(&mu, 2);
        let g2 = b.slice(&grad, 2);
        assert!(max_abs(&(&d / d.norm() + &g2 / g2.norm())) < 1e-6);
        // sigma = 0 (a request's last step): exactly the mean.
        let x = dsg_step(&b, &mu, &grad, &eps, &[0.0, 0.5, 0.0], &weights);
        assert!(b.slice(&x, 0).equal(&b.slice(&mu, 0)));
        assert!(b.slice(&x, 2).equal(&b.slice(&mu, 2)));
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
