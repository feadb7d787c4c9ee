//! Message passing on Tweedie estimates and Diffusion Sphere Guidance (paper §3.3).
//!
//! Factor tensors are `[n, T, C, h, w]` (or `[F, T, C, h, w]` for a batch of requests, see
//! `FactorBatch`); `first_frame` / `last_frame` are the selectors `A_i` / `B_i` applied to every
//! factor at once (`[n, C, h, w]`). The losses work on the host, on `end_frames`: both selectors
//! as row-major float32 rows `[2F, D]`, `D = C*h*w`, which are small whatever the model (two
//! frames per factor), so a step's losses cost one copy each way instead of dozens of tensor
//! ops. Starts and goals travel as `anchors` `[2R, D]`: request by request, its start then its
//! goal. Reductions run in float64 from the float32 rows (docs/sampler.md).

use std::ops::Range;

use tch::Tensor;

use crate::batch::FactorBatch;
use crate::error::Result;
use crate::plan::MessagePassing;
use crate::schedule::DdimCoefficients;

/// `A_i x_i` for every factor.
pub fn first_frame(x: &Tensor) -> Tensor {
    x.select(1, 0)
}

/// `B_i x_i` for every factor.
pub fn last_frame(x: &Tensor) -> Tensor {
    let t = x.size()[1];
    x.select(1, t - 1)
}

/// `A_i x_i` and `B_i x_i` of every factor of a float32 `[F, T, C, h, w]` as host rows `[2F, D]`:
/// row `2j` is factor `j`'s first frame, row `2j + 1` its last (needs `T >= 2`); one copy.
pub fn end_frames(x: &Tensor) -> Result<Vec<f32>> {
    let t = x.size()[1];
    assert!(t >= 2, "a clip has a first and a last frame");
    let ends = x.slice(1, 0, t, t - 1);
    let numel = ends.numel();
    let mut rows = vec![0f32; numel];
    ends.f_copy_data(&mut rows, numel)?;
    Ok(rows)
}

/// Row `p` of row-major rows of `d` values.
fn row(rows: &[f32], d: usize, p: usize) -> &[f32] {
    &rows[p * d..(p + 1) * d]
}

/// Rows `range` of row-major rows of `d` values.
fn rows_of(rows: &[f32], d: usize, range: Range<usize>) -> &[f32] {
    &rows[range.start * d..range.end * d]
}

/// `||v||^2` summed in float64 (each square of a float32 is exact in float64).
fn squared_norm(v: &[f32]) -> f64 {
    v.iter().map(|&x| x as f64 * x as f64).sum()
}

/// The rows of `Sigma^-1 x_{0|t} - eta` (Eq. 11, `c_i = 1`) that are not identically zero, per
/// factor: `A_i x_i - B_{i-1} x_{i-1}` (`A_1 x_1 - s`) and `B_i x_i - A_{i+1} x_{i+1}` (`B_n x_n -
/// g`), `[2F, D]`. `ends` are the end frames being differentiated; `neighbours` the end frames the
/// other side is read from: `ends` again for `L_sync`, the online model's (stop-gradient) for
/// `L_async`, whose rows are then the messages `sg(B_{i-1} x̂_{i-1}) - A_i x_i` (up to sign) and
/// `B_i x_i - sg(A_{i+1} x̂_{i+1})`.
pub fn chain_residuals(
    batch: &FactorBatch,
    ends: &[f32],
    neighbours: &[f32],
    anchors: &[f32],
) -> Vec<f32> {
    let (d, rows) = (batch.frame_numel(), 2 * batch.total_factors());
    let mut out = Vec::with_capacity(rows * d);
    for (p, &q) in batch.neighbour_row.iter().enumerate() {
        let other = if q < rows {
            row(neighbours, d, q)
        } else {
            row(anchors, d, q - rows)
        };
        out.extend(row(ends, d, p).iter().zip(other).map(|(a, b)| a - b));
    }
    out
}

/// Per request, `sum_j ||B_j x_j - A_{j+1} x_{j+1}||^2` over its inner boundaries (float64), from
/// end-frame rows (0 for a single factor).
pub fn inner_boundary_squares(batch: &FactorBatch, ends: &[f32]) -> Vec<f64> {
    let d = batch.frame_numel();
    let mismatch = |j: usize| {
        let (last, next_first) = (row(ends, d, 2 * j + 1), row(ends, d, 2 * j + 2));
        (last.iter().zip(next_first))
            .map(|(a, b)| {
                let m = (a - b) as f64;
                m * m
            })
            .sum::<f64>()
    };
    batch
        .ranges()
        .map(|f| (f.start..f.end - 1).map(mismatch).sum())
        .collect()
}

/// `L_sync = ||Sigma^-1 x_{0|t} - eta||` (Eq. 11) per request, without building `Sigma^-1`, and the
/// gradient of their sum w.r.t. the end frames `[2F, D]`, from `residuals = chain_residuals(ends,
/// ends)`. `A_i^T` and `B_i^T` write distinct frames, so `L_sync^2` is the sum of the squared
/// residual rows; an inner mismatch appears in two rows with opposite signs, so row `p`'s gradient
/// is `w_p S_p / L_sync` with `w_p = 2` for inner rows, 1 for the anchor rows.
pub fn sync_loss(batch: &FactorBatch, residuals: &[f32]) -> (Vec<f64>, Vec<f32>) {
    let d = batch.frame_numel();
    let mut losses = Vec::with_capacity(batch.requests());
    let mut grad = Vec::with_capacity(residuals.len());
    for rows in batch.row_ranges() {
        let loss = squared_norm(rows_of(residuals, d, rows.clone())).sqrt();
        for p in rows {
            // A request with no mismatch at all has a zero gradient (0 / 1e-15), not 0 / 0.
            let scale = (batch.sync_row_weight[p] as f64 / loss.max(1e-15)) as f32;
            grad.extend(row(residuals, d, p).iter().map(|&v| v * scale));
        }
        losses.push(loss);
    }
    (losses, grad)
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

/// `L_async` (Eq. 12) per request, and the gradient of their sum w.r.t. `ends` `[2F, D]`: anchors
/// `||A_1 x_1 - s||`, `||B_n x_n - g||`, forward messages `gamma^i ||sg(B_i x̂_i) - A_{i+1}
/// x_{i+1}||` and backward messages `gamma^{n-i} ||B_i x_i - sg(A_{i+1} x̂_{i+1})||`:
/// `chain_residuals` of `ends` against `target_ends` (the online model's end frames, never
/// differentiated), row `p` weighted `w_p` (`weights` `[2F]`, each request's `async_weights`); row
/// `p`'s gradient is `w_p Y_p / ||Y_p||`.
pub fn async_loss(
    batch: &FactorBatch,
    ends: &[f32],
    target_ends: &[f32],
    anchors: &[f32],
    weights: &[f32],
) -> (Vec<f64>, Vec<f32>) {
    let d = batch.frame_numel();
    let residuals = chain_residuals(batch, ends, target_ends, anchors);
    let mut losses = Vec::with_capacity(batch.requests());
    let mut grad = Vec::with_capacity(residuals.len());
    for rows in batch.row_ranges() {
        let mut loss = 0.0;
        for p in rows {
            let (y, w) = (row(&residuals, d, p), weights[p] as f64);
            let norm = squared_norm(y).sqrt();
            loss += w * norm;
            // A row with no mismatch has a zero gradient (0 / 1e-30), not 0 / 0.
            let scale = (w / norm.max(1e-30)) as f32;
            grad.extend(y.iter().map(|&v| v * scale));
        }
        losses.push(loss);
    }
    (losses, grad)
}

/// Each request's guidance loss, by its message passing: `L_sync + L_async`, `L_sync` or
/// `L_async` (Algorithm 1), and the gradient of their sum w.r.t. `ends` `[2F, D]`.
pub fn guidance_loss(
    batch: &FactorBatch,
    passing: &[MessagePassing],
    ends: &[f32],
    target_ends: &[f32],
    anchors: &[f32],
    async_row_weights: &[f32],
) -> (Vec<f64>, Vec<f32>) {
    let d = batch.frame_numel();
    let rows = 2 * batch.total_factors();
    assert_eq!(
        passing.len(),
        batch.requests(),
        "one message passing per request"
    );
    assert_eq!(
        (ends.len(), target_ends.len()),
        (rows * d, rows * d),
        "end-frame rows"
    );
    assert_eq!(
        anchors.len(),
        2 * batch.requests() * d,
        "a start and a goal per request"
    );
    assert_eq!(async_row_weights.len(), rows, "a weight per end-frame row");
    let (sync, sync_grad) = sync_loss(batch, &chain_residuals(batch, ends, ends, anchors));
    let (asynchronous, async_grad) =
        async_loss(batch, ends, target_ends, anchors, async_row_weights);
    let mut losses = Vec::with_capacity(batch.requests());
    let mut grad = Vec::with_capacity(ends.len());
    for ((r, rows), &mp) in batch.row_ranges().enumerate().zip(passing) {
        let (s, a) = (
            rows_of(&sync_grad, d, rows.clone()),
            rows_of(&async_grad, d, rows),
        );
        match mp {
            MessagePassing::SyncAsync => {
                losses.push(sync[r] + asynchronous[r]);
                grad.extend(s.iter().zip(a).map(|(s, a)| s + a));
            }
            MessagePassing::Sync => {
                losses.push(sync[r]);
                grad.extend_from_slice(s);
            }
            MessagePassing::Async => {
                losses.push(asynchronous[r]);
                grad.extend_from_slice(a);
            }
        }
    }
    (losses, grad)
}

/// `[F, T, C, h, w]` gradient w.r.t. the factors whose end frames have gradient `ends_grad`
/// `[2F, D]` (zero on the other frames), on `like`'s device: the vector for the model's
/// vector-Jacobian product.
pub fn scatter_end_frames(ends_grad: &[f32], like: &Tensor) -> Tensor {
    let size = like.size();
    let (f, t) = (size[0], size[1]);
    let mut ends_shape = vec![f, 2];
    ends_shape.extend(&size[2..]);
    let grad = Tensor::zeros_like(like);
    grad.slice(1, 0, t, t - 1).copy_(
        &Tensor::from_slice(ends_grad)
            .view(ends_shape.as_slice())
            .to_device(like.device()),
    );
    grad
}

/// Diffusion Sphere Guidance step (Eq. 13) per request: `d* = -r grad/||grad||`, `d_sample =
/// sigma eps`, `d_m = d_sample + g_r (d* - d_sample)`, `x_{t-1} = mu + r d_m/||d_m||`,
/// `r = sqrt(S) sigma`, with every norm over the whole request (all of its factors) and `mu`,
/// `sigma` the request's DDIM step (`ddim`, on `x_t` and its Tweedie estimate `x0`).
///
/// With `c = (1 - g_r) sigma` and `k = -g_r r / ||grad||`, `d_m = c eps + k grad`, so `||d_m||^2 =
/// c^2 <eps, eps> + 2 c k <eps, grad> + k^2 <grad, grad>` and `x_{t-1} = mu + (r c / ||d_m||) eps +
/// (r k / ||d_m||) grad`: the three inner products are summed per factor on the device and per
/// request on the host (float64, factor order, `FactorBatch::request_sums`), the scalars computed
/// in float64 and applied as float32 columns, from one upload with the DDIM mean's:
/// `(x0 * x0_weight).addcmul(x_t, x_t_weight).addcmul(eps, ..).addcmul(grad, ..)`. A request with
/// `sigma = 0` (its last step) has `r = 0` and gets `mu`.
pub fn dsg_step(
    batch: &FactorBatch,
    ddim: &[DdimCoefficients],
    x_t: &Tensor,
    x0: &Tensor,
    grad: &Tensor,
    eps: &Tensor,
    guidance_weights: &[f64],
) -> Result<Tensor> {
    let per_factor_numel: i64 = x0.size()[1..].iter().product();
    let f = batch.total_factors();
    let elementwise = Tensor::stack(&[eps * eps, eps * grad, grad * grad], 0).flatten(2, -1);
    let per_factor = Vec::<f32>::try_from(
        elementwise
            .sum_dim_intlist(2, false, elementwise.kind())
            .flatten(0, -1),
    )?;
    let [eps_eps, eps_grad, grad_grad] =
        [0, 1, 2].map(|i| batch.request_sums(&per_factor[i * f..(i + 1) * f]));
    let columns: Vec<[f64; 4]> = (0..batch.requests())
        .map(|r| {
            let (step, g_r) = (&ddim[r], guidance_weights[r]);
            let radius =
                ((batch.factors()[r] as i64 * per_factor_numel) as f64).sqrt() * step.sigma;
            let c = (1.0 - g_r) * step.sigma;
            let k = -g_r * radius / grad_grad[r].sqrt().max(1e-12);
            let d_m_squared = c * c * eps_eps[r] + 2.0 * c * k * eps_grad[r] + k * k * grad_grad[r];
            let scale = radius / d_m_squared.max(0.0).sqrt().max(1e-12);
            [step.x0_weight, step.x_t_weight, scale * c, scale * k]
        })
        .collect();
    let [x0_weight, x_t_weight, eps_weight, grad_weight] = batch.per_factor_columns(&columns);
    let mu = (x0 * x0_weight).addcmul(x_t, &x_t_weight);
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

    /// Float32 values of any tensor as flat host rows.
    fn host(t: &Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(t.to_kind(Kind::Float).flatten(0, -1)).unwrap()
    }

    /// `anchors` `[2R, D]` of starts and goals `[R, C, h, w]` (start, goal, request by request).
    fn anchors(s: &Tensor, g: &Tensor) -> Vec<f32> {
        host(&Tensor::stack(&[s, g], 1))
    }

    /// `[2F]` async weights of a batch.
    fn weights(b: &FactorBatch, gammas: &[f64]) -> Vec<f32> {
        (b.factors().iter().zip(gammas))
            .flat_map(|(&n, &gamma)| async_weights(n, gamma))
            .collect()
    }

    /// A batch of requests with `factors[r]` factors each: float32 `x` `[F,T,C,h,w]`, the online
    /// model's `target` of the same shape, starts and goals `[R,C,h,w]`.
    struct Batch {
        b: FactorBatch,
        x: Tensor,
        target: Tensor,
        s: Tensor,
        g: Tensor,
    }

    fn batch_of(factors: &[usize], t: i64, frame: [i64; 3]) -> Batch {
        let [c, h, w] = frame;
        let b = FactorBatch::new(factors, (c * h * w) as usize, Device::Cpu);
        let (f, r) = (b.total_factors() as i64, factors.len() as i64);
        let float = (Kind::Float, Device::Cpu);
        Batch {
            b,
            x: Tensor::randn([f, t, c, h, w], float),
            target: Tensor::randn([f, t, c, h, w], float),
            s: Tensor::randn([r, c, h, w], float),
            g: Tensor::randn([r, c, h, w], float),
        }
    }

    impl Batch {
        fn sync(&self) -> (Vec<f64>, Vec<f32>) {
            let ends = end_frames(&self.x).unwrap();
            let a = anchors(&self.s, &self.g);
            sync_loss(&self.b, &chain_residuals(&self.b, &ends, &ends, &a))
        }

        fn asynchronous(&self, gammas: &[f64]) -> (Vec<f64>, Vec<f32>) {
            async_loss(
                &self.b,
                &end_frames(&self.x).unwrap(),
                &end_frames(&self.target).unwrap(),
                &anchors(&self.s, &self.g),
                &weights(&self.b, gammas),
            )
        }

        fn guidance(&self, passing: &[MessagePassing], gammas: &[f64]) -> (Vec<f64>, Vec<f32>) {
            guidance_loss(
                &self.b,
                passing,
                &end_frames(&self.x).unwrap(),
                &end_frames(&self.target).unwrap(),
                &anchors(&self.s, &self.g),
                &weights(&self.b, gammas),
            )
        }
    }

    /// The oracles, in float64 from the paper's formulas, on request `r`'s factors `x` (which may
    /// require grad) and its online targets: `L_sync` through the dense `Sigma^-1` and `eta`...
    fn dense_sync(x: &Tensor, s: &Tensor, g: &Tensor) -> Tensor {
        let size = x.size();
        let (n, t, d) = (size[0] as usize, size[1] as usize, s.numel());
        let (big, eta) = dense_system(n, t, d, s, g);
        (big.matmul(&x.flatten(0, -1)) - eta).norm()
    }

    /// ... and `L_async` term by term (Eq. 12).
    fn formula_async(x: &Tensor, target: &Tensor, s: &Tensor, g: &Tensor, gamma: f64) -> Tensor {
        let n = x.size()[0];
        let (first, last) = (
            |t: &Tensor, i: i64| t.get(i).get(0),
            |t: &Tensor, i: i64| t.get(i).get(-1),
        );
        let mut loss = (s - first(x, 0)).norm() + (last(x, n - 1) - g).norm();
        for i in 1..n {
            // 1-based boundary i sits between 0-based factors i-1 and i; float32 weights.
            let forward = gamma.powi(i as i32) as f32 as f64;
            let backward = gamma.powi((n - i) as i32) as f32 as f64;
            loss += (last(target, i - 1) - first(x, i)).norm() * forward;
            loss += (last(x, i - 1) - first(target, i)).norm() * backward;
        }
        loss
    }

    /// Three requests of 3, 1 and 2 factors (`T = 4`), their discounts and message passing.
    const MIXED: [usize; 3] = [3, 1, 2];
    const MIXED_GAMMAS: [f64; 3] = [0.6, 0.9, 0.3];
    const MIXED_PASSING: [MessagePassing; 3] = [
        MessagePassing::SyncAsync,
        MessagePassing::Sync,
        MessagePassing::Async,
    ];

    fn mixed_batch() -> Batch {
        batch_of(&MIXED, 4, [2, 2, 1])
    }

    fn double(t: &Tensor) -> Tensor {
        t.to_kind(Kind::Double)
    }

    fn close(got: f64, want: f64) -> bool {
        (got - want).abs() <= 1e-6 * want.abs().max(1.0)
    }

    #[test]
    fn sync_loss_equals_dense_residual_norm_per_request() {
        let m = batch_of(&MIXED, 4, [2, 1, 3]);
        let (ours, _) = m.sync();
        for (r, &ours_r) in ours.iter().enumerate().take(MIXED.len()) {
            let (s, g) = (double(&m.s.get(r as i64)), double(&m.g.get(r as i64)));
            let want = f64::try_from(dense_sync(&double(&m.b.slice(&m.x, r)), &s, &g)).unwrap();
            assert!(close(ours_r, want), "request {r}: {ours_r} vs {want}");
        }
    }

    #[test]
    fn async_loss_matches_the_formula_per_request() {
        let m = mixed_batch();
        let (ours, _) = m.asynchronous(&MIXED_GAMMAS);
        for (r, &gamma) in MIXED_GAMMAS.iter().enumerate() {
            let (x, target) = (m.b.slice(&m.x, r), m.b.slice(&m.target, r));
            let (s, g) = (m.s.get(r as i64), m.g.get(r as i64));
            let want = formula_async(
                &double(&x),
                &double(&target),
                &double(&s),
                &double(&g),
                gamma,
            );
            let want = f64::try_from(want).unwrap();
            assert!(close(ours[r], want), "request {r}: {} vs {want}", ours[r]);
        }
    }

    #[test]
    fn async_loss_weights_messages_by_discount() {
        // Two factors: forward term gamma^1, backward term gamma^{2-1}; zero anchors.
        let b = FactorBatch::new(&[2], 1, Device::Cpu);
        let x = Tensor::zeros([2, 2, 1, 1, 1], (Kind::Float, Device::Cpu));
        let _ = x.get(1).get(0).fill_(1.0); // A_2 x_2 = 1, B_1 x_1 = 0
        let target = end_frames(&x).unwrap();
        let _ = x.get(1).get(1).fill_(0.0); // B_2 x_2 = g = 0
        let w = async_weights(2, 0.5);
        let (loss, _) = async_loss(&b, &end_frames(&x).unwrap(), &target, &[0.0, 0.0], &w);
        // forward: 0.5 * |0 - 1|, backward: 0.5 * |0 - 1|, anchors 0.
        assert!((loss[0] - 1.0).abs() < 1e-12, "loss {}", loss[0]);
    }

    #[test]
    fn losses_have_a_zero_gradient_at_zero_mismatch() {
        let b = FactorBatch::new(&[2], 1, Device::Cpu);
        let ends = end_frames(&Tensor::zeros([2, 3, 1, 1, 1], (Kind::Float, Device::Cpu))).unwrap();
        let zero = [0f32; 2];
        let (loss, grad) = sync_loss(&b, &chain_residuals(&b, &ends, &ends, &zero));
        assert_eq!((loss[0], grad.iter().any(|&v| v != 0.0)), (0.0, false));
        let (loss, grad) = async_loss(&b, &ends, &ends, &zero, &async_weights(2, 0.6));
        assert_eq!((loss[0], grad.iter().any(|&v| v != 0.0)), (0.0, false));
    }

    #[test]
    fn closed_form_gradients_equal_autograd_of_the_formulas() {
        let m = mixed_batch();
        let (losses, ends_grad) = m.guidance(&MIXED_PASSING, &MIXED_GAMMAS);
        // The oracle: each request's loss by its message passing, differentiated w.r.t. x only
        // (the targets are constants), back to the factors through `scatter_end_frames`.
        let x = double(&m.x).set_requires_grad(true);
        let mut total = Tensor::zeros([], OPTS);
        for (r, &mp) in MIXED_PASSING.iter().enumerate() {
            let (xr, target) = (m.b.slice(&x, r), double(&m.b.slice(&m.target, r)));
            let (s, g) = (double(&m.s.get(r as i64)), double(&m.g.get(r as i64)));
            let sync = || dense_sync(&xr, &s, &g);
            let asynchronous = || formula_async(&xr, &target, &s, &g, MIXED_GAMMAS[r]);
            let loss = match mp {
                MessagePassing::SyncAsync => sync() + asynchronous(),
                MessagePassing::Sync => sync(),
                MessagePassing::Async => asynchronous(),
            };
            let want = f64::try_from(&loss).unwrap();
            assert!(
                close(losses[r], want),
                "request {r}: {} vs {want}",
                losses[r]
            );
            total += loss;
        }
        let want = Tensor::run_backward(&[&total], &[&x], false, false)
            .pop()
            .unwrap();
        let got = double(&scatter_end_frames(&ends_grad, &m.x));
        assert!(max_abs(&(got - want)) < 1e-5);
    }

    #[test]
    fn a_requests_loss_does_not_depend_on_its_batch() {
        let m = mixed_batch();
        let (losses, grad) = m.guidance(&MIXED_PASSING, &MIXED_GAMMAS);
        let d = m.b.frame_numel();
        for ((r, rows), &mp) in m.b.row_ranges().enumerate().zip(&MIXED_PASSING) {
            let alone = Batch {
                b: FactorBatch::new(&[MIXED[r]], d, Device::Cpu),
                x: m.b.slice(&m.x, r),
                target: m.b.slice(&m.target, r),
                s: m.s.narrow(0, r as i64, 1),
                g: m.g.narrow(0, r as i64, 1),
            };
            let (loss, alone_grad) = alone.guidance(&[mp], &MIXED_GAMMAS[r..=r]);
            assert_eq!(loss[0].to_bits(), losses[r].to_bits(), "request {r}");
            assert_eq!(alone_grad, rows_of(&grad, d, rows), "request {r}");
        }
    }

    #[test]
    fn inner_boundary_squares_sum_the_inner_mismatches() {
        let m = mixed_batch();
        let squares = inner_boundary_squares(&m.b, &end_frames(&m.x).unwrap());
        for (r, &n) in MIXED.iter().enumerate() {
            let x = double(&m.b.slice(&m.x, r));
            let want = if n < 2 {
                0.0
            } else {
                let n = n as i64;
                let mismatch =
                    last_frame(&x).narrow(0, 0, n - 1) - first_frame(&x).narrow(0, 1, n - 1);
                f64::try_from(mismatch.square().sum(Kind::Double)).unwrap()
            };
            assert!(
                close(squares[r], want),
                "request {r}: {} vs {want}",
                squares[r]
            );
        }
    }

    #[test]
    fn scatter_end_frames_is_the_end_frames_transpose() {
        let m = mixed_batch();
        let ends_grad: Vec<f32> = (0..end_frames(&m.x).unwrap().len())
            .map(|i| i as f32)
            .collect();
        let xg = m.x.detach().set_requires_grad(true);
        let t = xg.size()[1];
        let ends = xg.slice(1, 0, t, t - 1).flatten(0, -1);
        let objective = (ends * Tensor::from_slice(&ends_grad)).sum(Kind::Float);
        let want = Tensor::run_backward(&[&objective], &[&xg], false, false)
            .pop()
            .unwrap();
        assert!(scatter_end_frames(&ends_grad, &m.x).equal(&want));
    }

    #[test]
    fn dsg_step_lands_each_request_on_its_sphere() {
        let factors = [2usize, 1, 3];
        let schedule = crate::schedule::CosineSchedule::new(500);
        let ddim = [
            schedule.ddim(400, 300),
            schedule.ddim(499, 450),
            schedule.ddim(20, 10),
        ];
        let weights = [0.6, 0.0, 1.0];
        let b = FactorBatch::new(&factors, 12, Device::Cpu);
        let shape = [6, 4, 3, 2, 2];
        let [x_t, x0, grad, eps] = [0; 4].map(|_| Tensor::randn(shape, OPTS));
        let x = dsg_step(&b, &ddim, &x_t, &x0, &grad, &eps, &weights).unwrap();
        let mean = |r: usize, c: &DdimCoefficients| c.mean(&b.slice(&x_t, r), &b.slice(&x0, r));
        for (r, &n) in factors.iter().enumerate() {
            let d = b.slice(&x, r) - mean(r, &ddim[r]);
            let radius = ((n * 4 * 3 * 2 * 2) as f64).sqrt() * ddim[r].sigma;
            let dist = f64::try_from(d.norm()).unwrap();
            assert!(
                (dist - radius).abs() < 1e-6 * radius.max(1.0),
                "request {r}: {dist} vs {radius}"
            );
        }
        // g_r = 1: pure steepest descent direction (request 2).
        let d = b.slice(&x, 2) - mean(2, &ddim[2]);
        let g2 = b.slice(&grad, 2);
        assert!(max_abs(&(&d / d.norm() + &g2 / g2.norm())) < 1e-6);
        // sigma = 0 (a request's last step): the DDIM mean, each request with its own.
        let last = [
            schedule.ddim(5, -1),
            schedule.ddim(60, 30),
            schedule.ddim(0, -1),
        ];
        let x = dsg_step(&b, &last, &x_t, &x0, &grad, &eps, &weights).unwrap();
        for r in [0, 2] {
            assert!(
                max_abs(&(b.slice(&x, r) - mean(r, &last[r]))) < 1e-6,
                "request {r}"
            );
        }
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
