//! [`ObsNorm`]: running mean/variance of the raw observations, owned by the model and saved
//! with it, so every process normalises with exactly the same numbers.

use super::simd::simd_fn;

/// Running per-feature mean and (population) variance of observations, and the normalisation
/// `x̂ = clamp((x − mean) / (sqrt(var) + eps), ±clip)`.
///
/// State is `mean`, `var` as f32 and `count` as f64; updates merge a batch's moments in f64
/// (Chan et al.'s parallel algorithm) and round back to f32. The scale is recomputed from the
/// f32 state, so two processes holding the same f32 `mean`/`var` normalise bit-identically.
#[derive(Clone, Debug, PartialEq)]
pub struct ObsNorm {
    mean: Vec<f32>,  // [D]
    var: Vec<f32>,   // [D]
    count: f64,      // observations merged so far
    scale: Vec<f32>, // [D] = 1 / (sqrt(var) + eps), derived
    eps: f32,
    clip: f32,
    frozen: bool,
}

impl ObsNorm {
    /// Identity statistics (mean 0, var 1, count 0) for `dim` features.
    pub fn new(dim: usize, eps: f32, clip: f32) -> Self {
        let mut n = Self { mean: vec![0.0; dim], var: vec![1.0; dim], count: 0.0, scale: vec![0.0; dim], eps, clip, frozen: false };
        n.refresh();
        n
    }

    fn refresh(&mut self) {
        for (s, &v) in self.scale.iter_mut().zip(&self.var) {
            *s = 1.0 / (v.sqrt() + self.eps);
        }
    }

    /// Per-feature mean.
    pub fn mean(&self) -> &[f32] {
        &self.mean
    }
    /// Per-feature population variance.
    pub fn var(&self) -> &[f32] {
        &self.var
    }
    /// Observations merged so far.
    pub fn count(&self) -> f64 {
        self.count
    }
    /// Whether [`update`](Self::update) is ignored.
    pub fn is_frozen(&self) -> bool {
        self.frozen
    }
    /// Stop (or resume) updating the statistics.
    pub fn set_frozen(&mut self, frozen: bool) {
        self.frozen = frozen;
    }

    /// Replaces the statistics (from a checkpoint or a weights sample). Lengths must match
    /// `dim`; the caller validates them.
    pub fn set_stats(&mut self, mean: &[f32], var: &[f32], count: f64) {
        self.mean.copy_from_slice(mean);
        self.var.copy_from_slice(var);
        self.count = count;
        self.refresh();
    }

    /// Merges a batch of raw observations `[B, D]` into the statistics (no-op when frozen or
    /// when the batch is empty).
    pub fn update(&mut self, obs: &[f32]) {
        let d = self.mean.len();
        let b = obs.len() / d;
        if self.frozen || b == 0 {
            return;
        }
        let nb = b as f64;
        let n = self.count + nb;
        for i in 0..d {
            let (mut s, mut s2) = (0.0f64, 0.0f64);
            for r in 0..b {
                s += obs[r * d + i] as f64;
            }
            let mb = s / nb;
            for r in 0..b {
                let x = obs[r * d + i] as f64 - mb;
                s2 += x * x;
            }
            let (ma, va) = (self.mean[i] as f64, self.var[i] as f64);
            let delta = mb - ma;
            let m2 = va * self.count + s2 + delta * delta * self.count * nb / n;
            self.mean[i] = (ma + delta * nb / n) as f32;
            self.var[i] = (m2 / n) as f32;
        }
        self.count = n;
        self.refresh();
    }

    /// `out = clamp((obs − mean) · scale, ±clip)` for `[B, D]`.
    pub fn normalize(&self, obs: &[f32], out: &mut [f32]) {
        normalize_rows(out, obs, &self.mean, &self.scale, self.clip);
    }
}

simd_fn! {
    fn normalize_rows(out: &mut [f32], obs: &[f32], mean: &[f32], scale: &[f32], clip: f32) {
        let d = mean.len();
        for (o, x) in out.chunks_exact_mut(d).zip(obs.chunks_exact(d)) {
            for i in 0..d {
                o[i] = ((x[i] - mean[i]) * scale[i]).clamp(-clip, clip);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::gradcheck::randn;

    #[test]
    fn batched_updates_match_the_whole_data_moments() {
        let d = 3;
        let data: Vec<f32> = randn(300 * d, 2.0, 30).iter().enumerate().map(|(i, v)| v + (i % d) as f32).collect();
        let mut n = ObsNorm::new(d, 1e-2, 10.0);
        for chunk in data.chunks(17 * d) {
            n.update(chunk);
        }
        assert_eq!(n.count(), 300.0);
        for i in 0..d {
            let xs: Vec<f64> = data.iter().skip(i).step_by(d).map(|&v| v as f64).collect();
            let m = xs.iter().sum::<f64>() / 300.0;
            let v = xs.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / 300.0;
            assert!((n.mean()[i] as f64 - m).abs() < 1e-5, "mean {i}");
            assert!((n.var()[i] as f64 - v).abs() < 1e-4, "var {i}");
        }
        let mut out = vec![0.0; data.len()];
        n.normalize(&data, &mut out);
        let mean0: f32 = out.iter().step_by(d).sum::<f32>() / 300.0;
        assert!(mean0.abs() < 1e-4);
    }

    #[test]
    fn frozen_ignores_updates_and_clip_applies() {
        let mut n = ObsNorm::new(1, 1e-2, 3.0);
        n.set_frozen(true);
        n.update(&[5.0, 7.0]);
        assert_eq!((n.mean()[0], n.var()[0], n.count()), (0.0, 1.0, 0.0));
        let mut out = [0.0; 2];
        n.normalize(&[100.0, -0.5], &mut out);
        assert_eq!(out[0], 3.0);
        assert!((out[1] + 0.5 / 1.01).abs() < 1e-6);
    }
}
