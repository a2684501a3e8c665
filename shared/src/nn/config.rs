//! [`ModelConfig`]: the architecture of the actor-critic, one serde table with documented
//! defaults (the `small` preset at k = 4), plus its validation and its fingerprint.

use serde::{Deserialize, Serialize};

use crate::layout::{ACT_DIM, OBS_DIM, OBS_GROUPS};

/// Largest supported chunk length. The attention kernels keep one row of scores on the stack;
/// this bounds it (decoder sequences are at most `MAX_CHUNK_LEN + 1` tokens).
pub const MAX_CHUNK_LEN: usize = 16;

/// Largest width (`d_model`, `d_ff`, `head_hidden`) a config may ask for: far above anything
/// that trains on a CPU, low enough that sizes computed from a config (from a file, a TOML
/// table or a weights sample) cannot overflow.
pub const MAX_WIDTH: usize = 1 << 16;

/// Largest `enc_layers` / `dec_layers`, for the same reason.
pub const MAX_LAYERS: usize = 256;

/// Number of encoder tokens: one per observation group ([`OBS_GROUPS`]).
pub const ENC_TOKENS: usize = OBS_GROUPS.len();

/// The architecture of the transformer actor-critic (DESIGN §5).
///
/// Every field has a default (the `small` preset with k = 4), so a TOML table only names what it
/// changes. Everything but `preset` is part of the architecture: two configs are compatible
/// (a checkpoint or a weights sample fits a model) exactly when all other fields are equal, and
/// the [`fingerprint`](ModelConfig::fingerprint) hashes exactly those fields.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Preset this config started from, a label only (default: `"small"`). Not part of the
    /// architecture.
    pub preset: String,
    /// Width of every token (default: `64`; `base`: `128`).
    pub d_model: usize,
    /// Attention heads; must divide `d_model` (default: `4`).
    pub n_heads: usize,
    /// Hidden width of the GELU feed-forward blocks (default: `128`; `base`: `256`).
    pub d_ff: usize,
    /// Encoder blocks (default: `2`).
    pub enc_layers: usize,
    /// Decoder blocks (default: `2`).
    pub dec_layers: usize,
    /// k, actions per chunk, 1..=16 (default: `4`; the papers compare 1, 4 and 8).
    pub chunk_len: usize,
    /// Floats per observation; must equal [`OBS_DIM`] (default: `36`). Stored so a checkpoint
    /// describes itself.
    pub obs_dim: usize,
    /// Floats per action; must equal [`ACT_DIM`] (default: `8`).
    pub act_dim: usize,
    /// Hidden width of the V and Q heads (default: `64`).
    pub head_hidden: usize,
    /// Lower bound of log σ (default: `-3.0`, σ ≥ 0.05, the demonstrations' own noise level).
    /// The head maps its raw output r to `log_std_min + (log_std_max - log_std_min) ·
    /// sigmoid(r)`, smooth and bounded. With −5, ArCHer's NLL drove the gripper's σ to e⁻⁵ on
    /// demonstrations whose gripper actions are exactly ±1; that term then dominated the shared
    /// trunk (offline success 16 % sampled / 41 % mean instead of 50 % / 84 %) and PPO's ratios
    /// exploded after `train --init` (docs/offline.md, "The σ floor").
    pub log_std_min: f32,
    /// Upper bound of log σ (default: `1.0`).
    pub log_std_max: f32,
    /// log σ of the freshly initialised policy (default: `0.0`, σ = 1 as rsl_rl's
    /// `init_noise_std`); must lie strictly inside the bounds.
    pub init_log_std: f32,
    /// Standard deviation of the normal init of attention/feed-forward/head weights and of the
    /// type, position and start embeddings (default: `0.02`, GPT-2). Residual output projections
    /// use `init_std / sqrt(2 · (enc_layers + dec_layers))`; the observation and action
    /// embeddings use `1 / sqrt(fan_in)`.
    pub init_std: f32,
    /// LayerNorm epsilon (default: `1e-5`, PyTorch's).
    pub ln_eps: f32,
    /// Observation normaliser: `x̂ = (x − mean) / (sqrt(var) + obs_norm_eps)` (default: `1e-2`,
    /// rsl_rl's `EmpiricalNormalization`).
    pub obs_norm_eps: f32,
    /// Normalised observations are clamped to `±obs_clip` (default: `10.0`).
    pub obs_clip: f32,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            preset: "small".into(),
            d_model: 64,
            n_heads: 4,
            d_ff: 128,
            enc_layers: 2,
            dec_layers: 2,
            chunk_len: 4,
            obs_dim: OBS_DIM,
            act_dim: ACT_DIM,
            head_hidden: 64,
            log_std_min: -3.0,
            log_std_max: 1.0,
            init_log_std: 0.0,
            init_std: 0.02,
            ln_eps: 1e-5,
            obs_norm_eps: 1e-2,
            obs_clip: 10.0,
        }
    }
}

/// A model configuration that cannot be built. Every variant names the field and its value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// No preset of that name.
    #[error("model config error: unknown preset {0:?} (expected \"small\" or \"base\")")]
    UnknownPreset(String),
    /// A field has a value the model cannot use.
    #[error("model config error: {field} = {value}: {expected}")]
    Invalid {
        /// Field name as in the TOML table.
        field: &'static str,
        /// The value found.
        value: String,
        /// What would be accepted.
        expected: String,
    },
}

impl ModelConfig {
    /// A named preset: `"small"` (d 64, 4 heads, ff 128, 2+2 layers; the CPU default) or
    /// `"base"` (d 128, 4 heads, ff 256, 2+2 layers), with chunk length `k`.
    pub fn preset(name: &str, chunk_len: usize) -> Result<Self, ConfigError> {
        let mut cfg = match name {
            "small" => Self::default(),
            "base" => Self { preset: "base".into(), d_model: 128, d_ff: 256, head_hidden: 128, ..Self::default() },
            other => return Err(ConfigError::UnknownPreset(other.into())),
        };
        cfg.chunk_len = chunk_len;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Head width `d_model / n_heads`.
    pub fn head_dim(&self) -> usize {
        self.d_model / self.n_heads
    }

    /// Checks every field; the model constructors call this.
    pub fn validate(&self) -> Result<(), ConfigError> {
        fn bad(field: &'static str, value: impl ToString, expected: impl Into<String>) -> ConfigError {
            ConfigError::Invalid { field, value: value.to_string(), expected: expected.into() }
        }
        for (field, v) in [
            ("d_model", self.d_model),
            ("n_heads", self.n_heads),
            ("d_ff", self.d_ff),
            ("enc_layers", self.enc_layers),
            ("dec_layers", self.dec_layers),
            ("head_hidden", self.head_hidden),
        ] {
            if v == 0 {
                return Err(bad(field, v, "expected a positive integer"));
            }
            let max = if field.ends_with("_layers") { MAX_LAYERS } else { MAX_WIDTH };
            if v > max {
                return Err(bad(field, v, format!("expected at most {max}")));
            }
        }
        if !self.d_model.is_multiple_of(self.n_heads) {
            return Err(bad("n_heads", self.n_heads, format!("must divide d_model = {}", self.d_model)));
        }
        if !(1..=MAX_CHUNK_LEN).contains(&self.chunk_len) {
            return Err(bad("chunk_len", self.chunk_len, format!("expected 1..={MAX_CHUNK_LEN}")));
        }
        if self.obs_dim != OBS_DIM {
            return Err(bad("obs_dim", self.obs_dim, format!("the observation layout has {OBS_DIM} floats")));
        }
        if self.act_dim != ACT_DIM {
            return Err(bad("act_dim", self.act_dim, format!("the action layout has {ACT_DIM} floats")));
        }
        if !(self.log_std_min.is_finite() && self.log_std_max.is_finite() && self.log_std_min < self.log_std_max) {
            return Err(bad(
                "log_std_max",
                self.log_std_max,
                format!("expected finite bounds with log_std_min ({}) < log_std_max", self.log_std_min),
            ));
        }
        if !(self.init_log_std > self.log_std_min && self.init_log_std < self.log_std_max) {
            return Err(bad(
                "init_log_std",
                self.init_log_std,
                format!("expected strictly inside ({}, {})", self.log_std_min, self.log_std_max),
            ));
        }
        for (field, v) in
            [("init_std", self.init_std), ("ln_eps", self.ln_eps), ("obs_norm_eps", self.obs_norm_eps), ("obs_clip", self.obs_clip)]
        {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(field, v, "expected a finite positive number"));
            }
        }
        Ok(())
    }

    /// The architecture fields (everything but `preset`) as a JSON object with sorted keys.
    fn arch_json(&self) -> serde_json::Map<String, serde_json::Value> {
        let serde_json::Value::Object(mut m) = serde_json::to_value(self).expect("ModelConfig serialises") else {
            unreachable!("a struct serialises to a JSON object")
        };
        m.remove("preset");
        m
    }

    /// The same architecture with every σ multiplied by `f > 0`: the log σ bounds (and the
    /// initial log σ) shift by ln f. The head maps its raw output into the bounds, so the
    /// shift scales σ exactly for every input, the floor included, and leaves μ, V and Q as
    /// they are (`ppo.init_std_scale` applies it to a pretrained policy).
    pub fn with_std_scale(&self, f: f32) -> ModelConfig {
        let d = f.ln();
        ModelConfig {
            log_std_min: self.log_std_min + d,
            log_std_max: self.log_std_max + d,
            init_log_std: self.init_log_std + d,
            ..self.clone()
        }
    }

    /// Stable 64-bit hash (FNV-1a) of the architecture: equal exactly when
    /// [`first_difference`](Self::first_difference) is `None`. Weights samples carry it so the
    /// actor can refuse a slab laid out for another model.
    pub fn fingerprint(&self) -> u64 {
        let canonical = serde_json::Value::Object(self.arch_json()).to_string();
        fnv1a(canonical.as_bytes())
    }

    /// The first architecture field in which `other` differs from `self`,
    /// as `(field, self's value, other's value)`; `None` when the two are compatible.
    pub fn first_difference(&self, other: &ModelConfig) -> Option<(String, String, String)> {
        let (a, b) = (self.arch_json(), other.arch_json());
        a.iter().find_map(|(k, va)| {
            let vb = b.get(k).cloned().unwrap_or(serde_json::Value::Null);
            (*va != vb).then(|| (k.clone(), va.to_string(), vb.to_string()))
        })
    }
}

/// FNV-1a, 64 bit: stable across builds and processes (std's hasher is not).
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The doc comments state these defaults; this pins them.
    #[test]
    fn documented_defaults() {
        let c = ModelConfig::default();
        assert_eq!(
            (c.preset.as_str(), c.d_model, c.n_heads, c.d_ff, c.enc_layers, c.dec_layers, c.chunk_len),
            ("small", 64, 4, 128, 2, 2, 4)
        );
        assert_eq!((c.obs_dim, c.act_dim, c.head_hidden), (36, 8, 64));
        assert_eq!((c.log_std_min, c.log_std_max, c.init_log_std), (-3.0, 1.0, 0.0));
        assert_eq!((c.init_std, c.ln_eps, c.obs_norm_eps, c.obs_clip), (0.02, 1e-5, 1e-2, 10.0));
        c.validate().unwrap();
        let b = ModelConfig::preset("base", 8).unwrap();
        assert_eq!((b.d_model, b.d_ff, b.n_heads, b.head_hidden, b.chunk_len), (128, 256, 4, 128, 8));
    }

    #[test]
    fn invalid_configs_name_the_field() {
        let e = ModelConfig { n_heads: 5, ..Default::default() }.validate().unwrap_err();
        assert!(e.to_string().contains("n_heads = 5"), "{e}");
        let e = ModelConfig::preset("small", 0).unwrap_err();
        assert!(e.to_string().contains("chunk_len = 0"), "{e}");
        assert!(matches!(ModelConfig::preset("huge", 4), Err(ConfigError::UnknownPreset(_))));
        let e = ModelConfig { init_log_std: 2.0, ..Default::default() }.validate().unwrap_err();
        assert!(e.to_string().contains("init_log_std"), "{e}");
    }

    #[test]
    fn toml_table_with_unknown_key_is_refused() {
        let ok: ModelConfig = toml::from_str("d_model = 128\nd_ff = 256").unwrap();
        assert_eq!((ok.d_model, ok.n_heads), (128, 4));
        let err = toml::from_str::<ModelConfig>("d_modle = 128").unwrap_err();
        assert!(err.to_string().contains("d_modle"), "{err}");
    }

    #[test]
    fn fingerprint_ignores_the_label_only() {
        let a = ModelConfig::default();
        let b = ModelConfig { preset: "custom".into(), ..a.clone() };
        assert_eq!(a.fingerprint(), b.fingerprint());
        assert_eq!(a.first_difference(&b), None);
        let c = ModelConfig { chunk_len: 8, ..a.clone() };
        assert_ne!(a.fingerprint(), c.fingerprint());
        assert_eq!(a.first_difference(&c), Some(("chunk_len".into(), "4".into(), "8".into())));
    }
}
