//! Requests stacked along the factor axis of one `[F, T, C, h, w]` batch (`F = sum n_r`): request
//! `r` owns factors `offset_r .. offset_r + n_r`. The index tensors here let the losses, DSG and
//! residuals of every request in a step run as a fixed number of tensor ops, however many
//! requests share the batch.

use tch::{Device, Tensor};

pub struct FactorBatch {
    factors: Vec<usize>,
    total: usize,
    device: Device,
    /// `[F]`: the request each factor belongs to.
    pub(crate) request_of_factor: Tensor,
    /// `[B]` inner boundaries `B_i x_i | A_{i+1} x_{i+1}`: the factor on each side, its request.
    pub(crate) boundary_left: Tensor,
    pub(crate) boundary_right: Tensor,
    pub(crate) request_of_boundary: Tensor,
    /// `(request, i)` of each inner boundary, `i = 1..n-1` (1-based, as in the paper).
    boundaries: Vec<(usize, usize)>,
    /// `[R]`: each request's first and last factor.
    pub(crate) first_factor: Tensor,
    pub(crate) last_factor: Tensor,
}

fn index_tensor(values: Vec<i64>, device: Device) -> Tensor {
    Tensor::from_slice(&values).to_device(device)
}

impl FactorBatch {
    pub fn new(factors: &[usize], device: Device) -> Self {
        assert!(
            factors.iter().all(|&n| n >= 1),
            "every request has a factor"
        );
        let total = factors.iter().sum();
        let mut request_of_factor = Vec::with_capacity(total);
        let (mut left, mut right, mut request_of_boundary) = (Vec::new(), Vec::new(), Vec::new());
        let mut boundaries = Vec::new();
        let (mut first_factor, mut last_factor) = (Vec::new(), Vec::new());
        let mut offset = 0;
        for (r, &n) in factors.iter().enumerate() {
            first_factor.push(offset as i64);
            last_factor.push((offset + n - 1) as i64);
            request_of_factor.extend(std::iter::repeat_n(r as i64, n));
            for i in 1..n {
                left.push((offset + i - 1) as i64);
                right.push((offset + i) as i64);
                request_of_boundary.push(r as i64);
                boundaries.push((r, i));
            }
            offset += n;
        }
        Self {
            factors: factors.to_vec(),
            total,
            device,
            request_of_factor: index_tensor(request_of_factor, device),
            boundary_left: index_tensor(left, device),
            boundary_right: index_tensor(right, device),
            request_of_boundary: index_tensor(request_of_boundary, device),
            boundaries,
            first_factor: index_tensor(first_factor, device),
            last_factor: index_tensor(last_factor, device),
        }
    }

    pub fn requests(&self) -> usize {
        self.factors.len()
    }

    /// `F`, the batch's leading dimension.
    pub fn total_factors(&self) -> usize {
        self.total
    }

    pub fn factors(&self) -> &[usize] {
        &self.factors
    }

    pub fn has_boundaries(&self) -> bool {
        !self.boundaries.is_empty()
    }

    /// `[B]` float32 weights `f(request, i)` of the inner boundaries.
    pub fn boundary_weights(&self, f: impl Fn(usize, usize) -> f64) -> Tensor {
        let w: Vec<f32> = self
            .boundaries
            .iter()
            .map(|&(r, i)| f(r, i) as f32)
            .collect();
        Tensor::from_slice(&w).to_device(self.device)
    }

    /// `[R]` per-request float32 values as a tensor.
    pub fn per_request(&self, values: &[f64]) -> Tensor {
        assert_eq!(values.len(), self.requests());
        let v: Vec<f32> = values.iter().map(|&x| x as f32).collect();
        Tensor::from_slice(&v).to_device(self.device)
    }

    /// `K` values per request -> `K` tensors `[F, 1, 1, 1, 1]` holding each factor's request
    /// value (float32), from one host -> device copy.
    pub fn per_factor_columns<const K: usize>(&self, rows: &[[f64; K]]) -> [Tensor; K] {
        assert_eq!(rows.len(), self.requests());
        let f = self.total;
        let mut table = vec![0f32; K * f];
        let mut offset = 0;
        for (row, &n) in rows.iter().zip(&self.factors) {
            for (k, &v) in row.iter().enumerate() {
                table[k * f + offset..k * f + offset + n].fill(v as f32);
            }
            offset += n;
        }
        let table = Tensor::from_slice(&table)
            .to_device(self.device)
            .view([K as i64, f as i64]);
        std::array::from_fn(|k| table.get(k as i64).view([f as i64, 1, 1, 1, 1]))
    }

    /// Per-request values `[R]` broadcast over each request's factors: `[F, 1, 1, 1, 1]`.
    pub fn per_factor(&self, per_request: &Tensor) -> Tensor {
        per_request
            .index_select(0, &self.request_of_factor)
            .view([self.total as i64, 1, 1, 1, 1])
    }

    /// `[R]` sums over each request of the per-factor (`index = request_of_factor`) or
    /// per-boundary (`index = request_of_boundary`) values `[F]` / `[B]`.
    pub fn sum_per_request(&self, index: &Tensor, values: &Tensor) -> Tensor {
        Tensor::zeros([self.requests() as i64], (values.kind(), self.device))
            .index_add(0, index, values)
    }

    /// `[R]` squared L2 norm of each request's slice of a `[F, ...]` tensor.
    pub fn squared_norms(&self, x: &Tensor) -> Tensor {
        let per_factor = x
            .square()
            .flatten(1, -1)
            .sum_dim_intlist(1, false, x.kind());
        self.sum_per_request(&self.request_of_factor, &per_factor)
    }

    /// `[R]` plain sum of each request's slice (non-finite iff the slice has a NaN or an Inf,
    /// barring float32 overflow of finite values).
    pub fn sums(&self, x: &Tensor) -> Tensor {
        let per_factor = x.flatten(1, -1).sum_dim_intlist(1, false, x.kind());
        self.sum_per_request(&self.request_of_factor, &per_factor)
    }

    /// Request `r`'s factors of a `[F, ...]` tensor (a view).
    pub fn slice(&self, x: &Tensor, r: usize) -> Tensor {
        let offset: usize = self.factors[..r].iter().sum();
        x.narrow(0, offset as i64, self.factors[r] as i64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    #[test]
    fn layout_of_three_requests() {
        let b = FactorBatch::new(&[1, 3, 2], Device::Cpu);
        assert_eq!(b.total_factors(), 6);
        assert_eq!(
            Vec::<i64>::try_from(&b.request_of_factor).unwrap(),
            vec![0, 1, 1, 1, 2, 2]
        );
        assert_eq!(
            Vec::<i64>::try_from(&b.boundary_left).unwrap(),
            vec![1, 2, 4]
        );
        assert_eq!(
            Vec::<i64>::try_from(&b.boundary_right).unwrap(),
            vec![2, 3, 5]
        );
        assert_eq!(b.boundaries, vec![(1, 1), (1, 2), (2, 1)]);
        assert_eq!(
            Vec::<i64>::try_from(&b.first_factor).unwrap(),
            vec![0, 1, 4]
        );
        assert_eq!(Vec::<i64>::try_from(&b.last_factor).unwrap(), vec![0, 3, 5]);
        let x = Tensor::arange(6, (Kind::Float, Device::Cpu)).view([6, 1]);
        assert_eq!(
            Vec::<f32>::try_from(b.sums(&x)).unwrap(),
            vec![0.0, 6.0, 9.0]
        );
        assert_eq!(
            Vec::<f32>::try_from(b.squared_norms(&x)).unwrap(),
            vec![0.0, 14.0, 41.0]
        );
        assert!(b.slice(&x, 1).equal(&x.narrow(0, 1, 3)));
        let pf = b.per_factor(&b.per_request(&[1.0, 2.0, 3.0]));
        assert_eq!(pf.size(), vec![6, 1, 1, 1, 1]);
        assert_eq!(
            Vec::<f32>::try_from(pf.flatten(0, -1)).unwrap(),
            vec![1.0, 2.0, 2.0, 2.0, 3.0, 3.0]
        );
        let [a, c] = b.per_factor_columns(&[[1.0, -1.0], [2.0, -2.0], [3.0, -3.0]]);
        assert!(a.equal(&pf));
        assert!(c.equal(&-pf));
    }
}
