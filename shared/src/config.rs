//! The run configuration: one serde tree, one TOML file per run.
//!
//! A run's config is resolved once, by `liftrl train`, from (in order) the defaults below, a
//! named preset (an embedded TOML file under `shared/configs/`), an optional user TOML file and
//! `--set table.key=value` overrides, validated, and written to `runs/<name>/config.toml`. Every
//! process of the run reads that file; nothing else decides a setting.
//!
//! ```
//! use shared::config::RunConfig;
//! let cfg = RunConfig::resolve("default", None, &["ppo.gamma=0.99".into()]).unwrap();
//! assert_eq!(cfg.ppo.gamma, 0.99);
//! assert_eq!(cfg.ppo.clip, RunConfig::default().ppo.clip);
//! ```
//!
//! Every table is `#[serde(default, deny_unknown_fields)]`: a missing key takes its default, an
//! unknown key is an error that names it.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::env_config::EnvConfig;
use crate::nn::ModelConfig;

/// The whole configuration of a run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Seeds, lengths, checkpointing.
    pub run: RunSection,
    /// Processes and transport.
    pub pipeline: PipelineConfig,
    /// PPO hyper-parameters.
    pub ppo: PpoConfig,
    /// The task.
    pub env: EnvConfig,
    /// The transformer actor-critic.
    pub model: ModelConfig,
}

/// Seeds, lengths and checkpointing.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunSection {
    /// Master seed (default: `0`). Env, model and sampling seeds derive from it.
    pub seed: u64,
    /// PPO iterations to run (default: `1500`, rsl_rl's lift `max_iterations`).
    pub iterations: u64,
    /// Write a checkpoint every this many iterations (default: `50`); a final one is always
    /// written when the run stops.
    pub checkpoint_every: u64,
    /// Record one evaluation episode (MCAP + PNG filmstrip) every this many iterations
    /// (default: `0` = never).
    pub record_every: u64,
}

impl Default for RunSection {
    fn default() -> Self {
        Self { seed: 0, iterations: 1500, checkpoint_every: 50, record_every: 0 }
    }
}

/// Processes and transport.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineConfig {
    /// Simworker processes (default: the machine's cores, at most 8: while the actor answers
    /// one worker the others keep stepping). The resolved value is written to the run's
    /// `config.toml`, so a resumed run keeps it.
    pub workers: usize,
    /// Envs per simworker (default: `128`).
    pub envs_per_worker: usize,
    /// Rayon threads per simworker (default: `1`).
    pub threads_per_worker: usize,
    /// Threads of the actor's inference (default: `1`).
    pub actor_threads: usize,
    /// Threads of the learner's PPO update (default: the machine's cores, at most 8). The update
    /// is the longest stage; while it runs the workers finish the next segment and leave their
    /// cores idle, which a second learner thread fills. On 2 cores the default config ran at
    /// 10.6k env-steps/s with 2 threads against 8.8k with 1 (86 % and 68 % of the CPU bound,
    /// `perf/of_bound`); the result is deterministic for a given thread count.
    pub learner_threads: usize,
    /// Bound on the policy lag, in policy versions (default: `1`: workers collect the next
    /// segment with the previous policy while the learner trains, as in Sample Factory). Data
    /// older than this is dropped and counted.
    pub max_policy_lag: u64,
    /// Strict on-policy: workers wait for the new policy after every segment (default:
    /// `false`). Same as `max_policy_lag = 0`.
    pub sync: bool,
    /// Seconds without data from a worker after which the learner trains without it
    /// (default: `30`).
    pub worker_timeout_s: f32,
    /// Start each worker's first episodes at random steps, so that envs do not all time out
    /// at once (default: `true`, as Isaac Lab's rsl_rl training script's
    /// `init_at_random_ep_len`).
    pub spread_episode_ends: bool,
    /// How many of the `workers` slots run on other hosts (default: `0`): the last
    /// `remote_workers` slots are stepped by `liftrl workers --connect` on another machine, whose
    /// samples reach this host's actor and learner through `liftrl bridge` (zenoh over TCP). The
    /// launcher starts the bridge instead of those simworkers.
    pub remote_workers: usize,
    /// The zenoh endpoint the bridge listens on for the other hosts (default:
    /// `"tcp/0.0.0.0:7447"`, zenoh's port, every interface). Only TCP is supported.
    pub remote_listen: String,
}

/// `tcp/HOST:PORT` with a port number: the only zenoh endpoint liftrl's bridge uses.
pub fn is_tcp_endpoint(e: &str) -> bool {
    e.strip_prefix("tcp/").and_then(|hp| hp.rsplit_once(':')).is_some_and(|(h, port)| !h.is_empty() && port.parse::<u16>().is_ok())
}

/// The machine's cores (2 if unknown), at most 8: the default for process and thread counts.
fn default_parallelism() -> usize {
    std::thread::available_parallelism().map_or(2, |n| n.get()).clamp(1, 8)
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            workers: default_parallelism(),
            envs_per_worker: 128,
            threads_per_worker: 1,
            actor_threads: 1,
            learner_threads: default_parallelism(),
            max_policy_lag: 1,
            sync: false,
            worker_timeout_s: 30.0,
            spread_episode_ends: true,
            remote_workers: 0,
            remote_listen: "tcp/0.0.0.0:7447".into(),
        }
    }
}

impl PipelineConfig {
    /// The lag bound in force (`0` under `sync`).
    pub fn lag_bound(&self) -> u64 {
        if self.sync {
            0
        } else {
            self.max_policy_lag
        }
    }
}

/// How the learning rate follows the KL divergence between old and new policy.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LrSchedule {
    /// Constant learning rates.
    Fixed,
    /// rsl_rl's rule: after each minibatch, if KL > 2·desired_kl divide both rates by 1.5, if
    /// KL < desired_kl/2 multiply them by 1.5 (the actor rate clamped to [`PpoConfig::min_lr`],
    /// 1e-2]; the critic rate keeps its ratio to it unless `kl_scales_critic = false`).
    Adaptive,
}

/// Which part of the model PPO trains (parameter-efficient fine-tuning, seed 2).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Trainable {
    /// Every tensor.
    All,
    /// The last decoder block, the decoder's final LayerNorm and the heads (μ/σ, V, Q); the
    /// backward pass stops at that block.
    LastBlock,
    /// The heads and the decoder's final LayerNorm only; the backward pass stops there.
    Heads,
}

/// PPO hyper-parameters. Defaults are rsl_rl's Franka lift settings (DESIGN §6).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// Discount per control step (default: `0.98`); a chunk of n steps is discounted by γⁿ.
    pub gamma: f32,
    /// GAE λ (default: `0.95`), applied per chunk step.
    pub lam: f32,
    /// Surrogate clip ε (default: `0.2`).
    pub clip: f32,
    /// Entropy bonus coefficient (default: `0.006`, rsl_rl's), on the policy's entropy per
    /// control step: the chunk's entropy divided by k.
    pub entropy_coef: f32,
    /// Value loss coefficient (default: `1.0`).
    pub value_coef: f32,
    /// Clip the value loss around the old values (default: `true`).
    pub clipped_value_loss: bool,
    /// Epochs over each iteration's data (default: `5`).
    pub epochs: usize,
    /// Minibatches per epoch (default: `4`).
    pub minibatches: usize,
    /// Learning rate of the policy path (default: `1e-4`).
    pub actor_lr: f32,
    /// Learning rate of the value/Q heads (default: `1e-4`; seed 1 uses `2e-3` with
    /// `actor_lr = 4e-5`, see the `seed1` preset).
    pub critic_lr: f32,
    /// Learning-rate schedule (default: `adaptive`).
    pub schedule: LrSchedule,
    /// Target KL of the adaptive schedule per control step (default: `0.01`, rsl_rl's). The
    /// KL of a chunk of k autoregressive actions is the sum of its steps' KLs, so the chunk
    /// target is `desired_kl · k`; the clip range applies to the chunk ratio as DESIGN §6 says.
    pub desired_kl: f32,
    /// Lowest actor rate the adaptive schedule may set (default: `1e-5`, rsl_rl's). A
    /// pretrained policy is sharp (σ near its floor): a step of 1e-5 already moves its chunk KL
    /// 5–50× past the target, so seed 1's preset lets the rule go down to `1e-7`.
    pub min_lr: f32,
    /// Whether the adaptive factor also scales the critic rate (default: `true`, as rsl_rl's
    /// single optimiser does). The KL measures the policy only; seed 1's preset keeps its
    /// critic rate (2e-3) fixed while the actor rate adapts.
    pub kl_scales_critic: bool,
    /// After `train --init`, keep the pretrained checkpoint's observation normaliser instead of
    /// updating it from online data (default: `true`). The statistics are part of the
    /// pretrained policy; letting them drift from the demonstrations' shifts its inputs, and
    /// fine-tuning an ArCHer policy lost its success faster (learner/src/ppo.rs).
    pub keep_pretrained_obs_norm: bool,
    /// Gradient-norm clip (default: `1.0`).
    pub max_grad_norm: f32,
    /// Control steps per env per iteration (default: `24`, rsl_rl's); the segment has
    /// `steps_per_env / k` chunk steps. rsl_rl runs it with 4,096 envs (98,304 samples per
    /// update); at our 256 envs, 24 gives 6,144 env steps (1,536 chunks) per update, and PPO
    /// fine-tuning an ArCHer policy on updates that small *unlearned* it (success 50 % → 22 % in
    /// 1.6 M env steps); with 96 (24,576 env steps per update) the same start improved, so the
    /// `seed1` preset uses 96 (docs/results/ppo.md). From scratch, 4× larger updates mean 4×
    /// fewer of them per env step; the one from-scratch run at 96 (seed 1's rates) raised the
    /// cube in 47 % of its episodes at 6 M env steps, the earlier default run at 24 in 71 % —
    /// with other rates and reward scale, so not a measurement of the batch alone. The
    /// default stays rsl_rl's until a run says otherwise.
    pub steps_per_env: usize,
    /// Iterations at the start during which only the value heads learn (default: `0`; seed 1
    /// uses `100` after offline pretraining).
    pub freeze_actor_iters: u64,
    /// Iterations after the freeze over which the actor rate ramps linearly from 0 to
    /// `actor_lr` (default: `0`).
    pub lr_ramp_iters: u64,
    /// Recompute log π_old of the stored chunks with the learner's weights at the start of each
    /// update, instead of using the behaviour policy's (default: `false`). With asynchronous
    /// collection the behaviour policy is up to `max_policy_lag` versions old, so its ratio,
    /// clip fraction and approx KL also count the previous updates' change; recomputed, they
    /// measure this update's alone (decoupled PPO's proximal policy; costs one forward pass over
    /// the batch). The advantages are not reweighted.
    pub recompute_logp_old: bool,
    /// With `train --init`, multiply the pretrained policy's σ by this factor (default: `1.0`;
    /// no effect without `--init`). The model's log σ bounds shift by ln f, which scales σ
    /// exactly for every input and moves the floor with it; μ, V and Q are unchanged. An
    /// ArCHer policy learns the demonstrations' own noise (σ ≈ 0.05, at the default floor):
    /// evaluated with σ × 0.25 the same checkpoint succeeds in 74 % of episodes instead of
    /// 50 % (84 % with the mean action), and PPO can lower σ below the old floor; the `seed1`
    /// preset uses 0.25 (docs/results/ppo.md, "The σ floor").
    pub init_std_scale: f32,
    /// What PPO trains (default: `all`): `last_block` or `heads` freeze the rest and stop the
    /// backward pass there (seed 2's parameter-efficient fine-tuning).
    pub trainable: Trainable,
    /// β of the pull towards the pretrained policy (default: `0.0`, off; needs `train --init`):
    /// the loss gains `β · mean over the minibatch of KL(π_θ ‖ π_pretrained)` on the chunk —
    /// the sum over its k actions of the per-action Gaussian KL, both policies teacher-forced on
    /// the stored chunk — with the frozen pretrained policy evaluated once per sample at the
    /// start of each update.
    pub kl_prior_coef: f32,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            gamma: 0.98,
            lam: 0.95,
            clip: 0.2,
            entropy_coef: 0.006,
            value_coef: 1.0,
            clipped_value_loss: true,
            epochs: 5,
            minibatches: 4,
            actor_lr: 1e-4,
            critic_lr: 1e-4,
            schedule: LrSchedule::Adaptive,
            desired_kl: 0.01,
            min_lr: 1e-5,
            kl_scales_critic: true,
            keep_pretrained_obs_norm: true,
            max_grad_norm: 1.0,
            steps_per_env: 24,
            freeze_actor_iters: 0,
            lr_ramp_iters: 0,
            recompute_logp_old: false,
            init_std_scale: 1.0,
            trainable: Trainable::All,
            kl_prior_coef: 0.0,
        }
    }
}

/// A config that cannot be used, with the place and the reason.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The TOML did not parse or did not fit the tree.
    #[error("config error in {source_name}: {message}")]
    Parse {
        /// File path or preset name.
        source_name: String,
        /// The parser's message (names the key).
        message: String,
    },
    /// A `--set` override is malformed.
    #[error("config error in --set {item:?}: {message}")]
    Override {
        /// The override as given.
        item: String,
        /// What is wrong.
        message: String,
    },
    /// No such preset.
    #[error("config error: unknown preset {name:?} (known: {known})")]
    UnknownPreset {
        /// The name given.
        name: String,
        /// The known names.
        known: String,
    },
    /// A value is out of range.
    #[error("config error: {field} = {value}: {expected}")]
    Invalid {
        /// Dotted field name.
        field: String,
        /// The value found.
        value: String,
        /// What was expected.
        expected: String,
    },
    /// The file could not be read or written.
    #[error("config error: {path}: {message}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        message: String,
    },
}

/// The embedded presets: name, one-line description, TOML overrides of the defaults.
pub const PRESETS: &[(&str, &str, &str)] = &[
    ("default", "rsl_rl's Franka lift PPO settings (DESIGN §6)", ""),
    ("seed1", "seed 1's online rates: actor 4e-5, critic 2e-3, actor frozen 100 iterations", include_str!("../configs/seed1.toml")),
    ("reach", "reach-only reward (a quick learning check)", include_str!("../configs/reach.toml")),
];

impl RunConfig {
    /// Defaults ← preset ← user file ← `--set` overrides, then [`validate`](Self::validate).
    ///
    /// `model.preset = "base"` (from any layer) starts the model table from that preset's
    /// architecture; other `model.*` keys given explicitly still override it.
    pub fn resolve(preset: &str, file: Option<&Path>, overrides: &[String]) -> Result<Self, ConfigError> {
        let (_, _, preset_toml) = PRESETS.iter().find(|p| p.0 == preset).ok_or_else(|| ConfigError::UnknownPreset {
            name: preset.to_string(),
            known: PRESETS.iter().map(|p| p.0).collect::<Vec<_>>().join(", "),
        })?;
        let mut overlay = parse_table(preset_toml, &format!("preset {preset:?}"))?;
        if let Some(path) = file {
            let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Io { path: path.to_path_buf(), message: e.to_string() })?;
            let name = path.display().to_string();
            let layer = parse_table(&text, &name)?;
            // Check the file on its own first, so that an unknown key is reported against it.
            Self::build(RunConfig::default(), layer.clone(), &[], &name)?;
            merge(&mut overlay, layer);
        }
        Self::build(RunConfig::default(), overlay, overrides, "the merged config")
    }

    /// Reads a resolved config (a run's `config.toml`).
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        Self::load_with_overrides(path, &[])
    }

    /// Reads a resolved config and applies `--set` overrides (for `--resume`).
    pub fn load_with_overrides(path: &Path, overrides: &[String]) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Io { path: path.to_path_buf(), message: e.to_string() })?;
        let overlay = parse_table(&text, &path.display().to_string())?;
        Self::build(RunConfig::default(), overlay, overrides, &path.display().to_string())
    }

    fn build(defaults: RunConfig, mut overlay: toml::Table, overrides: &[String], source_name: &str) -> Result<Self, ConfigError> {
        let mut base = toml::Table::try_from(defaults).expect("the default config serialises");
        for item in overrides {
            apply_override(&base, &mut overlay, item)?;
        }
        // A model preset other than the default replaces the default architecture first.
        let model = overlay.get("model").and_then(|m| m.as_table());
        if let Some(name) = model.and_then(|m| m.get("preset")).and_then(|v| v.as_str()) {
            let k = model.and_then(|m| m.get("chunk_len")).and_then(|v| v.as_integer()).unwrap_or(4);
            let k = usize::try_from(k).map_err(|_| ConfigError::Invalid {
                field: "model.chunk_len".into(),
                value: k.to_string(),
                expected: "a positive integer".into(),
            })?;
            let preset = ModelConfig::preset(name, k).map_err(|e| ConfigError::Invalid {
                field: "model.preset".into(),
                value: name.into(),
                expected: e.to_string(),
            })?;
            base.insert("model".into(), toml::Value::try_from(preset).expect("a model config serialises"));
        }
        check_types(&base, &mut overlay, "")?;
        merge(&mut base, overlay);
        let cfg: RunConfig = base
            .try_into()
            .map_err(|e: toml::de::Error| ConfigError::Parse { source_name: source_name.into(), message: e.message().to_string() })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Writes the config atomically (temp file + rename).
    pub fn save(&self, path: &Path) -> Result<(), ConfigError> {
        let text = toml::to_string_pretty(self).expect("a config serialises");
        crate::fsutil::write_atomic(path, text.as_bytes()).map_err(|e| ConfigError::Io { path: path.to_path_buf(), message: e.to_string() })
    }

    /// Checks ranges across the tree.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let invalid =
            |field: &str, value: String, expected: &str| ConfigError::Invalid { field: field.into(), value, expected: expected.into() };
        // One error shape for the three config modules: the field named by its table.
        self.env.validate().map_err(|e| ConfigError::Invalid {
            field: format!("env.{}", e.field),
            value: e.value.clone(),
            expected: e.expected.into(),
        })?;
        self.model.validate().map_err(|e| match e {
            crate::nn::ConfigError::Invalid { field, value, expected } => {
                ConfigError::Invalid { field: format!("model.{field}"), value, expected }
            }
            crate::nn::ConfigError::UnknownPreset(name) => {
                ConfigError::Invalid { field: "model.preset".into(), value: name, expected: "\"small\" or \"base\"".into() }
            }
        })?;
        let p = &self.pipeline;
        if p.workers == 0 || p.workers > 64 {
            return Err(invalid("pipeline.workers", p.workers.to_string(), "expected 1..=64"));
        }
        if p.envs_per_worker == 0 || p.envs_per_worker > 65536 {
            return Err(invalid("pipeline.envs_per_worker", p.envs_per_worker.to_string(), "expected 1..=65536"));
        }
        if p.remote_workers > p.workers {
            return Err(invalid(
                "pipeline.remote_workers",
                p.remote_workers.to_string(),
                &format!("expected at most pipeline.workers = {}", p.workers),
            ));
        }
        if p.remote_workers > 0 && !is_tcp_endpoint(&p.remote_listen) {
            return Err(invalid("pipeline.remote_listen", format!("{:?}", p.remote_listen), "expected a TCP endpoint tcp/HOST:PORT"));
        }
        for (f, v) in [
            ("pipeline.threads_per_worker", p.threads_per_worker),
            ("pipeline.actor_threads", p.actor_threads),
            ("pipeline.learner_threads", p.learner_threads),
        ] {
            if v == 0 {
                return Err(invalid(f, v.to_string(), "expected at least 1"));
            }
        }
        let o = &self.ppo;
        let k = self.model.chunk_len;
        if o.steps_per_env == 0 || !o.steps_per_env.is_multiple_of(k) {
            return Err(invalid(
                "ppo.steps_per_env",
                o.steps_per_env.to_string(),
                &format!("expected a positive multiple of model.chunk_len = {k}"),
            ));
        }
        if o.minibatches == 0 || o.epochs == 0 {
            return Err(invalid("ppo.minibatches/epochs", format!("{}/{}", o.minibatches, o.epochs), "expected at least 1 each"));
        }
        for (f, v) in [("ppo.gamma", o.gamma), ("ppo.lam", o.lam)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(invalid(f, v.to_string(), "expected 0..=1"));
            }
        }
        for (f, v) in [
            ("ppo.actor_lr", o.actor_lr),
            ("ppo.critic_lr", o.critic_lr),
            ("ppo.clip", o.clip),
            ("ppo.max_grad_norm", o.max_grad_norm),
            ("ppo.min_lr", o.min_lr),
            ("ppo.init_std_scale", o.init_std_scale),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(f, v.to_string(), "expected a positive number"));
            }
        }
        if !(o.kl_prior_coef.is_finite() && o.kl_prior_coef >= 0.0) {
            return Err(invalid("ppo.kl_prior_coef", o.kl_prior_coef.to_string(), "expected a number >= 0"));
        }
        Ok(())
    }

    /// Chunk steps per rollout segment.
    pub fn segment_len(&self) -> usize {
        self.ppo.steps_per_env / self.model.chunk_len
    }

    /// The transport limits every process of this run derives its services from.
    pub fn transport_limits(&self) -> crate::ipc::TransportLimits {
        crate::ipc::TransportLimits {
            workers: self.pipeline.workers,
            segment_len: self.segment_len(),
            max_policy_lag: self.pipeline.lag_bound() as usize,
        }
    }
}

fn parse_table(text: &str, source_name: &str) -> Result<toml::Table, ConfigError> {
    text.parse::<toml::Table>().map_err(|e| ConfigError::Parse { source_name: source_name.to_string(), message: e.message().to_string() })
}

/// Overlays `top` onto `base`, table by table.
fn merge(base: &mut toml::Table, top: toml::Table) {
    for (k, v) in top {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(t)) => merge(b, t),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Checks every value of `overlay` against the type of the default at the same key, so that a
/// wrong type names its key (`ppo.clip = "abc"`: expected a number) instead of serde's bare
/// "expected f32". An integer where a float is expected is taken as that float. Keys the
/// defaults do not have are left to serde (`deny_unknown_fields` names them).
fn check_types(defaults: &toml::Table, overlay: &mut toml::Table, prefix: &str) -> Result<(), ConfigError> {
    use toml::Value;
    for (key, value) in overlay.iter_mut() {
        let Some(default) = defaults.get(key) else { continue };
        let field = format!("{prefix}{key}");
        match (default, &mut *value) {
            (Value::Table(d), Value::Table(o)) => check_types(d, o, &format!("{field}."))?,
            (Value::Float(_), Value::Integer(i)) => *value = Value::Float(*i as f64),
            (d, v) if d.type_str() == v.type_str() => {}
            (d, v) => {
                let expected = match d {
                    Value::Float(_) => "a number".to_string(),
                    Value::Integer(_) => "an integer".to_string(),
                    Value::Boolean(_) => "true or false".to_string(),
                    Value::String(s) => format!("a string (like {s:?})"),
                    Value::Array(_) => "an array".to_string(),
                    Value::Table(_) => "a table".to_string(),
                    Value::Datetime(_) => "a date".to_string(),
                };
                return Err(ConfigError::Invalid { field, value: v.to_string(), expected: format!("expected {expected}") });
            }
        }
    }
    Ok(())
}

/// Applies `a.b.c=value` to `overlay`; the key must exist in `base` (the full default tree),
/// so a typo is an error. The value is parsed as TOML (`0.99`, `true`, `"text"`, `[1, 2]`),
/// falling back to a bare string.
fn apply_override(base: &toml::Table, overlay: &mut toml::Table, item: &str) -> Result<(), ConfigError> {
    let err = |m: &str| ConfigError::Override { item: item.to_string(), message: m.to_string() };
    let (path, raw) = item.split_once('=').ok_or_else(|| err("expected key=value, e.g. ppo.gamma=0.99"))?;
    let keys: Vec<&str> = path.trim().split('.').collect();
    let value = format!("v = {}", raw.trim())
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.trim().to_string()));
    let (last, parents) = keys.split_last().ok_or_else(|| err("empty key"))?;
    let mut known = base;
    let mut table = overlay;
    for (i, k) in parents.iter().enumerate() {
        known = match known.get(*k) {
            Some(toml::Value::Table(t)) => t,
            _ => return Err(err(&format!("no table `{}` in the config", keys[..=i].join(".")))),
        };
        table = table
            .entry(k.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .ok_or_else(|| err(&format!("`{}` is not a table", keys[..=i].join("."))))?;
    }
    if !known.contains_key(*last) {
        return Err(err(&format!("no key `{path}` in the config")));
    }
    table.insert(last.to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_rsl_rl_lift() {
        let c = RunConfig::default();
        assert_eq!((c.ppo.gamma, c.ppo.lam, c.ppo.clip, c.ppo.entropy_coef), (0.98, 0.95, 0.2, 0.006));
        assert_eq!((c.ppo.epochs, c.ppo.minibatches, c.ppo.steps_per_env), (5, 4, 24));
        assert_eq!((c.ppo.actor_lr, c.ppo.desired_kl, c.ppo.max_grad_norm), (1e-4, 0.01, 1.0));
        assert_eq!(c.ppo.schedule, LrSchedule::Adaptive);
        assert_eq!(c.pipeline.max_policy_lag, 1);
        c.validate().unwrap();
    }

    #[test]
    fn every_preset_resolves_and_round_trips_through_toml() {
        for (name, _, _) in PRESETS {
            let c = RunConfig::resolve(name, None, &[]).unwrap();
            let back: RunConfig = toml::from_str(&toml::to_string_pretty(&c).unwrap()).unwrap();
            assert_eq!(back, c, "preset {name}");
        }
        let s = RunConfig::resolve("seed1", None, &[]).unwrap();
        assert_eq!((s.ppo.actor_lr, s.ppo.critic_lr, s.ppo.freeze_actor_iters, s.ppo.lr_ramp_iters), (4e-5, 2e-3, 25, 25));
        assert_eq!((s.ppo.init_std_scale, RunConfig::default().ppo.init_std_scale), (0.25, 1.0));
        assert_eq!(s.ppo.steps_per_env, 96);
        // The reach check keeps raw rewards (tests/learning.rs).
        let r = RunConfig::resolve("reach", None, &[]).unwrap();
        assert_eq!((r.env.reward.scale, r.ppo.steps_per_env), (1.0, 24));
    }

    #[test]
    fn a_model_preset_sets_the_architecture_and_explicit_keys_still_win() {
        let c = RunConfig::resolve("default", None, &["model.preset=base".into(), "model.chunk_len=8".into()]).unwrap();
        assert_eq!((c.model.d_model, c.model.d_ff, c.model.chunk_len), (128, 256, 8));
        let c = RunConfig::resolve("default", None, &["model.preset=base".into(), "model.d_ff=64".into()]).unwrap();
        assert_eq!((c.model.d_model, c.model.d_ff), (128, 64));
    }

    #[test]
    fn bad_input_names_the_key() {
        let e = RunConfig::resolve("default", None, &["ppo.gama=0.9".into()]).unwrap_err().to_string();
        assert!(e.contains("ppo.gama"), "{e}");
        let e = RunConfig::resolve("default", None, &["ppo.gamma=1.5".into()]).unwrap_err().to_string();
        assert!(e.contains("ppo.gamma") && e.contains("0..=1"), "{e}");
        let e = RunConfig::resolve("default", None, &["ppo.clip=abc".into()]).unwrap_err().to_string();
        assert!(e.contains("ppo.clip") && e.contains("abc") && e.contains("a number"), "{e}");
        let e = RunConfig::resolve("default", None, &["pipeline.workers=1.5".into()]).unwrap_err().to_string();
        assert!(e.contains("pipeline.workers") && e.contains("an integer"), "{e}");
        let e = RunConfig::resolve("default", None, &["model.n_heads=5".into()]).unwrap_err().to_string();
        assert!(e.contains("model.n_heads") && e.contains("d_model"), "{e}");
        // Sizes are bounded, so nothing computed from them overflows or asks for terabytes.
        let e = RunConfig::resolve("default", None, &["model.d_ff=100000000".into()]).unwrap_err().to_string();
        assert!(e.contains("model.d_ff") && e.contains("at most 65536"), "{e}");
        let e = RunConfig::resolve("default", None, &["env.physics_dt=-1".into()]).unwrap_err().to_string();
        assert!(e.contains("env.physics_dt"), "{e}");
        let c = RunConfig::resolve("default", None, &["ppo.clip=1".into()]).unwrap();
        assert_eq!(c.ppo.clip, 1.0, "an integer where a float is expected is that float");
        let e = RunConfig::resolve("default", None, &["ppo.init_std_scale=0".into()]).unwrap_err().to_string();
        assert!(e.contains("ppo.init_std_scale") && e.contains("positive"), "{e}");
        let e = RunConfig::resolve("nope", None, &[]).unwrap_err().to_string();
        assert!(e.contains("nope") && e.contains("seed1"), "{e}");
        let e = RunConfig::resolve("default", None, &["ppo.steps_per_env=10".into()]).unwrap_err().to_string();
        assert!(e.contains("multiple of model.chunk_len"), "{e}");
        let e = RunConfig::resolve("default", None, &["model.preset=huge".into()]).unwrap_err().to_string();
        assert!(e.contains("model.preset") && e.contains("huge"), "{e}");
        let dir = std::env::temp_dir().join(format!("liftrl-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("typo.toml");
        std::fs::write(&f, "[ppo]\nepochz = 3\n").unwrap();
        let e = RunConfig::resolve("default", Some(&f), &[]).unwrap_err().to_string();
        assert!(e.contains("typo.toml") && e.contains("epochz"), "{e}");
    }
}
