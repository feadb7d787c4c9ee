//! Requests stacked along the factor axis of one `[F, T, C, h, w]` batch (`F = sum n_r`): request
//! `r` owns factors `offset_r .. offset_r + n_r`. The losses of every request in a step run as a
//! fixed number of tensor ops on the end-frame rows (`guidance::end_frames`, two rows per factor),
//! however many requests share the batch; per-request scalars (DSG inner products) are added
//! on the host from per-factor sums, in factor order.

use std::ops::Range;

use tch::{Device, Tensor};

pub struct FactorBatch {
    factors: Vec<usize>,
    total: usize,
    device: Device,
    /// `[2F]`: the request of each end-frame row (rows `2j`, `2j + 1` belong to factor `j`).
    pub(crate) request_of_row: Tensor,
    /// `[2F]`: the row each end-frame row is compared with, in `cat([end frames [2F], anchors
    /// [2R]])` (the anchors: request by request, its start then its goal): `B_{i-1} x_{i-1}` (or
    /// the start) for `A_i x_i`, `A_{i+1} x_{i+1}` (or the goal) for `B_i x_i`.
    pub(crate) neighbour_row: Tensor,
    /// `[2F, 1]` float32: how often each row's mismatch appears in `L_sync^2`, 1 for the anchor
    /// rows (`A_1 x_1 - s`, `B_n x_n - g`) and 2 for the inner rows (once from each side).
    pub(crate) sync_row_weight: Tensor,
}

fn upload<T: tch::kind::Element>(values: &[T], device: Device) -> Tensor {
    Tensor::from_slice(values).to_device(device)
}

impl FactorBatch {
    pub fn new(factors: &[usize], device: Device) -> Self {
        assert!(
            factors.iter().all(|&n| n >= 1),
            "every request has a factor"
        );
        let total: usize = factors.iter().sum();
        let (mut request_of_row, mut neighbour_row) =
            (Vec::with_capacity(2 * total), Vec::with_capacity(2 * total));
        let mut sync_row_weight = Vec::with_capacity(2 * total);
        let mut offset = 0;
        for (r, &n) in factors.iter().enumerate() {
            for j in offset..offset + n {
                let (start, goal) = (2 * total + 2 * r, 2 * total + 2 * r + 1);
                request_of_row.extend([r as i64, r as i64]);
                // A_j x_j meets the last frame of factor j - 1, B_j x_j the first of j + 1.
                neighbour_row.push(if j == offset { start } else { 2 * j - 1 } as i64);
                neighbour_row.push(if j == offset + n - 1 { goal } else { 2 * j + 2 } as i64);
                sync_row_weight.extend([
                    if j == offset { 1f32 } else { 2.0 },
                    if j == offset + n - 1 { 1.0 } else { 2.0 },
                ]);
            }
            offset += n;
        }
        Self {
            factors: factors.to_vec(),
            total,
            device,
            request_of_row: upload(&request_of_row, device),
            neighbour_row: upload(&neighbour_row, device),
            sync_row_weight: upload(&sync_row_weight, device).view([2 * total as i64, 1]),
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

    /// Each request's factor indices.
    pub fn ranges(&self) -> impl Iterator<Item = Range<usize>> + '_ {
        self.factors.iter().scan(0, |offset, &n| {
            let range = *offset..*offset + n;
            *offset += n;
            Some(range)
        })
    }

    /// Per-request values broadcast over each request's end-frame rows: `[2F]` float32.
    pub fn per_row(&self, per_request: &[f64]) -> Tensor {
        assert_eq!(per_request.len(), self.requests());
        let w: Vec<f32> = (self.factors.iter().zip(per_request))
            .flat_map(|(&n, &v)| std::iter::repeat_n(v as f32, 2 * n))
            .collect();
        upload(&w, self.device)
    }

    /// `[R]` per-request float32 values as a tensor.
    pub fn per_request(&self, values: &[f64]) -> Tensor {
        assert_eq!(values.len(), self.requests());
        let v: Vec<f32> = values.iter().map(|&x| x as f32).collect();
        upload(&v, self.device)
    }

    /// `K` values per request -> `K` tensors `[F, 1, 1, 1, 1]` holding each factor's request
    /// value (float32), from one host -> device copy.
    pub fn per_factor_columns<const K: usize>(&self, rows: &[[f64; K]]) -> [Tensor; K] {
        assert_eq!(rows.len(), self.requests());
        let f = self.total;
        let mut table = vec![0f32; K * f];
        for (row, range) in rows.iter().zip(self.ranges()) {
            for (k, &v) in row.iter().enumerate() {
                table[k * f + range.start..k * f + range.end].fill(v as f32);
            }
        }
        let table = upload(&table, self.device).view([K as i64, f as i64, 1, 1, 1, 1]);
        std::array::from_fn(|k| table.get(k as i64))
    }

    /// `[R]` sums over each request's end-frame rows of `[2F]` values, in row order.
    pub fn sum_rows_per_request(&self, values: &Tensor) -> Tensor {
        Tensor::zeros([self.requests() as i64], (values.kind(), self.device)).index_add(
            0,
            &self.request_of_row,
            values,
        )
    }

    /// Per-request sums of per-factor values `[F]` (on the host, float64, in factor order).
    pub fn request_sums(&self, per_factor: &[f32]) -> Vec<f64> {
        assert_eq!(per_factor.len(), self.total);
        self.ranges()
            .map(|range| per_factor[range].iter().map(|&v| v as f64).sum())
            .collect()
    }

    /// Request `r`'s factors of a `[F, ...]` tensor (a view).
    pub fn slice(&self, x: &Tensor, r: usize) -> Tensor {
        let offset: usize = self.factors[..r].iter().sum();
        x.narrow(0, offset as i64, self.factors[r] as i64)
    }
}

/// `[F]` sum of each factor's values of a `[F, ...]` tensor (non-finite iff the factor holds a NaN
/// or an Inf, barring overflow of finite values).
pub fn per_factor_sums(x: &Tensor) -> Tensor {
    x.flatten(1, -1).sum_dim_intlist(1, false, x.kind())
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    #[test]
    fn layout_of_three_requests() {
        let b = FactorBatch::new(&[1, 3, 2], Device::Cpu);
        assert_eq!(b.total_factors(), 6);
        assert_eq!(b.ranges().collect::<Vec<_>>(), vec![0..1, 1..4, 4..6]);
        assert_eq!(
            Vec::<i64>::try_from(&b.request_of_row).unwrap(),
            vec![0, 0, 1, 1, 1, 1, 1, 1, 2, 2, 2, 2]
        );
        // Rows 12.. are the anchors: start 0, goal 0, start 1, goal 1, start 2, goal 2.
        assert_eq!(
            Vec::<i64>::try_from(&b.neighbour_row).unwrap(),
            vec![12, 13, 14, 4, 3, 6, 5, 15, 16, 10, 9, 17]
        );
        let w = b.per_row(&[1.0, 2.0, 3.0]);
        assert_eq!(
            Vec::<f32>::try_from(&w).unwrap(),
            vec![1.0, 1.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 3.0, 3.0, 3.0, 3.0]
        );
        let rows = Tensor::arange(12, (Kind::Float, Device::Cpu));
        assert_eq!(
            Vec::<f32>::try_from(b.sum_rows_per_request(&rows)).unwrap(),
            vec![1.0, 27.0, 38.0]
        );
        let x = Tensor::arange(6, (Kind::Float, Device::Cpu)).view([6, 1]);
        assert_eq!(
            Vec::<f32>::try_from(per_factor_sums(&x)).unwrap(),
            vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
        );
        assert_eq!(
            b.request_sums(&[0.0, 1.0, 2.0, 3.0, 4.0, 5.0]),
            vec![0.0, 6.0, 9.0]
        );
        assert_eq!(
            Vec::<f32>::try_from(b.sync_row_weight.flatten(0, -1)).unwrap(),
            vec![1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 2.0, 1.0, 1.0, 2.0, 2.0, 1.0]
        );
        assert!(b.slice(&x, 1).equal(&x.narrow(0, 1, 3)));
        let [a, c] = b.per_factor_columns(&[[1.0, -1.0], [2.0, -2.0], [3.0, -3.0]]);
        assert_eq!(a.size(), vec![6, 1, 1, 1, 1]);
        assert_eq!(
            Vec::<f32>::try_from(a.flatten(0, -1)).unwrap(),
            vec![1.0, 2.0, 2.0, 2.0, 3.0, 3.0]
        );
        assert!(c.equal(&-a));
    }
}
