//! The data normaliser of a generator (per-dimension mean and standard deviation of its
//! training data) and the per-thread shards both generators train with.

use shared::nn::checkpoint::{CheckpointError, ModelFile};

/// Per-dimension z-scoring: the generators model `(x − mean) / std`.
#[derive(Clone, Debug, PartialEq)]
pub struct DataNorm {
    /// `[D]`.
    pub mean: Vec<f32>,
    /// `[D]`, each at least [`DataNorm::MIN_STD`].
    pub std: Vec<f32>,
}

impl DataNorm {
    /// Floor on a dimension's standard deviation: a constant dimension (the goal's orientation)
    /// maps to 0 and comes back as its constant.
    pub const MIN_STD: f32 = 1e-6;

    /// Fits mean and std (f64 sums) to `rows` (sample-major `[N, dim]`).
    pub fn fit(rows: &[f32], dim: usize) -> Self {
        let n = (rows.len() / dim).max(1) as f64;
        let mut mean = vec![0.0f64; dim];
        for r in rows.chunks_exact(dim) {
            for (m, &v) in mean.iter_mut().zip(r) {
                *m += v as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n);
        let mut var = vec![0.0f64; dim];
        for r in rows.chunks_exact(dim) {
            for ((s, &v), m) in var.iter_mut().zip(r).zip(&mean) {
                *s += (v as f64 - m).powi(2);
            }
        }
        Self {
            mean: mean.iter().map(|&m| m as f32).collect(),
            std: var.iter().map(|&s| ((s / n).sqrt() as f32).max(Self::MIN_STD)).collect(),
        }
    }

    /// Dimensions.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// `x ← (x − mean) / std` for every row of `rows`.
    pub fn normalise(&self, rows: &mut [f32]) {
        for r in rows.chunks_exact_mut(self.dim()) {
            for ((v, m), s) in r.iter_mut().zip(&self.mean).zip(&self.std) {
                *v = (*v - m) / s;
            }
        }
    }

    /// `x ← x · std + mean` for every row of `rows`.
    pub fn denormalise(&self, rows: &mut [f32]) {
        for r in rows.chunks_exact_mut(self.dim()) {
            for ((v, m), s) in r.iter_mut().zip(&self.mean).zip(&self.std) {
                *v = *v * s + m;
            }
        }
    }

    /// Adds `data_norm.mean` and `data_norm.std` to a checkpoint.
    pub fn write(&self, f: &mut ModelFile) {
        f.push("data_norm.mean", vec![self.dim()], &self.mean);
        f.push("data_norm.std", vec![self.dim()], &self.std);
    }

    /// Takes them back out.
    pub fn read(f: &mut ModelFile, dim: usize) -> Result<Self, CheckpointError> {
        let mean = f.take("data_norm.mean", &[dim])?;
        let std = f.take("data_norm.std", &[dim])?;
        if let Some(i) = std.iter().position(|&s| s < Self::MIN_STD) {
            return Err(shared::nn::CheckpointErrorKind::NonFinite { name: "data_norm.std (below the floor)".into(), index: i }.into());
        }
        Ok(Self { mean, std })
    }
}

/// Sample-major rows `[n, dim]` → feature-major `[dim, n]`.
pub fn to_feature_major(rows: &[f32], dim: usize, out: &mut [f32]) {
    let n = rows.len() / dim;
    for (r, row) in rows.chunks_exact(dim).enumerate() {
        for (f, &v) in row.iter().enumerate() {
            out[f * n + r] = v;
        }
    }
}

/// Feature-major `[dim, n]` → sample-major rows `[n, dim]`.
pub fn to_sample_major(fm: &[f32], dim: usize, n: usize, out: &mut [f32]) {
    for (r, row) in out[..n * dim].chunks_exact_mut(dim).enumerate() {
        for (f, v) in row.iter_mut().enumerate() {
            *v = fm[f * n + r];
        }
    }
}

/// How a minibatch of `batch` rows is cut into at most `threads` contiguous shards (each
/// trains on its own buffers and gradient slab; the slabs are summed before the optimiser
/// step): the row range of shard `i`.
pub fn shard_rows(batch: usize, shards: usize, i: usize) -> std::ops::Range<usize> {
    let base = batch / shards;
    let extra = batch % shards;
    let start = i * base + i.min(extra);
    start..start + base + usize::from(i < extra)
}

/// One data-parallel gradient pass over a minibatch of `batch` rows, as both generators'
/// trainers make it: shard `i` gets the rows [`shard_rows`]`(batch, states.len(), i)`, its own
/// state and its own gradient slab (zeroed first), and `f` returns the shard's share of the loss.
/// The slabs are then summed into `grads[0]` (ready for the optimiser) and the shares are summed
/// in shard order, so the result does not depend on the thread schedule. `shares` is the
/// caller's buffer, reused from step to step.
pub fn sharded_gradients<S: Send>(
    states: &mut [S],
    grads: &mut [Vec<f32>],
    batch: usize,
    shares: &mut Vec<f64>,
    f: impl Fn(std::ops::Range<usize>, &mut S, &mut [f32]) -> f64 + Sync,
) -> f64 {
    use rayon::prelude::*;
    let n = states.len();
    states
        .par_iter_mut()
        .zip(grads.par_iter_mut())
        .enumerate()
        .map(|(i, (s, g))| {
            g.fill(0.0);
            f(shard_rows(batch, n, i), s, g)
        })
        .collect_into_vec(shares);
    let (first, rest) = grads.split_first_mut().expect("at least one shard");
    for g in rest {
        for (a, b) in first.iter_mut().zip(g.iter()) {
            *a += *b;
        }
    }
    shares.iter().sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalise_round_trips_and_constant_dimensions_survive() {
        let rows = vec![1.0, 5.0, 3.0, 5.0, 2.0, 5.0]; // dim 2: [1,3,2] and a constant 5
        let n = DataNorm::fit(&rows, 2);
        assert!((n.mean[0] - 2.0).abs() < 1e-6 && (n.std[0] - (2.0f32 / 3.0).sqrt()).abs() < 1e-6);
        assert_eq!((n.mean[1], n.std[1]), (5.0, DataNorm::MIN_STD));
        let mut x = rows.clone();
        n.normalise(&mut x);
        assert_eq!(x[1], 0.0);
        n.denormalise(&mut x);
        for (a, b) in x.iter().zip(&rows) {
            assert!((a - b).abs() < 1e-5);
        }
    }

    #[test]
    fn shards_tile_the_batch() {
        for (batch, shards) in [(10, 3), (256, 2), (5, 5), (7, 1)] {
            let mut next = 0;
            for i in 0..shards {
                let r = shard_rows(batch, shards, i);
                assert_eq!(r.start, next);
                next = r.end;
            }
            assert_eq!(next, batch);
        }
    }
}
