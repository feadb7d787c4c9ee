//! Requests stacked along the factor axis of one `[F, T, C, h, w]` batch (`F = sum n_r`): request
//! `r` owns factors `offset_r .. offset_r + n_r`. The losses of a step are computed on the host,
//! request by request, from the end-frame rows (`guidance::end_frames`, two rows of `D` values per
//! factor); the DSG update runs as a fixed number of tensor ops on the whole batch, with its
//! per-request scalars added on the host from per-factor sums, in factor order. Either way a
//! request's numbers do not depend on what else is batched.

use std::ops::Range;

use tch::{Device, Tensor};

pub struct FactorBatch {
    factors: Vec<usize>,
    total: usize,
    /// `D = C*h*w`, the values of one latent frame (one end-frame row).
    frame_numel: usize,
    device: Device,
    /// `[2F]`: the row each end-frame row is compared with, in `[end frames [2F], anchors [2R]]`
    /// (the anchors: request by request, its start then its goal): `B_{i-1} x_{i-1}` (or the
    /// start) for `A_i x_i`, `A_{i+1} x_{i+1}` (or the goal) for `B_i x_i`.
    pub(crate) neighbour_row: Vec<usize>,
    /// `[2F]`: how often each row's mismatch appears in `L_sync^2`, 1 for the anchor rows
    /// (`A_1 x_1 - s`, `B_n x_n - g`) and 2 for the inner rows (once from each side).
    pub(crate) sync_row_weight: Vec<f32>,
}

fn upload<T: tch::kind::Element>(values: &[T], device: Device) -> Tensor {
    Tensor::from_slice(values).to_device(device)
}

impl FactorBatch {
    pub fn new(factors: &[usize], frame_numel: usize, device: Device) -> Self {
        assert!(
            factors.iter().all(|&n| n >= 1),
            "every request has a factor"
        );
        let total: usize = factors.iter().sum();
        let mut neighbour_row = Vec::with_capacity(2 * total);
        let mut sync_row_weight = Vec::with_capacity(2 * total);
        let mut offset = 0;
        for (r, &n) in factors.iter().enumerate() {
            for j in offset..offset + n {
                let (start, goal) = (2 * total + 2 * r, 2 * total + 2 * r + 1);
                // A_j x_j meets the last frame of factor j - 1, B_j x_j the first of j + 1.
                neighbour_row.push(if j == offset { start } else { 2 * j - 1 });
                neighbour_row.push(if j == offset + n - 1 { goal } else { 2 * j + 2 });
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
            frame_numel,
            device,
            neighbour_row,
            sync_row_weight,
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

    /// `D`, the length of an end-frame row.
    pub fn frame_numel(&self) -> usize {
        self.frame_numel
    }

    /// Each request's factor indices.
    pub fn ranges(&self) -> impl Iterator<Item = Range<usize>> + '_ {
        self.factors.iter().scan(0, |offset, &n| {
            let range = *offset..*offset + n;
            *offset += n;
            Some(range)
        })
    }

    /// Each request's end-frame rows (`2 offset_r .. 2 (offset_r + n_r)`).
    pub fn row_ranges(&self) -> impl Iterator<Item = Range<usize>> + '_ {
        self.ranges().map(|f| 2 * f.start..2 * f.end)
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
        let mut columns = table.unbind(0).into_iter();
        std::array::from_fn(|_| columns.next().expect("K columns"))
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
        let b = FactorBatch::new(&[1, 3, 2], 4, Device::Cpu);
        assert_eq!(b.total_factors(), 6);
        assert_eq!(b.frame_numel(), 4);
        assert_eq!(b.ranges().collect::<Vec<_>>(), vec![0..1, 1..4, 4..6]);
        assert_eq!(b.row_ranges().collect::<Vec<_>>(), vec![0..2, 2..8, 8..12]);
        // Rows 12.. are the anchors: start 0, goal 0, start 1, goal 1, start 2, goal 2.
        assert_eq!(
            b.neighbour_row,
            vec![12, 13, 14, 4, 3, 6, 5, 15, 16, 10, 9, 17]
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
            b.sync_row_weight,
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
