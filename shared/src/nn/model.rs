//! [`ActorCritic`]: the config, the parameter slab with its layout, and the observation
//! normaliser; the types its passes take and return; hot-swapping weights from a flat buffer.
//! The passes themselves live in `train.rs` (teacher-forced forward + backward) and `infer.rs`
//! (autoregressive sampling, V only).

use rand::SeedableRng;

use super::config::{ConfigError, ModelConfig, ENC_TOKENS};
use super::norm::ObsNorm;
use super::params::{Net, ParamGroup, ParamLayout};
use crate::layout::{OBS_DIM, OBS_GROUPS};

/// `ln(2π) / 2`.
pub(crate) const HALF_LN_2PI: f32 = 0.918_938_5;

#[inline(always)]
pub(crate) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + super::simd::exp_fast(-x))
}

/// Samples per shard when `b` samples are split over `shards`: a multiple of the attention
/// kernels' lane count, so every shard is padded at most once.
pub(crate) fn shard_size(b: usize, shards: usize) -> usize {
    b.div_ceil(shards.max(1)).next_multiple_of(super::attention::LANES).max(super::attention::LANES)
}

/// Sizes the passes use, copied out of the config.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Dims {
    pub c: usize,
    pub f: usize,
    pub h: usize,
    pub dh: usize,
    pub a: usize,
    pub k: usize,
    pub hh: usize,
    pub enc_layers: usize,
    pub dec_layers: usize,
    pub log_std_min: f32,
    pub log_std_max: f32,
}

/// A pass was called with buffers that do not fit the model or the workspace.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum NnError {
    /// A slice has the wrong number of floats.
    #[error("model input error: `{what}` has {found} floats, expected {expected}")]
    Shape {
        /// Which argument.
        what: &'static str,
        /// Floats expected.
        expected: usize,
        /// Floats given.
        found: usize,
    },
    /// The workspace was built for a model with another architecture.
    #[error("model input error: the workspace was built for another model configuration; build one with this model")]
    WorkspaceMismatch,
    /// `backward` without a preceding `forward_train` on this workspace.
    #[error("model input error: backward needs a forward_train on the same workspace first")]
    NoForward,
    /// A Q gradient for a forward that did not compute Q.
    #[error("model input error: d_q given but the forward ran without Q (pass with_q = true)")]
    NoQ,
}

impl NnError {
    pub(crate) fn check_len(what: &'static str, expected: usize, found: usize) -> Result<(), NnError> {
        if expected == found {
            Ok(())
        } else {
            Err(NnError::Shape { what, expected, found })
        }
    }
}

/// A flat weights buffer that does not fit this model; the model is left untouched.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum WeightsError {
    /// The buffer was laid out for another architecture.
    #[error("weights refused: fingerprint {found:#018x} does not match this model's {expected:#018x} (another model configuration)")]
    Fingerprint {
        /// This model's fingerprint.
        expected: u64,
        /// The buffer's.
        found: u64,
    },
    /// Wrong number of floats.
    #[error("weights refused: {found} floats, this model needs {expected} (parameters + observation normaliser)")]
    Length {
        /// Floats this model needs.
        expected: usize,
        /// Floats given.
        found: usize,
    },
    /// A NaN or infinity.
    #[error("weights refused: non-finite value {value} in `{tensor}` at element {index}")]
    NonFinite {
        /// Tensor name (or `obs_norm.mean` / `obs_norm.var`).
        tensor: String,
        /// Element within the tensor.
        index: usize,
        /// The value.
        value: f32,
    },
}

/// How [`ActorCritic::act`] picks actions.
pub enum ActMode<'a> {
    /// a = μ + σ·ε with ε ~ N(0, 1) from this generator.
    Sample(&'a mut dyn rand::RngCore),
    /// a = μ ("without sampling"); log π is still reported for the mean.
    Mean,
}

/// Outputs of [`ActorCritic::forward_train`], borrowed from the workspace.
#[derive(Clone, Copy, Debug)]
pub struct Heads<'a> {
    /// μ of every action, `[B, k, 8]`.
    pub mu: &'a [f32],
    /// log σ of every action, `[B, k, 8]` (within the config's bounds).
    pub log_std: &'a [f32],
    /// V(s), `[B]`.
    pub value: &'a [f32],
    /// Q(s, a₁..a_k), `[B]`; empty when the forward ran without Q.
    pub q: &'a [f32],
}

/// dL/d(heads) for [`ActorCritic::backward`]; an empty slice means "no gradient" and skips
/// that head's backward.
#[derive(Clone, Copy, Debug, Default)]
pub struct HeadGrads<'a> {
    /// dL/dμ, `[B, k, 8]` or empty.
    pub mu: &'a [f32],
    /// dL/d log σ, `[B, k, 8]` or empty.
    pub log_std: &'a [f32],
    /// dL/dV, `[B]` or empty.
    pub value: &'a [f32],
    /// dL/dQ, `[B]` or empty.
    pub q: &'a [f32],
}

/// Owned, reusable buffers for head gradients (what the loss functions write into).
#[derive(Clone, Debug, Default)]
pub struct HeadGradBuf {
    /// dL/dμ, `[B, k, 8]`.
    pub mu: Vec<f32>,
    /// dL/d log σ, `[B, k, 8]`.
    pub log_std: Vec<f32>,
    /// dL/dV, `[B]`.
    pub value: Vec<f32>,
    /// dL/dQ, `[B]`.
    pub q: Vec<f32>,
}

impl HeadGradBuf {
    /// Zeroed buffers for a batch of `batch` samples of `cfg`'s model.
    pub fn new(cfg: &ModelConfig, batch: usize) -> Self {
        let ka = batch * cfg.chunk_len * cfg.act_dim;
        Self { mu: vec![0.0; ka], log_std: vec![0.0; ka], value: vec![0.0; batch], q: vec![0.0; batch] }
    }
    /// Sets every gradient to zero.
    pub fn zero(&mut self) {
        for v in [&mut self.mu, &mut self.log_std, &mut self.value, &mut self.q] {
            v.fill(0.0);
        }
    }
    /// All four heads, for a forward that computed Q.
    pub fn all(&self) -> HeadGrads<'_> {
        HeadGrads { mu: &self.mu, log_std: &self.log_std, value: &self.value, q: &self.q }
    }
    /// μ, log σ and V (PPO, BC, AWR): Q's backward is skipped.
    pub fn without_q(&self) -> HeadGrads<'_> {
        HeadGrads { q: &[], ..self.all() }
    }
}

/// Floating-point work of the passes, counted from the layer shapes (2 FLOPs per multiply-add;
/// matmuls and attention only — elementwise ops are a few percent and not counted).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FlopCount {
    /// One [`ActorCritic::act`] chunk: encoder, V head, k KV-cached decoder steps.
    pub infer_per_chunk: u64,
    /// One sample of `forward_train` without Q.
    pub train_forward_per_sample: u64,
    /// One sample of `forward_train` without Q plus the full `backward`.
    pub train_step_per_sample: u64,
}

/// The transformer actor-critic of DESIGN §5.
///
/// Parameters live in one flat `f32` slab ([`params`](Self::params)) whose layout
/// ([`layout`](Self::layout)) names every tensor; gradients and optimiser moments use the same
/// layout. The observation normaliser belongs to the model and is applied inside every pass.
#[derive(Clone, Debug)]
pub struct ActorCritic {
    cfg: ModelConfig,
    layout: ParamLayout,
    net: Net,
    params: Vec<f32>,
    obs_norm: ObsNorm,
    fingerprint: u64,
}

impl ActorCritic {
    /// A freshly initialised model (see [`ModelConfig::init_std`] for the scheme); `seed`
    /// makes it reproducible.
    pub fn new(cfg: ModelConfig, seed: u64) -> Result<Self, ConfigError> {
        let mut m = Self::zeroed(cfg)?;
        m.layout.init(&mut m.params, &mut rand_pcg::Pcg64::seed_from_u64(seed), |_| true);
        Ok(m)
    }

    /// The model with every parameter 0 (the checkpoint loader fills them).
    pub(crate) fn zeroed(cfg: ModelConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let (layout, net) = ParamLayout::build(&cfg);
        let params = vec![0.0; layout.len()];
        let obs_norm = ObsNorm::new(OBS_DIM, cfg.obs_norm_eps, cfg.obs_clip);
        let fingerprint = cfg.fingerprint();
        Ok(Self { cfg, layout, net, params, obs_norm, fingerprint })
    }

    /// Re-initialises the tensors of one group (e.g. the V head after BC pretraining, DESIGN
    /// §6), leaving every other tensor untouched.
    pub fn reinit(&mut self, group: ParamGroup, seed: u64) {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        self.layout.init(&mut self.params, &mut rng, |e| e.group == group);
    }

    /// Multiplies the policy's σ by `f > 0` for every input ([`ModelConfig::with_std_scale`]);
    /// the parameters do not change.
    pub fn scale_std(&mut self, f: f32) -> Result<(), ConfigError> {
        let cfg = self.cfg.with_std_scale(f);
        cfg.validate()?;
        self.fingerprint = cfg.fingerprint();
        self.cfg = cfg;
        Ok(())
    }

    /// The architecture.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }
    /// [`ModelConfig::fingerprint`] of the architecture (cached).
    pub fn fingerprint(&self) -> u64 {
        self.fingerprint
    }
    /// Name, shape, offset and group of every tensor of the slab.
    pub fn layout(&self) -> &ParamLayout {
        &self.layout
    }
    /// The parameter slab.
    pub fn params(&self) -> &[f32] {
        &self.params
    }
    /// The parameter slab, for the optimiser.
    pub fn params_mut(&mut self) -> &mut [f32] {
        &mut self.params
    }
    /// Floats in the slab.
    pub fn num_params(&self) -> usize {
        self.params.len()
    }
    /// The observation normaliser.
    pub fn obs_norm(&self) -> &ObsNorm {
        &self.obs_norm
    }
    /// The observation normaliser, to update or freeze it.
    pub fn obs_norm_mut(&mut self) -> &mut ObsNorm {
        &mut self.obs_norm
    }

    pub(crate) fn net(&self) -> &Net {
        &self.net
    }

    pub(crate) fn dims(&self) -> Dims {
        let c = &self.cfg;
        Dims {
            c: c.d_model,
            f: c.d_ff,
            h: c.n_heads,
            dh: c.head_dim(),
            a: c.act_dim,
            k: c.chunk_len,
            hh: c.head_hidden,
            enc_layers: c.enc_layers,
            dec_layers: c.dec_layers,
            log_std_min: c.log_std_min,
            log_std_max: c.log_std_max,
        }
    }

    /// Samples in `obs`, which must be a whole number of observations.
    pub(crate) fn batch_of(&self, obs: &[f32]) -> Result<usize, NnError> {
        let b = obs.len() / OBS_DIM;
        NnError::check_len("obs", b * OBS_DIM, obs.len())?;
        Ok(b)
    }

    // -----------------------------------------------------------------------------------------
    // Flat weights (hot-swap over shared memory)
    // -----------------------------------------------------------------------------------------

    /// Floats of the flat weights buffer: the parameter slab, then the normaliser's mean
    /// `[36]` and variance `[36]`.
    pub fn flat_len(&self) -> usize {
        self.params.len() + 2 * OBS_DIM
    }

    /// Writes the flat weights buffer (see [`flat_len`](Self::flat_len)) into `dst`.
    pub fn write_flat(&self, dst: &mut [f32]) -> Result<(), WeightsError> {
        if dst.len() != self.flat_len() {
            return Err(WeightsError::Length { expected: self.flat_len(), found: dst.len() });
        }
        let (p, rest) = dst.split_at_mut(self.params.len());
        p.copy_from_slice(&self.params);
        rest[..OBS_DIM].copy_from_slice(self.obs_norm.mean());
        rest[OBS_DIM..].copy_from_slice(self.obs_norm.var());
        Ok(())
    }

    /// Replaces parameters and normaliser statistics from a flat weights buffer produced by
    /// [`write_flat`](Self::write_flat) on a model with fingerprint `fingerprint`. Everything
    /// is checked first (fingerprint, length, finiteness); on error the model is untouched.
    /// Copies only: no allocation.
    pub fn load_flat(&mut self, fingerprint: u64, src: &[f32]) -> Result<(), WeightsError> {
        self.check_flat(fingerprint, src)?;
        let np = self.params.len();
        self.params.copy_from_slice(&src[..np]);
        let count = self.obs_norm.count();
        self.obs_norm.set_stats(&src[np..np + OBS_DIM], &src[np + OBS_DIM..], count);
        Ok(())
    }

    /// The checks of [`load_flat`](Self::load_flat), without loading.
    pub fn check_flat(&self, fingerprint: u64, src: &[f32]) -> Result<(), WeightsError> {
        if fingerprint != self.fingerprint {
            return Err(WeightsError::Fingerprint { expected: self.fingerprint, found: fingerprint });
        }
        if src.len() != self.flat_len() {
            return Err(WeightsError::Length { expected: self.flat_len(), found: src.len() });
        }
        if let Some(i) = src.iter().position(|v| !v.is_finite()) {
            let np = self.params.len();
            let (tensor, index) = if i < np {
                let e = self.layout.entries().iter().find(|e| e.range().contains(&i)).expect("layout tiles the slab");
                (e.name.clone(), i - e.offset)
            } else if i < np + OBS_DIM {
                ("obs_norm.mean".into(), i - np)
            } else {
                ("obs_norm.var".into(), i - np - OBS_DIM)
            };
            return Err(WeightsError::NonFinite { tensor, index, value: src[i] });
        }
        Ok(())
    }

    // -----------------------------------------------------------------------------------------
    // Work
    // -----------------------------------------------------------------------------------------

    /// FLOPs of the passes (see [`FlopCount`]).
    pub fn flops(&self) -> FlopCount {
        let d = self.dims();
        let (c, f, a, k, hh) = (d.c, d.f, d.a, d.k, d.hh);
        let e = ENC_TOKENS;
        let attn = |tq: usize, tk: usize, causal: bool| {
            super::attention::AttnDims { n: 1, tq, tk, heads: d.h, dh: d.dh, causal }.macs_per_sample()
        };
        let obs_embed: usize = OBS_GROUPS.iter().map(|g| g.len * c).sum();
        let enc_block = e * (3 * c * c + c * c + 2 * c * f);
        let head = c * hh + hh;
        let enc_lin = obs_embed + d.enc_layers * enc_block + head;
        let enc_attn = d.enc_layers * attn(e, e, false);
        // Decoder over t tokens (self, cross q/out, feed-forward) plus cross K/V on the encoder.
        let dec_lin = |t: usize| d.dec_layers * (t * (3 * c * c + c * c + 2 * c * c + 2 * c * f) + e * 2 * c * c);
        let dec_attn = |t: usize| d.dec_layers * (attn(t, t, true) + attn(t, e, false));
        // Inference: k single-token steps, k−1 action embeddings, the μ|log σ head per step.
        let infer = enc_lin + enc_attn + dec_lin(k) + dec_attn(k) + (k - 1) * a * c + k * 2 * a * c;
        // Training without Q: T = k tokens, all k actions embedded, the head on all T tokens.
        let lin = enc_lin + dec_lin(k) + k * a * c + k * 2 * a * c;
        let att = enc_attn + dec_attn(k);
        let fwd = lin + att;
        // Backward: dW for every linear, dX for every linear but the two input embeddings,
        // attention about twice its forward.
        let bwd = 2 * lin - obs_embed - k * a * c + 2 * att;
        FlopCount {
            infer_per_chunk: 2 * infer as u64,
            train_forward_per_sample: 2 * fwd as u64,
            train_step_per_sample: 2 * (fwd + bwd) as u64,
        }
    }
}
