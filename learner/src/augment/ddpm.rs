//! DDPM (Ho et al. 2020) on flat vectors: the diffusion generator of seed 2.
//!
//! - **Forward process** `q(x_t | x_0) = N(√ᾱ_t·x_0, (1 − ᾱ_t)·I)`, `ᾱ_t = Π_{s≤t} (1 − β_s)`, t = 1…T,
//!   with a cosine schedule (Nichol & Dhariwal 2021, `s = 0.008`, β ≤ 0.999) or the linear one of
//!   Ho et al. (β from 1e-4 to 0.02 at T = 1000, both ends scaled by 1000/T for other T). The
//!   seed paper writes the forward mean as `(1 − β)·τ`; it is `√(1 − β)·τ`.
//! - **ε-prediction**: a residual MLP ([`ResMlp`]) sees `[x_t, sin/cos(t·ω_i)]` (the step's
//!   sinusoidal features concatenated to the input, SynthER's conditioning) and predicts the
//!   noise; the loss is `mean ‖ε − ε_θ(x_t, t)‖²` over uniformly drawn t (Ho's "simple" loss).
//! - **Ancestral sampling** from `x_T ~ N(0, I)`: `x̂_0 = (x_t − √(1 − ᾱ_t)·ε_θ)/√ᾱ_t`
//!   (clipped to ±`clip` in normalised units), then
//!   `x_{t−1} ~ N(c₁·x̂_0 + c₂·x_t, β̃_t)` with the posterior coefficients
//!   `c₁ = β_t√ᾱ_{t−1}/(1 − ᾱ_t)`, `c₂ = (1 − ᾱ_{t−1})√α_t/(1 − ᾱ_t)`,
//!   `β̃_t = β_t(1 − ᾱ_{t−1})/(1 − ᾱ_t)`. Without the clip this is exactly Ho's
//!   `x_{t−1} = (x_t − β_t/√(1 − ᾱ_t)·ε_θ)/√α_t + σ_t z` (the seed paper drops the
//!   `1/√(1 − ᾱ_t)`).
//!
//! The model works on `(x − mean)/std` of its training data ([`DataNorm`]). Checkpoint kind
//! [`KIND`]: the config as JSON under [`KEY_CONFIG`], the MLP's tensors (`eps.*`) and
//! `data_norm.*`, plus whatever metadata the caller adds (the segment layout).

use std::collections::BTreeMap;
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use shared::nn::checkpoint::{CheckpointError, CheckpointErrorKind, ModelFile};
use shared::nn::{AdamW, AdamWConfig, LayoutBuilder, OptimError, ParamLayout};

use super::mlp::{MlpCache, MlpShape, ResMlp};
use super::norm::{shard_rows, sharded_gradients, to_feature_major, DataNorm};

/// Checkpoint kind.
pub const KIND: &str = "ddpm";
/// Metadata key of the [`DdpmConfig`].
pub const KEY_CONFIG: &str = "liftrl.ddpm_config";

/// The β schedule.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BetaSchedule {
    /// Ho et al.'s linear β, scaled to T.
    Linear,
    /// Nichol & Dhariwal's cosine ᾱ.
    Cosine,
}

/// The diffusion model's architecture and process.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DdpmConfig {
    /// Data dimensions D.
    pub dim: usize,
    /// Hidden width of the ε-network.
    pub width: usize,
    /// Residual blocks of the ε-network.
    pub blocks: usize,
    /// Diffusion steps T.
    pub steps: usize,
    /// β schedule.
    pub schedule: BetaSchedule,
    /// Sinusoidal features of t appended to the input (even).
    pub time_features: usize,
    /// Clip of the predicted x̂₀ while sampling, in normalised units (0: none).
    pub clip: f32,
}

impl DdpmConfig {
    /// The defaults for `dim` dimensions: width 256, 3 blocks, T = 100, cosine, 32 time features,
    /// clip 5. SynthER uses width 1024 and 6 blocks for single transitions on a GPU; width 256
    /// trains 6.7× faster than 512 × 4 blocks here. The width must be at least `dim`: at high
    /// noise the network has to pass `x_t` through (ε ≈ x_t), and a narrower one cannot — its
    /// samples blow up (seen at H = 8, 268 dimensions, width 256: 1 valid segment in 5,362).
    pub fn new(dim: usize) -> Self {
        Self { dim, width: 256.max(dim), blocks: 3, steps: 100, schedule: BetaSchedule::Cosine, time_features: 32, clip: 5.0 }
    }

    /// Refuses sizes the model cannot have.
    pub fn validate(&self) -> Result<(), String> {
        if self.dim == 0 || self.width < self.dim {
            return Err(format!(
                "width {} for {} dimensions: the ε-network must be at least as wide as the data (it passes x_t through at high noise)",
                self.width, self.dim
            ));
        }
        if !(2..=10_000).contains(&self.steps) {
            return Err(format!("steps {} (expected 2..=10000)", self.steps));
        }
        if self.time_features == 0 || !self.time_features.is_multiple_of(2) {
            return Err(format!("time_features {} (expected an even number ≥ 2)", self.time_features));
        }
        if !(self.clip.is_finite() && self.clip >= 0.0) {
            return Err(format!("clip {} (expected a finite number ≥ 0)", self.clip));
        }
        Ok(())
    }
}

/// β, α and ᾱ per step (index t − 1 for step t), in f64.
#[derive(Clone, Debug, PartialEq)]
pub struct NoiseSchedule {
    /// β_t.
    pub beta: Vec<f64>,
    /// ᾱ_t.
    pub alpha_bar: Vec<f64>,
}

impl NoiseSchedule {
    /// The schedule of `kind` over `steps` steps.
    pub fn new(kind: BetaSchedule, steps: usize) -> Self {
        let t = steps as f64;
        let beta: Vec<f64> = match kind {
            BetaSchedule::Linear => {
                let scale = 1000.0 / t;
                let (lo, hi) = (1e-4 * scale, (0.02 * scale).min(0.999));
                (0..steps).map(|i| lo + (hi - lo) * i as f64 / (t - 1.0).max(1.0)).collect()
            }
            BetaSchedule::Cosine => {
                let f = |i: f64| ((i / t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
                (1..=steps).map(|i| (1.0 - f(i as f64) / f(i as f64 - 1.0)).min(0.999)).collect()
            }
        };
        let mut alpha_bar = Vec::with_capacity(steps);
        let mut acc = 1.0;
        for b in &beta {
            acc *= 1.0 - b;
            alpha_bar.push(acc);
        }
        Self { beta, alpha_bar }
    }

    /// ᾱ_{t} for step t (1-based); ᾱ_0 = 1.
    pub fn alpha_bar(&self, t: usize) -> f64 {
        if t == 0 {
            1.0
        } else {
            self.alpha_bar[t - 1]
        }
    }

    /// `x_t = √ᾱ_t·x_0 + √(1 − ᾱ_t)·ε`, elementwise.
    pub fn q_sample(&self, x0: &[f32], eps: &[f32], t: usize, out: &mut [f32]) {
        let ab = self.alpha_bar(t);
        let (a, b) = (ab.sqrt() as f32, (1.0 - ab).sqrt() as f32);
        for ((o, &x), &e) in out.iter_mut().zip(x0).zip(eps) {
            *o = a * x + b * e;
        }
    }
}

/// A diffusion model: config, schedule, ε-network weights and the data normaliser.
#[derive(Clone, Debug)]
pub struct Ddpm {
    cfg: DdpmConfig,
    sched: NoiseSchedule,
    norm: DataNorm,
    layout: ParamLayout,
    params: Vec<f32>,
    net: ResMlp,
}

impl Ddpm {
    fn layout(cfg: &DdpmConfig) -> (ParamLayout, ResMlp) {
        let mut b = LayoutBuilder::new();
        let shape = MlpShape { inp: cfg.dim + cfg.time_features, width: cfg.width, blocks: cfg.blocks, out: cfg.dim };
        let net = ResMlp::build(&mut b, "eps", shape, 0.0);
        (b.finish(), net)
    }

    /// A fresh model (weights from `seed`) for data normalised by `norm`.
    pub fn new(cfg: DdpmConfig, norm: DataNorm, seed: u64) -> Result<Self, String> {
        cfg.validate()?;
        if norm.dim() != cfg.dim {
            return Err(format!("the normaliser has {} dimensions, the config {}", norm.dim(), cfg.dim));
        }
        let (layout, net) = Self::layout(&cfg);
        let mut params = vec![0.0; layout.len()];
        layout.init(&mut params, &mut rand_pcg::Pcg64::seed_from_u64(seed), |_| true);
        let sched = NoiseSchedule::new(cfg.schedule, cfg.steps);
        Ok(Self { cfg, sched, norm, layout, params, net })
    }

    /// The config.
    pub fn config(&self) -> &DdpmConfig {
        &self.cfg
    }
    /// The schedule.
    pub fn schedule(&self) -> &NoiseSchedule {
        &self.sched
    }
    /// The data normaliser.
    pub fn norm(&self) -> &DataNorm {
        &self.norm
    }
    /// Parameters.
    pub fn num_params(&self) -> usize {
        self.params.len()
    }
    /// Multiply-adds of one ε-network pass per row.
    pub fn macs_per_row(&self) -> usize {
        self.net.macs_per_row()
    }

    /// Writes the sinusoidal features of each row's step, `[sin(t·ω_i), cos(t·ω_i)]` with
    /// `ω_i = 1000^(−i/(F/2))`, into the rows after the data of the network input
    /// `xin [D + F, n]` (feature-major); the caller puts `x_t` in its first D rows.
    fn time_features(&self, step_of: impl Fn(usize) -> usize, n: usize, xin: &mut [f32]) {
        let (d, half) = (self.cfg.dim, self.cfg.time_features / 2);
        for i in 0..half {
            let w = (-(1000f64.ln()) * i as f64 / half as f64).exp();
            for r in 0..n {
                let (s, c) = (step_of(r) as f64 * w).sin_cos();
                xin[(d + i) * n + r] = s as f32;
                xin[(d + half + i) * n + r] = c as f32;
            }
        }
    }

    /// `n` samples, denormalised, sample-major `[n, D]`. Rows are drawn in blocks of 256, each
    /// from its own generator seeded by `seed` and the block's index, so the result does not
    /// depend on the threads.
    pub fn sample(&self, n: usize, seed: u64) -> Vec<f32> {
        const BLOCK: usize = 256;
        let d = self.cfg.dim;
        let mut out = vec![0.0f32; n * d];
        out.par_chunks_mut(BLOCK * d).enumerate().for_each(|(bi, rows)| {
            let m = rows.len() / d;
            let mut rng = rand_pcg::Pcg64::seed_from_u64(seed ^ (bi as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
            let mut cache = MlpCache::new(&self.net, m);
            let mut x: Vec<f32> = (0..d * m).map(|_| StandardNormal.sample(&mut rng)).collect(); // [D, m]
            let mut xin = vec![0.0f32; (d + self.cfg.time_features) * m];
            for t in (1..=self.cfg.steps).rev() {
                xin[..d * m].copy_from_slice(&x);
                self.time_features(|_| t, m, &mut xin);
                self.net.forward(&self.params, &mut cache, &xin, m);
                let eps = cache.output(m);
                let (ab, ab_prev, beta) = (self.sched.alpha_bar(t), self.sched.alpha_bar(t - 1), self.sched.beta[t - 1]);
                let c1 = (beta * ab_prev.sqrt() / (1.0 - ab)) as f32;
                let c2 = ((1.0 - ab_prev) * (1.0 - beta).sqrt() / (1.0 - ab)) as f32;
                let sigma = (beta * (1.0 - ab_prev) / (1.0 - ab)).sqrt() as f32;
                let (ra, rb) = ((1.0 / ab.sqrt()) as f32, ((1.0 - ab) / ab).sqrt() as f32);
                for (xv, &e) in x.iter_mut().zip(eps) {
                    let mut x0 = ra * *xv - rb * e;
                    if self.cfg.clip > 0.0 {
                        x0 = x0.clamp(-self.cfg.clip, self.cfg.clip);
                    }
                    let z: f32 = if t > 1 { StandardNormal.sample(&mut rng) } else { 0.0 };
                    *xv = c1 * x0 + c2 * *xv + sigma * z;
                }
            }
            super::norm::to_sample_major(&x, d, m, rows);
            self.norm.denormalise(rows);
        });
        out
    }

    /// The ε-MSE per dimension of the normalised rows `x0` (`[n, D]`) noised to step `t` with
    /// noise drawn from `seed`: the training loss at one step of the process (diagnostics, and
    /// a held-out loss).
    pub fn loss_at(&self, x0: &[f32], t: usize, seed: u64) -> f64 {
        let d = self.cfg.dim;
        let n = x0.len() / d;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let eps: Vec<f32> = (0..n * d).map(|_| StandardNormal.sample(&mut rng)).collect();
        let mut xt = vec![0.0f32; n * d];
        self.sched.q_sample(x0, &eps, t, &mut xt);
        let mut xin = vec![0.0f32; (d + self.cfg.time_features) * n];
        super::norm::to_feature_major(&xt, d, &mut xin[..d * n]);
        self.time_features(|_| t, n, &mut xin);
        let mut cache = MlpCache::new(&self.net, n);
        self.net.forward(&self.params, &mut cache, &xin, n);
        let out = cache.output(n);
        let mut sum = 0.0f64;
        for f in 0..d {
            for r in 0..n {
                sum += ((out[f * n + r] - eps[r * d + f]) as f64).powi(2);
            }
        }
        sum / (n * d) as f64
    }

    /// Saves atomically; `extra` goes into the metadata as is.
    pub fn save(&self, path: &Path, extra: &BTreeMap<String, String>, provenance: Option<&str>) -> Result<(), CheckpointError> {
        let mut f = ModelFile { meta: extra.clone(), tensors: Vec::new() };
        f.meta.insert(KEY_CONFIG.into(), serde_json::to_string(&self.cfg).expect("the config serialises"));
        for e in self.layout.entries() {
            f.push(e.name.clone(), e.shape.clone(), &self.params[e.range()]);
        }
        self.norm.write(&mut f);
        f.save(path, KIND, provenance)
    }

    /// Loads a [`KIND`] checkpoint; returns the model and the file's other metadata.
    pub fn load(path: &Path) -> Result<(Self, BTreeMap<String, String>), CheckpointError> {
        Self::from_file(ModelFile::load(path, KIND)?, path)
    }

    /// Reads the model out of a loaded [`KIND`] file (`path` names it in errors).
    pub fn from_file(mut f: ModelFile, path: &Path) -> Result<(Self, BTreeMap<String, String>), CheckpointError> {
        let at = |e: CheckpointError| CheckpointError { path: Some(path.to_path_buf()), ..e };
        let bad = |reason: String| at(CheckpointErrorKind::Metadata { key: KEY_CONFIG, reason }.into());
        let cfg: DdpmConfig = serde_json::from_str(f.meta(KEY_CONFIG).map_err(at)?).map_err(|e| bad(e.to_string()))?;
        cfg.validate().map_err(bad)?;
        let (layout, net) = Self::layout(&cfg);
        let mut params = vec![0.0; layout.len()];
        for e in layout.entries() {
            params[e.range()].copy_from_slice(&f.take(&e.name, &e.shape).map_err(at)?);
        }
        let norm = DataNorm::read(&mut f, cfg.dim).map_err(at)?;
        let mut meta = std::mem::take(&mut f.meta);
        meta.remove(KEY_CONFIG);
        f.finish().map_err(at)?;
        let sched = NoiseSchedule::new(cfg.schedule, cfg.steps);
        Ok((Self { cfg, sched, norm, layout, params, net }, meta))
    }
}

/// One shard's buffers.
struct Shard {
    cache: MlpCache,
    xin: Vec<f32>,
    dy: Vec<f32>,
}

/// What one training step did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DdpmStats {
    /// `mean ‖ε − ε_θ‖²` per dimension.
    pub loss: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
}

/// Trains a [`Ddpm`] with AdamW on minibatches of normalised rows.
pub struct DdpmTrainer {
    model: Ddpm,
    opt: AdamW,
    batch: usize,
    shards: Vec<Shard>,
    grads: Vec<Vec<f32>>,
    /// Each shard's share of the loss (reused).
    shares: Vec<f64>,
    rng: rand_pcg::Pcg64,
    /// `[B, D]`: the drawn noise, then `x_t` (sample-major), and the steps.
    eps: Vec<f32>,
    xt: Vec<f32>,
    steps: Vec<usize>,
}

impl DdpmTrainer {
    /// A trainer for minibatches of `batch` rows over `threads` shards.
    pub fn new(model: Ddpm, lr: f32, batch: usize, threads: usize, seed: u64) -> Self {
        let opt = AdamW::new(&model.layout, AdamWConfig { lr, max_grad_norm: Some(1.0), ..AdamWConfig::default() });
        let n_shards = threads.clamp(1, batch.max(1));
        let inp = model.cfg.dim + model.cfg.time_features;
        let shards = (0..n_shards)
            .map(|i| {
                let rows = shard_rows(batch, n_shards, i).len();
                Shard { cache: MlpCache::new(&model.net, rows), xin: vec![0.0; inp * rows], dy: vec![0.0; model.cfg.dim * rows] }
            })
            .collect();
        let grads = vec![vec![0.0; model.params.len()]; n_shards];
        let d = model.cfg.dim;
        Self {
            opt,
            batch,
            shards,
            grads,
            shares: Vec::with_capacity(n_shards),
            rng: rand_pcg::Pcg64::seed_from_u64(seed),
            eps: vec![0.0; batch * d],
            xt: vec![0.0; batch * d],
            steps: vec![0; batch],
            model,
        }
    }

    /// The model being trained.
    pub fn model(&self) -> &Ddpm {
        &self.model
    }

    /// Sets the learning rate (a schedule is the caller's).
    pub fn set_lr(&mut self, lr: f32) {
        self.opt.set_lr_all(lr);
    }

    /// One AdamW step on `x0` (`[batch, D]`, normalised, sample-major): draws t ~ U{1..T} and
    /// ε ~ N(0, I) per row, regresses ε_θ(x_t, t) on ε.
    pub fn step(&mut self, x0: &[f32]) -> Result<DdpmStats, OptimError> {
        let (d, b) = (self.model.cfg.dim, self.batch);
        assert_eq!(x0.len(), b * d, "a minibatch of {b} rows of {d}");
        for (r, t) in self.steps.iter_mut().enumerate() {
            *t = self.rng.random_range(1..=self.model.cfg.steps);
            for e in &mut self.eps[r * d..(r + 1) * d] {
                *e = StandardNormal.sample(&mut self.rng);
            }
            let rows = r * d..(r + 1) * d;
            self.model.sched.q_sample(&x0[rows.clone()], &self.eps[rows.clone()], *t, &mut self.xt[rows]);
        }
        let model = &self.model;
        let (eps, xt, steps) = (&self.eps, &self.xt, &self.steps);
        let scale = 2.0 / (b * d) as f32;
        let loss = sharded_gradients(&mut self.shards, &mut self.grads, b, &mut self.shares, |rows, s, grad| {
            let n = rows.len();
            to_feature_major(&xt[rows.start * d..rows.end * d], d, &mut s.xin[..d * n]);
            model.time_features(|j| steps[rows.start + j], n, &mut s.xin);
            model.net.forward(&model.params, &mut s.cache, &s.xin, n);
            let out = s.cache.output(n);
            let mut loss = 0.0f64;
            for f in 0..d {
                for (j, r) in rows.clone().enumerate() {
                    let diff = out[f * n + j] - eps[r * d + f];
                    loss += (diff as f64).powi(2);
                    s.dy[f * n + j] = scale * diff;
                }
            }
            model.net.backward(&model.params, grad, &mut s.cache, &s.xin, &s.dy[..d * n], n, None);
            loss
        });
        let st = self.opt.step(&mut self.model.params, &mut self.grads[0])?;
        Ok(DdpmStats { loss: loss / (b * d) as f64, grad_norm: st.grad_norm as f64 })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::nn::gradcheck::randn;

    /// The forward process has the marginal the schedule says: for x₀ with variance v,
    /// Var[x_t] = ᾱ_t·v + 1 − ᾱ_t and E[x_t] = √ᾱ_t·E[x₀]; ᾱ falls monotonically to ~0.
    #[test]
    fn forward_marginals_follow_the_schedule() {
        for kind in [BetaSchedule::Cosine, BetaSchedule::Linear] {
            let s = NoiseSchedule::new(kind, 100);
            assert!(s.alpha_bar.windows(2).all(|w| w[1] < w[0]), "{kind:?}: ᾱ decreases");
            assert!(s.alpha_bar(100) < 1e-3, "{kind:?}: ᾱ_T = {}", s.alpha_bar(100));
            assert!(s.alpha_bar(1) > 0.98, "{kind:?}: ᾱ_1 = {}", s.alpha_bar(1));
            let n = 200_000;
            let x0: Vec<f32> = randn(n, 3.0, 1).iter().map(|v| v + 2.0).collect(); // mean 2, var 9
            let eps = randn(n, 1.0, 2);
            let mut xt = vec![0.0; n];
            for t in [1, 10, 50, 90, 100] {
                s.q_sample(&x0, &eps, t, &mut xt);
                let m = xt.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
                let var = xt.iter().map(|&v| (v as f64 - m).powi(2)).sum::<f64>() / n as f64;
                let ab = s.alpha_bar(t);
                let (want_m, want_v) = (ab.sqrt() * 2.0, ab * 9.0 + 1.0 - ab);
                assert!((m - want_m).abs() < 0.03, "{kind:?} t={t}: mean {m} vs {want_m}");
                assert!((var / want_v - 1.0).abs() < 0.02, "{kind:?} t={t}: var {var} vs {want_v}");
            }
        }
    }

    #[test]
    fn checkpoints_round_trip_and_other_kinds_are_refused() {
        let dir = std::env::temp_dir().join(format!("liftrl-ddpm-ck-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let rows = randn(40 * 3, 1.0, 3);
        let cfg = DdpmConfig { width: 16, blocks: 1, steps: 10, ..DdpmConfig::new(3) };
        let m = Ddpm::new(cfg, DataNorm::fit(&rows, 3), 5).unwrap();
        let path = dir.join("g.safetensors");
        let extra = BTreeMap::from([("liftrl.segment".to_string(), "{}".to_string())]);
        m.save(&path, &extra, None).unwrap();
        let (back, meta) = Ddpm::load(&path).unwrap();
        assert_eq!(back.params, m.params);
        assert_eq!(back.norm, m.norm);
        assert_eq!(meta.get("liftrl.segment").map(String::as_str), Some("{}"));
        assert_eq!(back.sample(5, 9), m.sample(5, 9), "sampling is a function of the seed");
        // An actor-critic loader refuses it, naming both kinds.
        let err = shared::nn::checkpoint::load(&path, None).unwrap_err().to_string();
        assert!(err.contains("\"ddpm\"") && err.contains("\"actor_critic\""), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
