//! Message passing on Tweedie estimates and Diffusion Sphere Guidance (paper §3.3).
//!
//! Factor tensors are `[n, T, C, h, w]` (or `[F, T, C, h, w]` for a batch of requests, see
//! `FactorBatch`); `first_frame` / `last_frame` are the selectors `A_i` / `B_i` applied to every
//! factor at once (`[n, C, h, w]`); `end_frames` stacks both as rows `[2F, D]`, `D = C*h*w`.
//! Starts and goals travel as `anchors` `[2R, D]`: request by request, its start then its goal.

use tch::Tensor;

use crate::batch::FactorBatch;
use crate::error::Result;

/// `A_i x_i` for every factor.
pub fn first_frame(x: &Tensor) -> Tensor {
    x.select(1, 0)
}

/// `B_i x_i` for every factor.
pub fn last_frame(x: &Tensor) -> Tensor {
    let t = x.size()[1];
    x.select(1, t - 1)
}

/// `A_i x_i` and `B_i x_i` of every factor as rows `[2F, D]`: row `2j` is factor `j`'s first
/// frame, row `2j + 1` its last (needs `T >= 2`).
pub fn end_frames(x: &Tensor) -> Tensor {
    let t = x.size()[1];
    assert!(t >= 2, "a clip has a first and a last frame");
    x.slice(1, 0, t, t - 1).flatten(0, 1).flatten(1, -1)
}

/// The rows of `Sigma^-1 x_{0|t} - eta` (Eq. 11, `c_i = 1`) that are not identically zero, per
/// factor: `A_i x_i - B_{i-1} x_{i-1}` (`A_1 x_1 - s`) and `B_i x_i - A_{i+1} x_{i+1}` (`B_n x_n -
/// g`), `[2F, D]`. `ends` are the end frames being differentiated; `neighbours` the end frames the
/// other side is read from: `ends` again for `L_sync`, the online model's (stop-gradient) for
/// `L_async`, whose rows are then the messages `sg(B_{i-1} x̂_{i-1}) - A_i x_i` (up to sign) and
/// `B_i x_i - sg(A_{i+1} x̂_{i+1})`.
pub fn chain_residuals(
    batch: &FactorBatch,
    ends: &Tensor,
    neighbours: &Tensor,
    anchors: &Tensor,
) -> Tensor {
    ends - Tensor::cat(&[neighbours, anchors], 0).index_select(0, &batch.neighbour_row)
}

/// `[2F]` squared L2 norm of each row of `[2F, D]` rows.
pub fn squared_rows(rows: &Tensor) -> Tensor {
    rows.square().sum_dim_intlist(1, false, rows.kind())
}

/// `L_sync = ||Sigma^-1 x_{0|t} - eta||` (Eq. 11) per request `[R]`, without building `Sigma^-1`,
/// and the gradient of their sum w.r.t. the end frames `[2F, D]`, from `residuals =
/// chain_residuals(ends, ends)` and their `squared_rows`. `A_i^T` and `B_i^T` write distinct
/// frames, so `L_sync^2` is the sum of the squared residual rows; an inner mismatch appears in two
/// rows with opposite signs, so row `p`'s gradient is `w_p S_p / L_sync` with `w_p = 2` for inner
/// rows, 1 for the anchor rows.
pub fn sync_loss(batch: &FactorBatch, residuals: &Tensor, squared: &Tensor) -> (Tensor, Tensor) {
    let loss = batch.sum_rows_per_request(squared).sqrt();
    // A request with no mismatch at all has a zero gradient (0 / 1e-15), not 0 / 0.
    let per_row = loss.clamp_min(1e-15).index_select(0, &batch.request_of_row);
    let grad = residuals * (&batch.sync_row_weight / per_row.unsqueeze(1));
    (loss, grad)
}

/// The weights of one request's `2n` end-frame rows in `L_async` (Eq. 12), in row order: 1 for the
/// anchors (`A_1 x_1`, `B_n x_n`), `gamma^i` for the forward message over 1-based boundary `i` into
/// factor `i + 1` (its `A` row), `gamma^{n-i}` for the backward message over boundary `i` into
/// factor `i` (its `B` row); computed in float64 and rounded to float32.
pub fn async_weights(factors: usize, gamma: f64) -> Vec<f32> {
    let n = factors;
    (0..n)
        .flat_map(|k| {
            let into_first = if k == 0 { 1.0 } else { gamma.powf(k as f64) };
            let into_last = if k == n - 1 {
                1.0
            } else {
                gamma.powf((n - k - 1) as f64)
            };
            [into_first as f32, into_last as f32]
        })
        .collect()
}

/// `L_async` (Eq. 12) per request `[R]`, and the gradient of their sum w.r.t. `ends` `[2F, D]`:
/// anchors `||A_1 x_1 - s||`, `||B_n x_n - g||`, forward messages `gamma^i ||sg(B_i x̂_i) - A_{i+1}
/// x_{i+1}||` and backward messages `gamma^{n-i} ||B_i x_i - sg(A_{i+1} x̂_{i+1})||`:
/// `chain_residuals` of `ends` against the end frames of `targets` `[F, T, C, h, w]` (the online
/// model's estimates, never differentiated), row `p` weighted `w_p` (`weights` `[2F]`, each
/// request's `async_weights`); row `p`'s gradient is `w_p Y_p / ||Y_p||`.
pub fn async_loss(
    batch: &FactorBatch,
    ends: &Tensor,
    targets: &Tensor,
    anchors: &Tensor,
    weights: &Tensor,
) -> (Tensor, Tensor) {
    let residuals = chain_residuals(batch, ends, &end_frames(&targets.detach()), anchors);
    let norms = residuals.norm_scalaropt_dim(2.0, [1i64], false);
    let loss = batch.sum_rows_per_request(&(&norms * weights));
    // A row with no mismatch has a zero gradient (0 / 1e-30), not 0 / 0.
    let grad = &residuals * (weights / norms.clamp_min(1e-30)).unsqueeze(1);
    (loss, grad)
}

/// `[F, T, C, h, w]` gradient w.r.t. the factors whose end frames have gradient `ends_grad`
/// `[2F, D]` (zero on the other frames): the vector for the model's vector-Jacobian product.
pub fn scatter_end_frames(ends_grad: &Tensor, like: &Tensor) -> Tensor {
    let size = like.size();
    let (f, t) = (size[0], size[1]);
    let mut ends_shape = vec![f, 2];
    ends_shape.extend(&size[2..]);
    let grad = Tensor::zeros_like(like);
    grad.slice(1, 0, t, t - 1)
        .copy_(&ends_grad.view(ends_shape.as_slice()));
    grad
}

/// Diffusion Sphere Guidance step (Eq. 13) per request: `d* = -r grad/||grad||`, `d_sample =
/// sigma eps`, `d_m = d_sample + g_r (d* - d_sample)`, `x_{t-1} = mu + r d_m/||d_m||`,
/// `r = sqrt(S) sigma`, with every norm over the whole request (all of its factors).
///
/// With `c = (1 - g_r) sigma` and `k = -g_r r / ||grad||`, `d_m = c eps + k grad`, so `||d_m||^2 =
/// c^2 <eps, eps> + 2 c k <eps, grad> + k^2 <grad, grad>` and `x_{t-1} = mu + (r c / ||d_m||) eps +
/// (r k / ||d_m||) grad`: the three inner products are summed per factor on the device and per
/// request on the host (float64, factor order, `FactorBatch::request_sums`), the scalars computed
/// in float64 and applied as float32 columns. A request with `sigma = 0` (its last step) has
/// `r = 0` and gets `mu`.
pub fn dsg_step(
    batch: &FactorBatch,
    mu: &Tensor,
    grad: &Tensor,
    eps: &Tensor,
    sigmas: &[f64],
    guidance_weights: &[f64],
) -> Result<Tensor> {
    let per_factor_numel: i64 = mu.size()[1..].iter().product();
    let f = batch.total_factors();
    let elementwise = Tensor::stack(&[eps * eps, eps * grad, grad * grad], 0).flatten(2, -1);
    let per_factor = Vec::<f32>::try_from(
        elementwise
            .sum_dim_intlist(2, false, elementwise.kind())
            .flatten(0, -1),
    )?;
    let [eps_eps, eps_grad, grad_grad] =
        [0, 1, 2].map(|i| batch.request_sums(&per_factor[i * f..(i + 1) * f]));
    let columns: Vec<[f64; 2]> = (0..batch.requests())
        .map(|r| {
            let (sigma, g_r) = (sigmas[r], guidance_weights[r]);
            let radius = ((batch.factors()[r] as i64 * per_factor_numel) as f64).sqrt() * sigma;
            let c = (1.0 - g_r) * sigma;
            let k = -g_r * radius / grad_grad[r].sqrt().max(1e-12);
            let d_m_squared = c * c * eps_eps[r] + 2.0 * c * k * eps_grad[r] + k * k * grad_grad[r];
            let scale = radius / d_m_squared.max(0.0).sqrt().max(1e-12);
            [scale * c, scale * k]
        })
        .collect();
    let [eps_weight, grad_weight] = batch.per_factor_columns(&columns);
    Ok(mu.addcmul(eps, &eps_weight).addcmul(grad, &grad_weight))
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

    /// `anchors` `[2R, D]` of starts and goals `[R, C, h, w]` (start, goal, request by request).
    fn anchors(s: &Tensor, g: &Tensor) -> Tensor {
        Tensor::stack(&[s, g], 1).flatten(0, 1).flatten(1, -1)
    }

    /// `[2F]` async weights of a batch.
    fn weights(b: &FactorBatch, gammas: &[f64]) -> Tensor {
        let w: Vec<f32> = (b.factors().iter().zip(gammas))
            .flat_map(|(&n, &gamma)| async_weights(n, gamma))
            .collect();
        Tensor::from_slice(&w)
    }

    fn sync_of_residuals(b: &FactorBatch, residuals: &Tensor) -> (Tensor, Tensor) {
        sync_loss(b, residuals, &squared_rows(residuals))
    }

    /// `L_sync` of factors `x` (the residuals against themselves).
    fn sync_of(b: &FactorBatch, x: &Tensor, s: &Tensor, g: &Tensor) -> Tensor {
        let ends = end_frames(x);
        sync_of_residuals(b, &chain_residuals(b, &ends, &ends, &anchors(s, g))).0
    }

    fn async_of(
        b: &FactorBatch,
        x: &Tensor,
        target: &Tensor,
        s: &Tensor,
        g: &Tensor,
        gammas: &[f64],
    ) -> Tensor {
        async_loss(
            b,
            &end_frames(x),
            target,
            &anchors(s, g),
            &weights(b, gammas),
        )
        .0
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

    /// Three requests of 3, 1 and 2 factors (`T = 4`) with online-model targets, and their
    /// discounts.
    const MIXED: [usize; 3] = [3, 1, 2];
    const MIXED_GAMMAS: [f64; 3] = [0.6, 0.9, 0.3];

    fn mixed_batch() -> (FactorBatch, Tensor, Tensor, Tensor, Tensor) {
        let (b, x, s, g) = batch_of(&MIXED, 4, [2, 2, 1]);
        let target = Tensor::randn(x.size(), OPTS);
        (b, x, s, g, target)
    }

    #[test]
    fn sync_loss_equals_dense_residual_norm_per_request() {
        let (t, c, h, w) = (4usize, 2i64, 1i64, 3i64);
        let d = (c * h * w) as usize;
        let factors = [3usize, 1, 2];
        let (b, x, s, g) = batch_of(&factors, t as i64, [c, h, w]);
        let ours = sync_of(&b, &x, &s, &g);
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
        let (factors, gammas) = (MIXED, MIXED_GAMMAS);
        let (b, x, s, g, target) = mixed_batch();
        let ours = async_of(&b, &x, &target, &s, &g, &gammas);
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
        let loss = || async_of(&b, &x, &target, &s, &g, &[0.6]).sum(Kind::Float);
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
        let loss = f64::try_from(async_of(&b, &x, &target, &zero, &zero, &[0.5]).get(0)).unwrap();
        // forward: 0.5 * |0 - 1|, backward: 0.5 * |0 - 1|, anchors 0.
        assert!((loss - 1.0).abs() < 1e-12, "loss {loss}");
    }

    #[test]
    fn sync_loss_has_a_zero_gradient_at_zero_mismatch() {
        let b = FactorBatch::new(&[2], Device::Cpu);
        let ends = end_frames(&Tensor::zeros([2, 3, 1, 1, 1], (Kind::Float, Device::Cpu)));
        let zero = Tensor::zeros([2, 1], (Kind::Float, Device::Cpu));
        let (loss, grad) = sync_of_residuals(&b, &chain_residuals(&b, &ends, &ends, &zero));
        assert_eq!(f64::try_from(loss.get(0)).unwrap(), 0.0);
        assert_eq!(max_abs(&grad), 0.0);
        let target = Tensor::zeros([2, 3, 1, 1, 1], (Kind::Float, Device::Cpu));
        let (loss, grad) = async_loss(&b, &ends, &target, &zero, &weights(&b, &[0.6]));
        assert_eq!(f64::try_from(loss.get(0)).unwrap(), 0.0);
        assert_eq!(max_abs(&grad), 0.0);
    }

    #[test]
    fn closed_form_gradients_equal_autograd() {
        let gammas = MIXED_GAMMAS;
        let (b, x, s, g, target) = mixed_batch();
        let a = anchors(&s, &g);
        let ends = end_frames(&x).set_requires_grad(true);
        let autograd = |loss: &Tensor| {
            Tensor::run_backward(&[&loss.sum(Kind::Double)], &[&ends], false, false)
                .pop()
                .unwrap()
        };
        let (loss, grad) = sync_of_residuals(&b, &chain_residuals(&b, &ends, &ends, &a));
        assert!(max_abs(&(autograd(&loss) - grad)) < 1e-12);
        let (loss, grad) = async_loss(&b, &ends, &target, &a, &weights(&b, &gammas));
        assert!(max_abs(&(autograd(&loss) - grad)) < 1e-12);
        // Back to the factors: only the first and last frames carry gradient.
        let ends_grad = Tensor::randn(ends.size(), OPTS);
        let xg = x.detach().set_requires_grad(true);
        let want = Tensor::run_backward(
            &[&(end_frames(&xg) * &ends_grad).sum(Kind::Double)],
            &[&xg],
            false,
            false,
        )
        .pop()
        .unwrap();
        assert!(scatter_end_frames(&ends_grad, &x).equal(&want));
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
        let x = dsg_step(&b, &mu, &grad, &eps, &sigmas, &weights).unwrap();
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
        let x = dsg_step(&b, &mu, &grad, &eps, &[0.0, 0.5, 0.0], &weights).unwrap();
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
