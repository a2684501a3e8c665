//! Checkpoints as safetensors: the model's tensors under their layout names, the observation
//! normaliser, and optionally the training state (AdamW moments and step counts, counters,
//! RNG, extra tensors) in the same file. The top-level README ("Checkpoints") documents the format for
//! readers outside liftrl (PyTorch).
//!
//! | tensor | dtype | shape | content |
//! |---|---|---|---|
//! | every [`super::ParamLayout`] entry | F32 | its PyTorch shape | the parameters |
//! | `obs_norm.mean`, `obs_norm.var` | F32 | `[36]` | normaliser statistics |
//! | `optim.exp_avg`, `optim.exp_avg_sq` | F32 | `[P]` | AdamW moments, slab order |
//! | `optim.step` | I64 | `[tensors]` | AdamW update count per tensor, layout order |
//! | `extra.<name>` | F32 | `[n]` | whatever the trainer adds (e.g. a target network's slab) |
//!
//! Metadata (`__metadata__`, all strings): `format` = `pt`, `liftrl.format_version` =
//! [`FORMAT_VERSION`], `liftrl.kind` = `actor_critic`, `liftrl.model_config` (the
//! [`ModelConfig`] as JSON), `liftrl.obs_norm` (`{"count": f64, "frozen": bool}`), and, with
//! training state, `liftrl.train_state` (JSON: optimiser config, per-group learning rates,
//! frozen tensor names, counters, RNG state).
//!
//! Saving is atomic (temp file in the same folder, fsync, rename). Loading validates
//! everything — format version, config (and, if given, that it matches the expected one),
//! every tensor's presence, dtype and shape, finiteness, no unknown tensors — into fresh
//! values, and only returns them when all of it passed: nothing is ever half-loaded.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};

use super::config::ModelConfig;
use super::model::ActorCritic;
use super::optim::{AdamW, AdamWConfig};
use super::params::{ParamGroup, ParamLayout};
use crate::layout::OBS_DIM;

/// Version of the layout described above; bumped on any incompatible change.
pub const FORMAT_VERSION: u32 = 1;

const KEY_FORMAT: &str = "liftrl.format_version";
const KEY_KIND: &str = "liftrl.kind";
const KEY_CONFIG: &str = "liftrl.model_config";
const KEY_OBS_NORM: &str = "liftrl.obs_norm";
const KEY_TRAIN: &str = "liftrl.train_state";
const KEY_PROVENANCE: &str = "liftrl.provenance";
const KIND: &str = "actor_critic";

/// Training state saved next to the model.
#[derive(Clone, Debug, Default)]
pub struct TrainState {
    /// The optimiser, whose layout must be the model's.
    pub optimizer: Option<AdamW>,
    /// Named counters (iterations, env steps, policy version, …).
    pub counters: BTreeMap<String, u64>,
    /// The trainer's random generator.
    pub rng: Option<rand_pcg::Pcg64>,
    /// Extra 1-D tensors, saved as `extra.<name>`.
    pub extra: BTreeMap<String, Vec<f32>>,
    /// Where the checkpoint was made (a JSON object: liftrl version, git commit, dirty tree,
    /// Cargo.lock hash, run, time), saved as the `liftrl.provenance` metadata string.
    pub provenance: Option<String>,
}

/// A loaded checkpoint.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    /// The model, with its normaliser.
    pub model: ActorCritic,
    /// Training state, if the file has one.
    pub train: Option<TrainState>,
}

/// A checkpoint that could not be written or read.
#[derive(Debug)]
pub struct CheckpointError {
    /// The file, when there is one.
    pub path: Option<PathBuf>,
    /// What went wrong.
    pub kind: CheckpointErrorKind,
}

/// What went wrong with a checkpoint.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CheckpointErrorKind {
    /// Reading or writing the file.
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// Not a readable safetensors file (truncated, corrupt, not safetensors).
    #[error("not a valid safetensors file ({bytes} bytes; truncated or corrupt?): {reason}")]
    Corrupt {
        /// File size.
        bytes: usize,
        /// The reader's complaint.
        reason: String,
    },
    /// Missing or malformed liftrl metadata.
    #[error("metadata `{key}`: {reason}")]
    Metadata {
        /// Metadata key.
        key: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// Written by an incompatible liftrl version.
    #[error("format version {found}, this build reads version {supported}; re-export the checkpoint with a matching liftrl")]
    FormatVersion {
        /// The file's version.
        found: String,
        /// This build's.
        supported: u32,
    },
    /// The config in the file is not the one the caller runs.
    #[error("model config differs: `{field}` is {found} in the file but {expected} in the running model")]
    ConfigMismatch {
        /// First differing field.
        field: String,
        /// Running model's value.
        expected: String,
        /// File's value.
        found: String,
    },
    /// A tensor the config needs is absent.
    #[error("tensor `{name}` is missing")]
    MissingTensor {
        /// Tensor name.
        name: String,
    },
    /// A tensor with a name this format does not have.
    #[error("unexpected tensor `{name}` (not part of this model's layout)")]
    UnexpectedTensor {
        /// Tensor name.
        name: String,
    },
    /// Shape mismatch.
    #[error("tensor `{name}` has shape {found:?} in the file, the model expects {expected:?}")]
    Shape {
        /// Tensor name.
        name: String,
        /// Shape the model needs.
        expected: Vec<usize>,
        /// Shape in the file.
        found: Vec<usize>,
    },
    /// Dtype mismatch.
    #[error("tensor `{name}` has dtype {found} in the file, expected {expected}")]
    Dtype {
        /// Tensor name.
        name: String,
        /// Expected dtype.
        expected: String,
        /// Dtype in the file.
        found: String,
    },
    /// NaN or infinity in a tensor.
    #[error("tensor `{name}` has a non-finite value at element {index}")]
    NonFinite {
        /// Tensor name.
        name: String,
        /// Element index.
        index: usize,
    },
    /// Invalid training state.
    #[error("training state: {0}")]
    TrainState(String),
    /// Serialising failed.
    #[error("cannot serialise: {0}")]
    Serialize(String),
}

impl std::fmt::Display for CheckpointError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.path {
            Some(p) => write!(f, "checkpoint {}: {}", p.display(), self.kind),
            None => write!(f, "checkpoint: {}", self.kind),
        }
    }
}

/// The message already contains the cause (the OS error included), so there is no `source`:
/// printed as a chain, it would appear twice.
impl std::error::Error for CheckpointError {}

impl From<CheckpointErrorKind> for CheckpointError {
    fn from(kind: CheckpointErrorKind) -> Self {
        CheckpointError { path: None, kind }
    }
}

impl CheckpointError {
    fn at(mut self, path: &Path) -> Self {
        self.path = Some(path.to_path_buf());
        self
    }
}

type Result<T> = std::result::Result<T, CheckpointError>;

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ObsNormMeta {
    count: f64,
    frozen: bool,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct OptimMeta {
    config: AdamWConfig,
    lr: BTreeMap<ParamGroup, f32>,
    frozen: Vec<String>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TrainMeta {
    optimizer: Option<OptimMeta>,
    counters: BTreeMap<String, u64>,
    rng: Option<rand_pcg::Pcg64>,
    extra: Vec<String>,
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The checkpoint as safetensors bytes.
pub fn encode(model: &ActorCritic, train: Option<&TrainState>) -> Result<Vec<u8>> {
    let ser = |e: serde_json::Error| CheckpointErrorKind::Serialize(e.to_string());
    let mut meta = HashMap::new();
    meta.insert("format".to_string(), "pt".to_string());
    meta.insert(KEY_FORMAT.to_string(), FORMAT_VERSION.to_string());
    meta.insert(KEY_KIND.to_string(), KIND.to_string());
    meta.insert(KEY_CONFIG.to_string(), serde_json::to_string(model.config()).map_err(ser)?);
    let norm = model.obs_norm();
    let nm = ObsNormMeta { count: norm.count(), frozen: norm.is_frozen() };
    meta.insert(KEY_OBS_NORM.to_string(), serde_json::to_string(&nm).map_err(ser)?);

    // (name, dtype, shape, bytes)
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    let p = model.params();
    for e in model.layout().entries() {
        tensors.push((e.name.clone(), Dtype::F32, e.shape.clone(), f32_bytes(&p[e.range()])));
    }
    tensors.push(("obs_norm.mean".into(), Dtype::F32, vec![OBS_DIM], f32_bytes(norm.mean())));
    tensors.push(("obs_norm.var".into(), Dtype::F32, vec![OBS_DIM], f32_bytes(norm.var())));

    if let Some(p) = train.and_then(|t| t.provenance.as_ref()) {
        meta.insert(KEY_PROVENANCE.to_string(), p.clone());
    }
    if let Some(t) = train {
        let optimizer = match &t.optimizer {
            None => None,
            Some(opt) => {
                if opt.layout() != model.layout() {
                    return Err(CheckpointErrorKind::TrainState("the optimiser belongs to another model layout".into()).into());
                }
                let (m, v) = opt.moments();
                let np = model.num_params();
                tensors.push(("optim.exp_avg".into(), Dtype::F32, vec![np], f32_bytes(m)));
                tensors.push(("optim.exp_avg_sq".into(), Dtype::F32, vec![np], f32_bytes(v)));
                let steps: Vec<u8> = opt.steps().iter().flat_map(|&s| (s as i64).to_le_bytes()).collect();
                tensors.push(("optim.step".into(), Dtype::I64, vec![opt.steps().len()], steps));
                let frozen = model.layout().entries().iter().zip(opt.frozen()).filter(|(_, &f)| f).map(|(e, _)| e.name.clone()).collect();
                let lr = ParamGroup::ALL.iter().map(|&g| (g, opt.lr(g))).collect();
                Some(OptimMeta { config: opt.config().clone(), lr, frozen })
            }
        };
        for (name, v) in &t.extra {
            tensors.push((format!("extra.{name}"), Dtype::F32, vec![v.len()], f32_bytes(v)));
        }
        let tm = TrainMeta { optimizer, counters: t.counters.clone(), rng: t.rng.clone(), extra: t.extra.keys().cloned().collect() };
        meta.insert(KEY_TRAIN.to_string(), serde_json::to_string(&tm).map_err(ser)?);
    }

    let views = tensors
        .iter()
        .map(|(name, dt, shape, bytes)| {
            TensorView::new(*dt, shape.clone(), bytes).map(|v| (name.clone(), v)).map_err(|e| CheckpointErrorKind::Serialize(e.to_string()))
        })
        .collect::<std::result::Result<Vec<_>, _>>()?;
    Ok(safetensors::serialize(views, Some(meta)).map_err(|e| CheckpointErrorKind::Serialize(e.to_string()))?)
}

/// Saves atomically to `path` (temp file in the same folder, fsync, rename).
pub fn save(path: &Path, model: &ActorCritic, train: Option<&TrainState>) -> Result<()> {
    let bytes = encode(model, train).map_err(|e| e.at(path))?;
    crate::fsutil::write_atomic(path, &bytes).map_err(|e| CheckpointError::from(CheckpointErrorKind::Io(e)).at(path))
}

/// Loads and validates `path`. With `expect`, the file's config must match it
/// ([`ModelConfig::first_difference`]).
pub fn load(path: &Path, expect: Option<&ModelConfig>) -> Result<Checkpoint> {
    let bytes = std::fs::read(path).map_err(|e| CheckpointError::from(CheckpointErrorKind::Io(e)).at(path))?;
    decode(&bytes, expect).map_err(|e| e.at(path))
}

/// The training counters of the checkpoint at `path` (empty if it has no training state), from
/// its header alone: the tensors are neither read nor checked. For choosing among checkpoints
/// (a resume takes the one trained furthest); [`load`] still validates the one chosen.
pub fn read_counters(path: &Path) -> Result<BTreeMap<String, u64>> {
    use std::io::Read;
    let corrupt = |reason: String, bytes: usize| CheckpointError::from(CheckpointErrorKind::Corrupt { bytes, reason }).at(path);
    let io = |e: std::io::Error| CheckpointError::from(CheckpointErrorKind::Io(e)).at(path);
    let mut file = std::fs::File::open(path).map_err(io)?;
    let size = file.metadata().map_err(io)?.len();
    let mut len = [0u8; 8];
    file.read_exact(&mut len).map_err(|_| corrupt("shorter than a safetensors header".into(), size as usize))?;
    let n = u64::from_le_bytes(len);
    // 100 MB: the safetensors crate's own header limit.
    if n > size.saturating_sub(8) || n > 100_000_000 {
        return Err(corrupt(format!("its header claims {n} bytes"), size as usize));
    }
    let mut header = vec![0u8; n as usize];
    file.read_exact(&mut header).map_err(io)?;
    let header: serde_json::Value =
        serde_json::from_slice(&header).map_err(|e| corrupt(format!("header is not JSON: {e}"), size as usize))?;
    let Some(train) = header.get("__metadata__").and_then(|m| m.get(KEY_TRAIN)).and_then(|t| t.as_str()) else {
        return Ok(BTreeMap::new());
    };
    Ok(train_meta(train).map_err(|e| CheckpointError::from(e).at(path))?.counters)
}

/// The training state's metadata string (`liftrl.train_state`), parsed.
fn train_meta(s: &str) -> std::result::Result<TrainMeta, CheckpointErrorKind> {
    serde_json::from_str(s).map_err(|e| CheckpointErrorKind::Metadata { key: KEY_TRAIN, reason: e.to_string() })
}

/// [`load`] with every σ of the policy multiplied by `std_scale` ([`ActorCritic::scale_std`]);
/// `expect` is compared with the scaled config. `train --init` with `ppo.init_std_scale`.
pub fn load_std_scaled(path: &Path, expect: Option<&ModelConfig>, std_scale: f32) -> Result<Checkpoint> {
    let mut ck = load(path, None)?;
    ck.model
        .scale_std(std_scale)
        .map_err(|e| CheckpointError::from(CheckpointErrorKind::Metadata { key: KEY_CONFIG, reason: e.to_string() }).at(path))?;
    check_expected(expect, ck.model.config()).map_err(|e| e.at(path))?;
    Ok(ck)
}

/// With `expect`, the config found must match it ([`ModelConfig::first_difference`]).
fn check_expected(expect: Option<&ModelConfig>, found: &ModelConfig) -> Result<()> {
    match expect.and_then(|want| want.first_difference(found)) {
        Some((field, expected, found)) => Err(CheckpointErrorKind::ConfigMismatch { field, expected, found }.into()),
        None => Ok(()),
    }
}

/// [`load`], keeping only the model (inference processes: actor, eval).
pub fn load_model(path: &Path, expect: Option<&ModelConfig>) -> Result<ActorCritic> {
    load(path, expect).map(|ck| ck.model)
}

/// [`load`] from bytes in memory (a checkpoint received over IPC).
pub fn decode(bytes: &[u8], expect: Option<&ModelConfig>) -> Result<Checkpoint> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| CheckpointErrorKind::Corrupt { bytes: bytes.len(), reason: e.to_string() })?;
    let (_, header) =
        SafeTensors::read_metadata(bytes).map_err(|e| CheckpointErrorKind::Corrupt { bytes: bytes.len(), reason: e.to_string() })?;
    let empty = HashMap::new();
    let meta = header.metadata().as_ref().unwrap_or(&empty);
    let get =
        |key: &'static str| meta.get(key).ok_or(CheckpointErrorKind::Metadata { key, reason: "missing (not a liftrl checkpoint?)".into() });
    check_kind(meta, KIND)?;
    let cfg: ModelConfig =
        serde_json::from_str(get(KEY_CONFIG)?).map_err(|e| CheckpointErrorKind::Metadata { key: KEY_CONFIG, reason: e.to_string() })?;
    cfg.validate().map_err(|e| CheckpointErrorKind::Metadata { key: KEY_CONFIG, reason: e.to_string() })?;
    check_expected(expect, &cfg)?;
    let nm: ObsNormMeta =
        serde_json::from_str(get(KEY_OBS_NORM)?).map_err(|e| CheckpointErrorKind::Metadata { key: KEY_OBS_NORM, reason: e.to_string() })?;
    let tm: Option<TrainMeta> = meta.get(KEY_TRAIN).map(|s| train_meta(s)).transpose()?;

    // The config comes from the file: the parameters it asks for must fit in the file before
    // anything is allocated for them.
    let needed = ParamLayout::build(&cfg).0.len() as u64 * 4;
    if needed > bytes.len() as u64 {
        return Err(CheckpointErrorKind::Corrupt {
            bytes: bytes.len(),
            reason: format!("its model config needs {needed} bytes of parameters, more than the whole file"),
        }
        .into());
    }
    let mut model = ActorCritic::zeroed(cfg).map_err(|e| CheckpointErrorKind::Metadata { key: KEY_CONFIG, reason: e.to_string() })?;
    let mut known: Vec<String> = Vec::new();
    let layout = model.layout().clone();
    {
        let params = model.params_mut();
        for e in layout.entries() {
            read_f32(&st, &e.name, &e.shape, &mut params[e.range()])?;
            known.push(e.name.clone());
        }
    }
    let (mut mean, mut var) = (vec![0.0; OBS_DIM], vec![0.0; OBS_DIM]);
    read_f32(&st, "obs_norm.mean", &[OBS_DIM], &mut mean)?;
    read_f32(&st, "obs_norm.var", &[OBS_DIM], &mut var)?;
    if let Some(i) = var.iter().position(|&v| v < 0.0) {
        return Err(CheckpointErrorKind::NonFinite { name: "obs_norm.var (negative)".into(), index: i }.into());
    }
    if !(nm.count.is_finite() && nm.count >= 0.0) {
        return Err(CheckpointErrorKind::Metadata { key: KEY_OBS_NORM, reason: format!("count {}", nm.count) }.into());
    }
    known.extend(["obs_norm.mean".to_string(), "obs_norm.var".to_string()]);
    model.obs_norm_mut().set_stats(&mean, &var, nm.count);
    model.obs_norm_mut().set_frozen(nm.frozen);

    let train = match tm {
        None => None,
        Some(tm) => {
            let optimizer = match tm.optimizer {
                None => None,
                Some(om) => {
                    let np = model.num_params();
                    let nt = layout.entries().len();
                    let (mut m, mut v) = (vec![0.0; np], vec![0.0; np]);
                    read_f32(&st, "optim.exp_avg", &[np], &mut m)?;
                    read_f32(&st, "optim.exp_avg_sq", &[np], &mut v)?;
                    let steps = read_i64(&st, "optim.step", nt)?;
                    known.extend(["optim.exp_avg", "optim.exp_avg_sq", "optim.step"].map(String::from));
                    let mut frozen = vec![false; nt];
                    for name in &om.frozen {
                        let i = layout
                            .entries()
                            .iter()
                            .position(|e| &e.name == name)
                            .ok_or_else(|| CheckpointErrorKind::TrainState(format!("frozen tensor `{name}` is not in the layout")))?;
                        frozen[i] = true;
                    }
                    let mut lr = [om.config.lr; 3];
                    for (g, x) in om.lr {
                        lr[g.index()] = x;
                    }
                    let mut opt = AdamW::new(&layout, om.config);
                    opt.restore(lr, frozen, steps, m, v);
                    Some(opt)
                }
            };
            let mut extra = BTreeMap::new();
            for name in tm.extra {
                let full = format!("extra.{name}");
                let t = st.tensor(&full).map_err(|_| CheckpointErrorKind::MissingTensor { name: full.clone() })?;
                let n = t.shape().iter().product::<usize>();
                let mut buf = vec![0.0; n];
                read_f32(&st, &full, &[n], &mut buf)?;
                known.push(full);
                extra.insert(name, buf);
            }
            Some(TrainState { optimizer, counters: tm.counters, rng: tm.rng, extra, provenance: meta.get(KEY_PROVENANCE).cloned() })
        }
    };
    let mut names = st.names();
    names.sort();
    if let Some(name) = names.into_iter().find(|n| !known.iter().any(|k| k == n)) {
        return Err(CheckpointErrorKind::UnexpectedTensor { name: name.to_string() }.into());
    }
    Ok(Checkpoint { model, train })
}

/// The format version and `liftrl.kind` of a file's metadata: a file of another kind (a
/// generator handed to `train --init`, an actor-critic handed to `augment sample`) is refused
/// with both kinds named.
fn check_kind(meta: &HashMap<String, String>, want: &str) -> Result<()> {
    let get =
        |key: &'static str| meta.get(key).ok_or(CheckpointErrorKind::Metadata { key, reason: "missing (not a liftrl checkpoint?)".into() });
    let version = get(KEY_FORMAT)?;
    if version.trim() != FORMAT_VERSION.to_string() {
        return Err(CheckpointErrorKind::FormatVersion { found: version.clone(), supported: FORMAT_VERSION }.into());
    }
    let kind = get(KEY_KIND)?;
    if kind != want {
        return Err(CheckpointErrorKind::Metadata {
            key: KEY_KIND,
            reason: format!("the file holds a {kind:?} model, this command needs a {want:?} one"),
        }
        .into());
    }
    Ok(())
}

/// A checkpoint of a model other than the actor-critic (the learner's generators): F32 tensors
/// by name plus string metadata, with the same envelope (`format`, `liftrl.format_version`,
/// `liftrl.kind`, optional `liftrl.provenance`), the same atomic save and the same validation
/// on load (kind, version, every tensor's presence, dtype, shape and finiteness, nothing
/// unexpected). Each model defines its own kind, metadata keys and tensor names.
#[derive(Clone, Debug, Default)]
pub struct ModelFile {
    /// Metadata keys of the model (its config as JSON, …) and their values.
    pub meta: BTreeMap<String, String>,
    /// Tensors in write order: name, shape, values.
    pub tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
}

impl ModelFile {
    /// Adds a tensor.
    pub fn push(&mut self, name: impl Into<String>, shape: Vec<usize>, values: &[f32]) {
        self.tensors.push((name.into(), shape, values.to_vec()));
    }

    /// The metadata value of `key`, or an error naming it.
    pub fn meta(&self, key: &'static str) -> Result<&str> {
        self.meta.get(key).map(String::as_str).ok_or_else(|| CheckpointErrorKind::Metadata { key, reason: "missing".into() }.into())
    }

    /// Removes tensor `name` and returns its values, checking its shape.
    pub fn take(&mut self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let i = self.tensors.iter().position(|t| t.0 == name).ok_or_else(|| CheckpointErrorKind::MissingTensor { name: name.into() })?;
        let (name, found, values) = self.tensors.swap_remove(i);
        if found != shape {
            return Err(CheckpointErrorKind::Shape { name, expected: shape.to_vec(), found }.into());
        }
        Ok(values)
    }

    /// Fails if a tensor was not taken (not part of the model that read the file).
    pub fn finish(self) -> Result<()> {
        match self.tensors.into_iter().map(|t| t.0).min() {
            Some(name) => Err(CheckpointErrorKind::UnexpectedTensor { name }.into()),
            None => Ok(()),
        }
    }

    /// Saves atomically as a `kind` checkpoint.
    pub fn save(&self, path: &Path, kind: &str, provenance: Option<&str>) -> Result<()> {
        let bytes = self.encode(kind, provenance).map_err(|e| e.at(path))?;
        crate::fsutil::write_atomic(path, &bytes).map_err(|e| CheckpointError::from(CheckpointErrorKind::Io(e)).at(path))
    }

    /// The file as safetensors bytes.
    pub fn encode(&self, kind: &str, provenance: Option<&str>) -> Result<Vec<u8>> {
        let mut meta: HashMap<String, String> = self.meta.clone().into_iter().collect();
        meta.insert("format".into(), "pt".into());
        meta.insert(KEY_FORMAT.into(), FORMAT_VERSION.to_string());
        meta.insert(KEY_KIND.into(), kind.into());
        if let Some(p) = provenance {
            meta.insert(KEY_PROVENANCE.into(), p.into());
        }
        let bytes: Vec<Vec<u8>> = self.tensors.iter().map(|t| f32_bytes(&t.2)).collect();
        let views = self
            .tensors
            .iter()
            .zip(&bytes)
            .map(|((name, shape, _), b)| {
                TensorView::new(Dtype::F32, shape.clone(), b)
                    .map(|v| (name.clone(), v))
                    .map_err(|e| CheckpointErrorKind::Serialize(e.to_string()))
            })
            .collect::<std::result::Result<Vec<_>, _>>()?;
        Ok(safetensors::serialize(views, Some(meta)).map_err(|e| CheckpointErrorKind::Serialize(e.to_string()))?)
    }

    /// Loads `path` whatever its `liftrl.kind` (after checking the format version) and returns
    /// the kind with it, to pick the model that reads it: the file is read once.
    pub fn load_any(path: &Path) -> Result<(String, Self)> {
        let bytes = std::fs::read(path).map_err(|e| CheckpointError::from(CheckpointErrorKind::Io(e)).at(path))?;
        let corrupt = |e: safetensors::SafeTensorError| {
            CheckpointError::from(CheckpointErrorKind::Corrupt { bytes: bytes.len(), reason: e.to_string() }).at(path)
        };
        let (_, header) = SafeTensors::read_metadata(&bytes).map_err(corrupt)?;
        let kind = header.metadata().as_ref().and_then(|m| m.get(KEY_KIND)).cloned().unwrap_or_default();
        let f = Self::decode(&bytes, &kind).map_err(|e| e.at(path))?;
        Ok((kind, f))
    }

    /// Loads `path`, which must be a `kind` checkpoint.
    pub fn load(path: &Path, kind: &str) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| CheckpointError::from(CheckpointErrorKind::Io(e)).at(path))?;
        Self::decode(&bytes, kind).map_err(|e| e.at(path))
    }

    /// [`load`](Self::load) from bytes.
    pub fn decode(bytes: &[u8], kind: &str) -> Result<Self> {
        let corrupt = |e: safetensors::SafeTensorError| CheckpointErrorKind::Corrupt { bytes: bytes.len(), reason: e.to_string() };
        let st = SafeTensors::deserialize(bytes).map_err(corrupt)?;
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(corrupt)?;
        let empty = HashMap::new();
        let meta = header.metadata().as_ref().unwrap_or(&empty);
        check_kind(meta, kind)?;
        let mut names = st.names();
        names.sort();
        let mut tensors = Vec::with_capacity(names.len());
        for name in names {
            let shape = st.tensor(name).map_err(corrupt)?.shape().to_vec();
            let mut v = vec![0.0; shape.iter().product()];
            read_f32(&st, name, &shape, &mut v)?;
            tensors.push((name.to_string(), shape, v));
        }
        let skip = ["format", KEY_FORMAT, KEY_KIND];
        let meta = meta.iter().filter(|(k, _)| !skip.contains(&k.as_str())).map(|(k, v)| (k.clone(), v.clone())).collect();
        Ok(Self { meta, tensors })
    }
}

/// Copies tensor `name` (F32, shape `shape`) into `dst`, checking everything.
fn read_f32(st: &SafeTensors<'_>, name: &str, shape: &[usize], dst: &mut [f32]) -> Result<()> {
    let t = st.tensor(name).map_err(|_| CheckpointErrorKind::MissingTensor { name: name.into() })?;
    if t.dtype() != Dtype::F32 {
        return Err(CheckpointErrorKind::Dtype { name: name.into(), expected: "F32".into(), found: format!("{:?}", t.dtype()) }.into());
    }
    if t.shape() != shape {
        return Err(CheckpointErrorKind::Shape { name: name.into(), expected: shape.to_vec(), found: t.shape().to_vec() }.into());
    }
    for (i, (d, b)) in dst.iter_mut().zip(t.data().chunks_exact(4)).enumerate() {
        *d = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        if !d.is_finite() {
            return Err(CheckpointErrorKind::NonFinite { name: name.into(), index: i }.into());
        }
    }
    Ok(())
}

fn read_i64(st: &SafeTensors<'_>, name: &str, n: usize) -> Result<Vec<u64>> {
    let t = st.tensor(name).map_err(|_| CheckpointErrorKind::MissingTensor { name: name.into() })?;
    if t.dtype() != Dtype::I64 {
        return Err(CheckpointErrorKind::Dtype { name: name.into(), expected: "I64".into(), found: format!("{:?}", t.dtype()) }.into());
    }
    if t.shape() != [n] {
        return Err(CheckpointErrorKind::Shape { name: name.into(), expected: vec![n], found: t.shape().to_vec() }.into());
    }
    t.data()
        .chunks_exact(8)
        .map(|b| {
            let v = i64::from_le_bytes(b.try_into().expect("chunks of 8"));
            u64::try_from(v).map_err(|_| CheckpointErrorKind::TrainState(format!("negative step count in `{name}`")).into())
        })
        .collect()
}

impl ActorCritic {
    /// Replaces this model's weights and normaliser with those of a checkpoint in memory
    /// (e.g. `liftrl swap`), which must have this model's config. Everything is validated
    /// before anything changes; on error this model is untouched.
    pub fn load_checkpoint_bytes(&mut self, bytes: &[u8]) -> Result<()> {
        let ck = decode(bytes, Some(self.config()))?;
        *self = ck.model;
        Ok(())
    }
}
