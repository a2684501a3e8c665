//! RealNVP (Dinh et al. 2017) on flat vectors: the flow baseline of seed 2.
//!
//! `K` affine couplings map data x to latent z. Coupling k splits the dimensions by a fixed
//! binary mask m_k (a random half, seeded, and its complement in the next coupling, so every
//! dimension is transformed in every pair): `z₁ = x₁` and `z₂ = x₂ ⊙ exp(s(x₁)) + t(x₁)`, where
//! one residual MLP ([`ResMlp`]) gives `[r, t]` and `s = c·tanh(r/c)` bounds the log-scale by
//! `c`. The log-determinant of each coupling is `Σ s`, so the log-likelihood is exact:
//! `log p(x) = log N(z; 0, I) + Σ_k Σ s_k` (in normalised units; the [`DataNorm`] adds the
//! constant `−Σ log std`). Training minimises the negative log-likelihood per dimension; every
//! output layer starts at zero, i.e. the flow starts as the identity. Sampling inverts the
//! couplings in reverse order, `x₂ = (z₂ − t(z₁)) ⊙ exp(−s(z₁))`.
//!
//! Checkpoint kind [`KIND`]: the config under [`KEY_CONFIG`], the couplings' tensors
//! (`coupling.<k>.*`), the masks (`flow.masks`, `[K, D]` of 0/1) and `data_norm.*`.

use std::collections::BTreeMap;
use std::path::Path;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use shared::nn::checkpoint::{CheckpointError, CheckpointErrorKind, ModelFile};
use shared::nn::{AdamW, AdamWConfig, LayoutBuilder, OptimError, ParamLayout};

use super::mlp::{MlpCache, MlpShape, ResMlp};
use super::norm::{shard_rows, sharded_gradients, to_feature_major, to_sample_major, DataNorm};

/// Checkpoint kind.
pub const KIND: &str = "realnvp";
/// Metadata key of the [`FlowConfig`].
pub const KEY_CONFIG: &str = "liftrl.realnvp_config";

/// The flow's architecture.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlowConfig {
    /// Data dimensions D (at least 2).
    pub dim: usize,
    /// Affine couplings K (even: masks come in complementary pairs).
    pub couplings: usize,
    /// Hidden width of each coupling's MLP.
    pub width: usize,
    /// Residual blocks of each coupling's MLP.
    pub blocks: usize,
    /// Bound c on the log-scale, `s = c·tanh(r/c)`.
    pub scale_clamp: f32,
}

impl FlowConfig {
    /// Defaults for `dim` dimensions: 8 couplings of width 256 with 2 blocks, c = 3.
    pub fn new(dim: usize) -> Self {
        Self { dim, couplings: 8, width: 256, blocks: 2, scale_clamp: 3.0 }
    }

    /// Refuses configs the flow cannot have.
    pub fn validate(&self) -> Result<(), String> {
        if self.dim < 2 || self.width == 0 {
            return Err(format!("dim {} (at least 2) and width {} (at least 1)", self.dim, self.width));
        }
        if self.couplings == 0 || !self.couplings.is_multiple_of(2) {
            return Err(format!("couplings {} (expected an even number ≥ 2)", self.couplings));
        }
        if !(self.scale_clamp.is_finite() && self.scale_clamp > 0.0) {
            return Err(format!("scale_clamp {} (expected a finite number > 0)", self.scale_clamp));
        }
        Ok(())
    }
}

#[derive(Clone, Debug)]
struct Coupling {
    /// Dimensions passed through and conditioned on (mask 1), and those transformed (mask 0).
    keep: Vec<usize>,
    change: Vec<usize>,
    net: ResMlp,
}

/// A RealNVP flow: config, couplings, weights and the data normaliser.
#[derive(Clone, Debug)]
pub struct RealNvp {
    cfg: FlowConfig,
    norm: DataNorm,
    masks: Vec<f32>,
    layout: ParamLayout,
    params: Vec<f32>,
    couplings: Vec<Coupling>,
}

/// Per-coupling activations of one forward over n rows.
struct FlowCache {
    /// `u[k]`: the input of coupling k, `[D, n]` (`u[K]` = z).
    u: Vec<Vec<f32>>,
    /// Per coupling: its MLP's input `[d₁, n]`, its log-scales `[d₂, n]` and its cache.
    xin: Vec<Vec<f32>>,
    s: Vec<Vec<f32>>,
    mlp: Vec<MlpCache>,
    du: Vec<f32>,
    dx: Vec<f32>,
    dy: Vec<f32>,
}

impl RealNvp {
    fn build(cfg: &FlowConfig, masks: &[f32]) -> (ParamLayout, Vec<Coupling>) {
        let d = cfg.dim;
        let mut b = LayoutBuilder::new();
        let couplings = masks
            .chunks_exact(d)
            .enumerate()
            .map(|(k, m)| {
                let keep: Vec<usize> = (0..d).filter(|&i| m[i] > 0.5).collect();
                let change: Vec<usize> = (0..d).filter(|&i| m[i] <= 0.5).collect();
                let shape = MlpShape { inp: keep.len(), width: cfg.width, blocks: cfg.blocks, out: 2 * change.len() };
                let net = ResMlp::build(&mut b, &format!("coupling.{k}"), shape, 0.0);
                Coupling { keep, change, net }
            })
            .collect();
        (b.finish(), couplings)
    }

    /// A fresh flow (masks and weights from `seed`) for data normalised by `norm`.
    pub fn new(cfg: FlowConfig, norm: DataNorm, seed: u64) -> Result<Self, String> {
        cfg.validate()?;
        if norm.dim() != cfg.dim {
            return Err(format!("the normaliser has {} dimensions, the config {}", norm.dim(), cfg.dim));
        }
        let d = cfg.dim;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let mut masks = vec![0.0f32; cfg.couplings * d];
        for pair in masks.chunks_exact_mut(2 * d) {
            let mut idx: Vec<usize> = (0..d).collect();
            idx.shuffle(&mut rng);
            for &i in &idx[..d / 2] {
                pair[i] = 1.0;
            }
            for i in 0..d {
                pair[d + i] = 1.0 - pair[i];
            }
        }
        let (layout, couplings) = Self::build(&cfg, &masks);
        let mut params = vec![0.0; layout.len()];
        layout.init(&mut params, &mut rng, |_| true);
        Ok(Self { cfg, norm, masks, layout, params, couplings })
    }

    /// The config.
    pub fn config(&self) -> &FlowConfig {
        &self.cfg
    }
    /// The data normaliser.
    pub fn norm(&self) -> &DataNorm {
        &self.norm
    }
    /// Parameters.
    pub fn num_params(&self) -> usize {
        self.params.len()
    }

    fn cache(&self, n: usize) -> FlowCache {
        let d = self.cfg.dim;
        FlowCache {
            u: (0..=self.couplings.len()).map(|_| vec![0.0; d * n]).collect(),
            xin: self.couplings.iter().map(|c| vec![0.0; c.keep.len() * n]).collect(),
            s: self.couplings.iter().map(|c| vec![0.0; c.change.len() * n]).collect(),
            mlp: self.couplings.iter().map(|c| MlpCache::new(&c.net, n)).collect(),
            du: vec![0.0; d * n],
            dx: vec![0.0; d * n],
            dy: vec![0.0; 2 * d * n],
        }
    }

    /// x → z over the n rows of `c.u[0]` (`[D, n]`, normalised); fills every coupling's cache.
    fn forward(&self, p: &[f32], c: &mut FlowCache, n: usize) {
        let cl = self.cfg.scale_clamp;
        for (k, cp) in self.couplings.iter().enumerate() {
            let (lo, hi) = c.u.split_at_mut(k + 1);
            let (u, v) = (&lo[k], &mut hi[0]);
            for (j, &i) in cp.keep.iter().enumerate() {
                c.xin[k][j * n..(j + 1) * n].copy_from_slice(&u[i * n..(i + 1) * n]);
            }
            cp.net.forward(p, &mut c.mlp[k], &c.xin[k], n);
            let y = c.mlp[k].output(n);
            v.copy_from_slice(u);
            let d2 = cp.change.len();
            for (j, &i) in cp.change.iter().enumerate() {
                for r in 0..n {
                    let s = cl * (y[j * n + r] / cl).tanh();
                    c.s[k][j * n + r] = s;
                    v[i * n + r] = u[i * n + r] * s.exp() + y[(d2 + j) * n + r];
                }
            }
        }
    }

    /// Log-density of each row of `rows` (`[n, D]`, in data units): the exact
    /// `log N(z) + Σ log-scales − Σ log std`.
    pub fn log_prob(&self, rows: &[f32]) -> Vec<f64> {
        let d = self.cfg.dim;
        let n = rows.len() / d;
        let mut x = rows.to_vec();
        self.norm.normalise(&mut x);
        let mut c = self.cache(n);
        to_feature_major(&x, d, &mut c.u[0]);
        self.forward(&self.params, &mut c, n);
        let log_std: f64 = self.norm.std.iter().map(|&s| (s as f64).ln()).sum();
        let z = &c.u[self.couplings.len()];
        (0..n)
            .map(|r| {
                let sq: f64 = (0..d).map(|f| (z[f * n + r] as f64).powi(2)).sum();
                let ld: f64 = c.s.iter().map(|s| (0..s.len() / n).map(|j| s[j * n + r] as f64).sum::<f64>()).sum();
                -0.5 * sq - 0.5 * d as f64 * (2.0 * std::f64::consts::PI).ln() + ld - log_std
            })
            .collect()
    }

    /// z for each row of `rows` (`[n, D]`, normalised units), sample-major (the map whose
    /// Jacobian the log-scales account for).
    pub fn to_latent(&self, rows: &[f32]) -> Vec<f32> {
        let d = self.cfg.dim;
        let n = rows.len() / d;
        let mut c = self.cache(n);
        to_feature_major(rows, d, &mut c.u[0]);
        self.forward(&self.params, &mut c, n);
        let mut out = vec![0.0; n * d];
        to_sample_major(&c.u[self.couplings.len()], d, n, &mut out);
        out
    }

    /// `n` samples, denormalised, sample-major `[n, D]`, from z ~ N(0, I) inverted through the
    /// couplings; blocks of 256 rows with their own seeded generators (thread-independent).
    pub fn sample(&self, n: usize, seed: u64) -> Vec<f32> {
        const BLOCK: usize = 256;
        let d = self.cfg.dim;
        let cl = self.cfg.scale_clamp;
        let mut out = vec![0.0f32; n * d];
        out.par_chunks_mut(BLOCK * d).enumerate().for_each(|(bi, rows)| {
            let m = rows.len() / d;
            let mut rng = rand_pcg::Pcg64::seed_from_u64(seed ^ (bi as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
            let mut v: Vec<f32> = (0..d * m).map(|_| StandardNormal.sample(&mut rng)).collect(); // [D, m]
            let mut c = self.cache(m);
            for (k, cp) in self.couplings.iter().enumerate().rev() {
                for (j, &i) in cp.keep.iter().enumerate() {
                    c.xin[k][j * m..(j + 1) * m].copy_from_slice(&v[i * m..(i + 1) * m]);
                }
                cp.net.forward(&self.params, &mut c.mlp[k], &c.xin[k], m);
                let y = c.mlp[k].output(m);
                let d2 = cp.change.len();
                for (j, &i) in cp.change.iter().enumerate() {
                    for r in 0..m {
                        let s = cl * (y[j * m + r] / cl).tanh();
                        v[i * m + r] = (v[i * m + r] - y[(d2 + j) * m + r]) * (-s).exp();
                    }
                }
            }
            to_sample_major(&v, d, m, rows);
            self.norm.denormalise(rows);
        });
        out
    }

    /// Saves atomically; `extra` goes into the metadata as is.
    pub fn save(&self, path: &Path, extra: &BTreeMap<String, String>, provenance: Option<&str>) -> Result<(), CheckpointError> {
        let mut f = ModelFile { meta: extra.clone(), tensors: Vec::new() };
        f.meta.insert(KEY_CONFIG.into(), serde_json::to_string(&self.cfg).expect("the config serialises"));
        for e in self.layout.entries() {
            f.push(e.name.clone(), e.shape.clone(), &self.params[e.range()]);
        }
        f.push("flow.masks", vec![self.cfg.couplings, self.cfg.dim], &self.masks);
        self.norm.write(&mut f);
        f.save(path, KIND, provenance)
    }

    /// Loads a [`KIND`] checkpoint; returns the flow and the file's other metadata.
    pub fn load(path: &Path) -> Result<(Self, BTreeMap<String, String>), CheckpointError> {
        Self::from_file(ModelFile::load(path, KIND)?, path)
    }

    /// Reads the model out of a loaded [`KIND`] file (`path` names it in errors).
    pub fn from_file(mut f: ModelFile, path: &Path) -> Result<(Self, BTreeMap<String, String>), CheckpointError> {
        let at = |e: CheckpointError| CheckpointError { path: Some(path.to_path_buf()), ..e };
        let bad = |key: &'static str, reason: String| at(CheckpointErrorKind::Metadata { key, reason }.into());
        let cfg: FlowConfig = serde_json::from_str(f.meta(KEY_CONFIG).map_err(at)?).map_err(|e| bad(KEY_CONFIG, e.to_string()))?;
        cfg.validate().map_err(|e| bad(KEY_CONFIG, e))?;
        let masks = f.take("flow.masks", &[cfg.couplings, cfg.dim]).map_err(at)?;
        for m in masks.chunks_exact(cfg.dim) {
            let ones = m.iter().filter(|&&v| v == 1.0).count();
            if m.iter().any(|&v| v != 0.0 && v != 1.0) || ones == 0 || ones == cfg.dim {
                return Err(bad(KEY_CONFIG, "flow.masks: every row must hold 0s and 1s, both".into()));
            }
        }
        let (layout, couplings) = Self::build(&cfg, &masks);
        let mut params = vec![0.0; layout.len()];
        for e in layout.entries() {
            params[e.range()].copy_from_slice(&f.take(&e.name, &e.shape).map_err(at)?);
        }
        let norm = DataNorm::read(&mut f, cfg.dim).map_err(at)?;
        let mut meta = std::mem::take(&mut f.meta);
        meta.remove(KEY_CONFIG);
        f.finish().map_err(at)?;
        Ok((Self { cfg, norm, masks, layout, params, couplings }, meta))
    }

    /// NLL per dimension of the `n` rows in `c.u[0]` and its gradient, accumulated into `g`.
    fn nll_backward(&self, p: &[f32], g: &mut [f32], c: &mut FlowCache, n: usize, denom: f64) -> f64 {
        let d = self.cfg.dim;
        let cl = self.cfg.scale_clamp;
        self.forward(p, c, n);
        let kk = self.couplings.len();
        let w = (1.0 / denom) as f32;
        let mut nll = 0.0f64;
        for (du, &z) in c.du.iter_mut().zip(&c.u[kk]) {
            nll += 0.5 * (z as f64).powi(2);
            *du = w * z;
        }
        nll += 0.5 * (d * n) as f64 * (2.0 * std::f64::consts::PI).ln();
        for (k, cp) in self.couplings.iter().enumerate().rev() {
            let d2 = cp.change.len();
            let (u, s) = (&c.u[k], &c.s[k]);
            for (j, &i) in cp.change.iter().enumerate() {
                for r in 0..n {
                    let (dv, e, sv) = (c.du[i * n + r], s[j * n + r].exp(), s[j * n + r]);
                    nll -= sv as f64;
                    let ds = dv * u[i * n + r] * e - w;
                    c.dy[j * n + r] = ds * (1.0 - (sv / cl).powi(2));
                    c.dy[(d2 + j) * n + r] = dv;
                    c.du[i * n + r] = dv * e;
                }
            }
            let d1 = cp.keep.len();
            cp.net.backward(p, g, &mut c.mlp[k], &c.xin[k], &c.dy[..2 * d2 * n], n, Some(&mut c.dx[..d1 * n]));
            for (j, &i) in cp.keep.iter().enumerate() {
                for r in 0..n {
                    c.du[i * n + r] += c.dx[j * n + r];
                }
            }
        }
        nll / denom
    }
}

/// What one training step did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlowStats {
    /// Negative log-likelihood per dimension (nats, normalised units).
    pub nll: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
}

/// Trains a [`RealNvp`] with AdamW on minibatches of normalised rows.
pub struct FlowTrainer {
    model: RealNvp,
    opt: AdamW,
    batch: usize,
    caches: Vec<FlowCache>,
    grads: Vec<Vec<f32>>,
    /// Each shard's share of the loss (reused).
    shares: Vec<f64>,
}

impl FlowTrainer {
    /// A trainer for minibatches of `batch` rows over `threads` shards.
    pub fn new(model: RealNvp, lr: f32, batch: usize, threads: usize) -> Self {
        let opt = AdamW::new(&model.layout, AdamWConfig { lr, max_grad_norm: Some(1.0), ..AdamWConfig::default() });
        let n_shards = threads.clamp(1, batch.max(1));
        let caches = (0..n_shards).map(|i| model.cache(shard_rows(batch, n_shards, i).len())).collect();
        let grads = vec![vec![0.0; model.params.len()]; n_shards];
        Self { model, opt, batch, caches, grads, shares: Vec::with_capacity(n_shards) }
    }

    /// The flow being trained.
    pub fn model(&self) -> &RealNvp {
        &self.model
    }

    /// Sets the learning rate (a schedule is the caller's).
    pub fn set_lr(&mut self, lr: f32) {
        self.opt.set_lr_all(lr);
    }

    /// One AdamW step on the NLL of `x` (`[batch, D]`, normalised, sample-major).
    pub fn step(&mut self, x: &[f32]) -> Result<FlowStats, OptimError> {
        let (d, b) = (self.model.cfg.dim, self.batch);
        assert_eq!(x.len(), b * d, "a minibatch of {b} rows of {d}");
        let model = &self.model;
        let denom = (b * d) as f64;
        let nll = sharded_gradients(&mut self.caches, &mut self.grads, b, &mut self.shares, |rows, c, g| {
            to_feature_major(&x[rows.start * d..rows.end * d], d, &mut c.u[0]);
            model.nll_backward(&model.params, g, c, rows.len(), denom)
        });
        let st = self.opt.step(&mut self.model.params, &mut self.grads[0])?;
        Ok(FlowStats { nll, grad_norm: st.grad_norm as f64 })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::nn::gradcheck::{check_grad, randn};

    fn small(dim: usize, seed: u64) -> RealNvp {
        let cfg = FlowConfig { couplings: 4, width: 8, blocks: 1, ..FlowConfig::new(dim) };
        let rows = randn(50 * dim, 2.0, seed);
        let mut f = RealNvp::new(cfg, DataNorm::fit(&rows, dim), seed).unwrap();
        // Away from the identity, so the couplings' scales and shifts matter.
        let noise = randn(f.params.len(), 0.3, seed + 1);
        f.params.iter_mut().zip(noise).for_each(|(p, e)| *p += e);
        f
    }

    #[test]
    fn nll_gradient_matches_finite_differences() {
        let f = small(5, 1);
        let n = 4;
        let x = randn(n * 5, 1.0, 7);
        let mut c = f.cache(n);
        to_feature_major(&x, 5, &mut c.u[0]);
        let mut g = vec![0.0; f.params.len()];
        f.nll_backward(&f.params, &mut g, &mut c, n, (n * 5) as f64);
        let mut p = f.params.clone();
        check_grad("realnvp nll", &mut p, &g, 1e-2, |p| {
            let mut c = f.cache(n);
            to_feature_major(&x, 5, &mut c.u[0]);
            let mut scratch = vec![0.0; p.len()];
            f.nll_backward(p, &mut scratch, &mut c, n, (n * 5) as f64)
        });
    }

    /// The log-likelihood's log-determinant is the numerical log |det ∂z/∂x| (central
    /// differences in the normalised units, f64 determinant).
    #[test]
    fn log_determinant_matches_the_numerical_jacobian() {
        let d = 4;
        let f = small(d, 3);
        let x = randn(d, 0.8, 11);
        let h = 1e-3f32;
        let mut jac = vec![0.0f64; d * d];
        for i in 0..d {
            let (mut xp, mut xm) = (x.clone(), x.clone());
            xp[i] += h;
            xm[i] -= h;
            let (zp, zm) = (f.to_latent(&xp), f.to_latent(&xm));
            for o in 0..d {
                jac[o * d + i] = (zp[o] as f64 - zm[o] as f64) / (2.0 * h as f64);
            }
        }
        let numeric = log_abs_det(&mut jac, d);
        // The model's: log p − log N(z) + Σ log std.
        let mut data = x.clone();
        f.norm.denormalise(&mut data);
        let lp = f.log_prob(&data)[0];
        let z = f.to_latent(&x);
        let log_n = -0.5 * z.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() - 0.5 * d as f64 * (2.0 * std::f64::consts::PI).ln();
        let log_std: f64 = f.norm.std.iter().map(|&s| (s as f64).ln()).sum();
        let model = lp - log_n + log_std;
        assert!(numeric.abs() > 0.1, "the flow is not the identity: log det {numeric}");
        assert!((model - numeric).abs() < 2e-2, "log det: model {model}, numerical {numeric}");
    }

    /// `sample` inverts `to_latent`: pushing the samples back gives standard-normal latents.
    #[test]
    fn sampling_inverts_the_couplings() {
        let f = small(6, 5);
        let rows = f.sample(200, 2); // one block of the sampler
        let mut x = rows.clone();
        f.norm.normalise(&mut x);
        let z = f.to_latent(&x);
        // Regenerate the latents the sampler drew (same seeds, one block).
        let mut rng = rand_pcg::Pcg64::seed_from_u64(2);
        let v: Vec<f32> = (0..6 * 200).map(|_| StandardNormal.sample(&mut rng)).collect();
        let mut want = vec![0.0; 200 * 6];
        to_sample_major(&v, 6, 200, &mut want);
        let worst = z.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-3, "max |f(f⁻¹(z)) − z| = {worst}");
    }

    /// log |det A| by Gaussian elimination with partial pivoting.
    fn log_abs_det(a: &mut [f64], n: usize) -> f64 {
        let mut ld = 0.0;
        for col in 0..n {
            let piv = (col..n).max_by(|&i, &j| a[i * n + col].abs().total_cmp(&a[j * n + col].abs())).unwrap();
            if piv != col {
                for k in 0..n {
                    a.swap(piv * n + k, col * n + k);
                }
            }
            let p = a[col * n + col];
            ld += p.abs().ln();
            for r in col + 1..n {
                let f = a[r * n + col] / p;
                for k in col..n {
                    a[r * n + k] -= f * a[col * n + k];
                }
            }
        }
        ld
    }
}
