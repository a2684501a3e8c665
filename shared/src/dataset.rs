//! Demonstrations for offline pretraining (BC, ArCHer), stored as MCAP, and the chunk-level
//! transitions cut from them.
//!
//! # What a demonstration is
//!
//! The scripted expert plays whole episodes (250 control steps unless the cube drops). Each
//! episode is cut into consecutive, non-overlapping **windows of at most `horizon` control
//! steps** (`horizon` = 40 by default, seed 1's "trajectories truncated to 40 steps"): steps
//! `[0, 40)`, `[40, 80)`, …, `[240, 250)` — six full windows and a 10-step one. Each window is
//! one demonstration. Cutting windows out of whole episodes, rather than keeping only each
//! episode's first 40 steps, is what lets a policy trained on them succeed: the grasp starts
//! after ~60–100 steps and the carry and hold take the rest of the episode, so first-40-step
//! demonstrations would contain no grasp at all. A window that stops before its episode ended
//! is a *cut* (not an ending): learners bootstrap its last transition from the stored
//! `next_observation`, so the value function still sees the infinite-horizon discounted return;
//! the window length only bounds how far apart the samples of one demonstration are.
//!
//! # File format (format version [`FORMAT_VERSION`])
//!
//! One MCAP file, profile [`PROFILE`], lz4-compressed chunks, with chunk, data-section and
//! summary CRCs, message and chunk indexes and statistics. Messages are ROS 2 CDR
//! (little-endian, encapsulation header `00 01 00 00`) described by `ros2msg` schemas, so
//! standard MCAP tools and libraries read them (`mcap info`, Foxglove, Python's `mcap` +
//! `mcap-ros2-support`):
//!
//! | topic | schema | one message per | log time |
//! |---|---|---|---|
//! | [`STEP_TOPIC`] `/demo/step` | [`STEP_SCHEMA_NAME`] ([`STEP_SCHEMA`]) | control step | simulated time of the step |
//! | [`END_TOPIC`] `/demo/end` | [`END_SCHEMA_NAME`] ([`END_SCHEMA`]) | demonstration, after its steps | its last step's |
//!
//! `liftrl_msgs/msg/DemoStep` (194 bytes with the header): `uint32 demo`, `uint32 step`,
//! `float32[36] observation` (the observation the action was chosen from,
//! [`crate::layout`] order), `float32[8] action` (the action sent to the env: the expert's plus
//! its noise), `float32 reward` (the env's reward for the step), `bool terminated`,
//! `bool truncated` (the episode ended at this step by failure / by time-out; only a
//! demonstration's last step can carry them).
//!
//! `liftrl_msgs/msg/DemoEnd` (171 bytes): `uint32 demo`, `uint32 length` (1..=horizon),
//! `uint64 source_episode` (the expert episode it was cut from, generation order),
//! `uint32 start_step` (its first step's index in that episode), `float32[36]
//! next_observation` (the observation after the last step; for an episode that ended it is the
//! next episode's first observation, which the env shows after its auto-reset, and is not used),
//! `uint8 ending` (0 cut, 1 terminated, 2 truncated), `bool success`, `bool lifted` (of the
//! source episode).
//!
//! Demonstrations are numbered 0, 1, 2, … in file order; the steps of demonstration d are
//! `/demo/step` messages with `demo = d`, `step = 0..length`, followed by its `/demo/end`.
//! Log times run on without gaps: message i of `/demo/step` is at `i · control_dt`. A metadata
//! record [`METADATA_NAME`] holds [`DemoMeta`] (format version, horizon, counts, the expert's
//! noise and seed, whether the reward curriculum had switched, the env config as JSON). A file
//! written by `liftrl augment sample` has the real demonstrations first and the synthetic ones
//! after them: the record's `synthetic_from` is the index of the first synthetic one and
//! `augment` says how they were made (JSON). Their `source_episode` numbers the generated
//! segments (generation order), `start_step` is 0, and `success`/`lifted` are false: no episode
//! was played.
//!
//! # Reading validates everything
//!
//! [`Demos::read`] checks the magic bytes, the footer, the data-section and summary CRCs, the
//! profile, the two channels (topic, message encoding, schema name, encoding and text), the
//! metadata (format version, counts), every chunk's CRC, every message's size, encapsulation
//! header and numbering, finiteness, and that flags agree with the endings. A truncated or
//! corrupt file, or one with another schema, is refused with a [`DatasetError`] naming the file.
//! Writing ([`DemoWriter`]) streams into a temp file next to the destination and renames it into
//! place on [`DemoWriter::finish`]: a crash leaves the old file or none, never a torn one.
//!
//! # Chunk-level transitions
//!
//! [`ChunkSamples`] cuts the demonstrations into the chunk-level MDP of DESIGN §6 for a chunk
//! length k: one sample per step t of a demonstration with `t + k ≤ length`, holding
//! `s = obs_t`, `A = (a_t … a_{t+k−1})`, `R = Σⱼ γʲ r_{t+j}`, `s' = obs_{t+k}` (or the stored
//! `next_observation` when `t + k = length`) and whether the chunk's last step ended the
//! episode (terminated: no bootstrap; truncated: bootstrap, as PPO does). Chunks that would run
//! past a demonstration's end are left out (their actions are not in the window, or the
//! episode ended inside them and they have fewer than k actions).
//!
//! ```
//! use shared::dataset::{ChunkSamples, DemoMeta, DemoRef, DemoWriter, Demos, Ending};
//! let dir = std::env::temp_dir().join(format!("liftrl-dataset-doc-{}", std::process::id()));
//! std::fs::create_dir_all(&dir)?;
//! let path = dir.join("demos.mcap");
//! let mut w = DemoWriter::create(&path, DemoMeta::new(40, Default::default()))?;
//! let (obs, act, rew) = (vec![0.5f32; 3 * 36], vec![0.1f32; 3 * 8], vec![1.0f32; 3]);
//! w.write_demo(&DemoRef {
//!     obs: &obs, actions: &act, rewards: &rew, next_obs: &[0.0; 36],
//!     source_episode: 0, start_step: 0, ending: Ending::Cut, success: true, lifted: true,
//! })?;
//! w.finish()?;
//! let demos = Demos::read(&path)?;
//! assert_eq!((demos.num_demos(), demos.num_steps()), (1, 3));
//! let samples = ChunkSamples::new(&demos, 2, 0.9, false);
//! assert_eq!(samples.len(), 2); // chunks at t = 0 and t = 1
//! # std::fs::remove_dir_all(&dir)?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use mcap::records::{op, MessageHeader, Metadata};
use mcap::{Compression, WriteOptions, Writer};

use crate::env_config::EnvConfig;
use crate::layout::{ACT_DIM, OBS_DIM};

/// The MCAP profile of a demonstrations file.
pub const PROFILE: &str = "liftrl.demos";
/// Version of the layout documented above; bumped on any incompatible change.
pub const FORMAT_VERSION: u32 = 1;
/// Per-step topic.
pub const STEP_TOPIC: &str = "/demo/step";
/// Per-demonstration topic.
pub const END_TOPIC: &str = "/demo/end";
/// Name of the per-step schema.
pub const STEP_SCHEMA_NAME: &str = "liftrl_msgs/msg/DemoStep";
/// Name of the per-demonstration schema.
pub const END_SCHEMA_NAME: &str = "liftrl_msgs/msg/DemoEnd";
/// Name of the metadata record.
pub const METADATA_NAME: &str = "liftrl.demos";
/// Schema encoding of both channels.
pub const SCHEMA_ENCODING: &str = "ros2msg";
/// Message encoding of both channels.
pub const MESSAGE_ENCODING: &str = "cdr";

/// `ros2msg` text of [`STEP_SCHEMA_NAME`].
pub const STEP_SCHEMA: &str = "\
# One control step of a liftrl demonstration (dataset format version 1).
uint32 demo               # demonstration index, 0-based, in file order
uint32 step               # step index within the demonstration, 0-based
float32[36] observation   # observation the action was chosen from (shared::layout order)
float32[8] action         # action sent to the env (the expert's, with its noise)
float32 reward            # the env's reward for this control step
bool terminated           # the episode ended by failure (cube dropped) at this step
bool truncated            # the episode ended by time-out at this step
";

/// `ros2msg` text of [`END_SCHEMA_NAME`].
pub const END_SCHEMA: &str = "\
# The end of a liftrl demonstration (dataset format version 1), after its steps.
uint8 ENDING_CUT=0        # cut at the horizon: the episode went on
uint8 ENDING_TERMINATED=1 # the episode ended by failure at the last step
uint8 ENDING_TRUNCATED=2  # the episode ended by time-out at the last step
uint32 demo               # demonstration index
uint32 length             # control steps in the demonstration, 1..=horizon
uint64 source_episode     # the expert episode it was cut from (generation order)
uint32 start_step         # index of its first step in that episode
float32[36] next_observation  # observation after the last step (used when ending == 0)
uint8 ending              # ENDING_*
bool success              # the source episode succeeded
bool lifted               # the source episode lifted the cube
";

/// CDR encapsulation header: plain CDR, little-endian.
const CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];
/// Bytes of a `/demo/step` message (header + body).
pub const STEP_MESSAGE_LEN: usize = 4 + 8 + 4 * OBS_DIM + 4 * ACT_DIM + 4 + 2;
/// Bytes of a `/demo/end` message (header + body).
pub const END_MESSAGE_LEN: usize = 4 + 20 + 4 * OBS_DIM + 3;

/// How a demonstration ends.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Ending {
    /// Cut at the horizon: the episode went on (bootstrap from the next observation).
    Cut = 0,
    /// The episode ended by failure at the last step (no bootstrap).
    Terminated = 1,
    /// The episode ended by time-out at the last step (bootstrap).
    Truncated = 2,
}

impl Ending {
    fn from_u8(v: u8) -> Option<Self> {
        match v {
            0 => Some(Self::Cut),
            1 => Some(Self::Terminated),
            2 => Some(Self::Truncated),
            _ => None,
        }
    }
}

/// The dataset's description: the metadata record.
#[derive(Clone, Debug, PartialEq)]
pub struct DemoMeta {
    /// Format version of the file ([`FORMAT_VERSION`] when written by this build).
    pub format_version: u32,
    /// Longest demonstration (control steps).
    pub horizon: u32,
    /// Demonstrations in the file (filled in by the writer).
    pub demos: u64,
    /// Control steps in the file (filled in by the writer).
    pub steps: u64,
    /// Distinct expert episodes the demonstrations were cut from (filled in by the writer).
    pub source_episodes: u64,
    /// Standard deviation of the expert's Gaussian noise on the arm actions (action units).
    pub expert_noise: f32,
    /// Seed of the envs and of the expert's noise.
    pub seed: u64,
    /// Whether the reward curriculum had switched (penalty weights at their final values).
    pub curriculum_switched: bool,
    /// The env config the demonstrations were recorded with.
    pub env: EnvConfig,
    /// Demonstrations from this index on are synthetic (generated by `liftrl augment sample`,
    /// their rewards recomputed by the env's reward code); `None`: every one is real. Metadata
    /// key `synthetic_from`.
    pub synthetic_from: Option<u64>,
    /// How the synthetic demonstrations were made (JSON: generator, its checkpoint, seed,
    /// ratio, filters and their counts). Metadata key `augment`.
    pub augment: Option<String>,
}

impl DemoMeta {
    /// A description with zero counts (the writer fills them), no noise, seed 0.
    pub fn new(horizon: u32, env: EnvConfig) -> Self {
        Self {
            format_version: FORMAT_VERSION,
            horizon,
            demos: 0,
            steps: 0,
            source_episodes: 0,
            expert_noise: 0.0,
            seed: 0,
            curriculum_switched: false,
            env,
            synthetic_from: None,
            augment: None,
        }
    }

    fn to_record(&self) -> Result<Metadata, DatasetErrorKind> {
        let env = serde_json::to_string(&self.env).map_err(|e| DatasetErrorKind::Write(e.to_string()))?;
        Ok(Metadata {
            name: METADATA_NAME.into(),
            metadata: BTreeMap::from([
                ("format_version".into(), self.format_version.to_string()),
                ("horizon".into(), self.horizon.to_string()),
                ("demos".into(), self.demos.to_string()),
                ("steps".into(), self.steps.to_string()),
                ("source_episodes".into(), self.source_episodes.to_string()),
                ("expert_noise".into(), self.expert_noise.to_string()),
                ("seed".into(), self.seed.to_string()),
                ("curriculum_switched".into(), self.curriculum_switched.to_string()),
                ("obs_dim".into(), OBS_DIM.to_string()),
                ("act_dim".into(), ACT_DIM.to_string()),
                ("env_config".into(), env),
            ])
            .into_iter()
            .chain(self.synthetic_from.map(|n| ("synthetic_from".to_string(), n.to_string())))
            .chain(self.augment.clone().map(|a| ("augment".to_string(), a)))
            .collect(),
        })
    }

    fn from_record(m: &BTreeMap<String, String>) -> Result<Self, DatasetErrorKind> {
        fn get<T: std::str::FromStr>(m: &BTreeMap<String, String>, key: &'static str) -> Result<T, DatasetErrorKind> {
            let v = m.get(key).ok_or(DatasetErrorKind::Metadata { key, reason: "missing".into() })?;
            v.parse().map_err(|_| DatasetErrorKind::Metadata { key, reason: format!("cannot parse {v:?}") })
        }
        let format_version: u32 = get(m, "format_version")?;
        if format_version != FORMAT_VERSION {
            return Err(DatasetErrorKind::Version { found: format_version });
        }
        for (key, want) in [("obs_dim", OBS_DIM), ("act_dim", ACT_DIM)] {
            let v: usize = get(m, key)?;
            if v != want {
                return Err(DatasetErrorKind::Metadata { key, reason: format!("{v}, this build's layout has {want}") });
            }
        }
        let env_json: String = get(m, "env_config")?;
        let env = serde_json::from_str(&env_json).map_err(|e| DatasetErrorKind::Metadata { key: "env_config", reason: e.to_string() })?;
        let meta = Self {
            format_version,
            horizon: get(m, "horizon")?,
            demos: get(m, "demos")?,
            steps: get(m, "steps")?,
            source_episodes: get(m, "source_episodes")?,
            expert_noise: get(m, "expert_noise")?,
            seed: get(m, "seed")?,
            curriculum_switched: get(m, "curriculum_switched")?,
            env,
            synthetic_from: m.contains_key("synthetic_from").then(|| get(m, "synthetic_from")).transpose()?,
            augment: m.get("augment").cloned(),
        };
        if meta.synthetic_from.is_some_and(|n| n > meta.demos) {
            return Err(DatasetErrorKind::Metadata { key: "synthetic_from", reason: format!("beyond the {} demonstrations", meta.demos) });
        }
        if meta.horizon == 0 {
            return Err(DatasetErrorKind::Metadata { key: "horizon", reason: "0 (expected at least 1)".into() });
        }
        Ok(meta)
    }
}

/// A dataset file that could not be written or read. Displays as
/// "demonstrations `<path>`: <what>".
#[derive(Debug)]
pub struct DatasetError {
    /// The file.
    pub path: PathBuf,
    /// What went wrong.
    pub kind: DatasetErrorKind,
}

/// What went wrong with a dataset file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DatasetErrorKind {
    /// Reading or writing the file.
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// Not an MCAP file at all, or cut short.
    #[error("not a complete MCAP file ({bytes} bytes): {reason}; was it truncated? regenerate it with `liftrl demos`")]
    NotMcap {
        /// File size.
        bytes: usize,
        /// What is missing.
        reason: String,
    },
    /// The MCAP structure is damaged.
    #[error("corrupt MCAP file: {0}; regenerate it with `liftrl demos`")]
    Corrupt(String),
    /// A stored CRC does not match the bytes.
    #[error(
        "corrupt MCAP file: {section} CRC is {stored:08x} in the file but the bytes give {computed:08x}; regenerate it with `liftrl demos`"
    )]
    Crc {
        /// `data section` or `summary section`.
        section: &'static str,
        /// The CRC in the file.
        stored: u32,
        /// The CRC of the bytes.
        computed: u32,
    },
    /// Another kind of MCAP file.
    #[error("profile is {found:?}, expected {PROFILE:?} (not a liftrl demonstrations file)")]
    Profile {
        /// The file's profile.
        found: String,
    },
    /// A channel or schema is not the one this format defines.
    #[error("channel `{topic}`: {reason}")]
    Schema {
        /// The topic.
        topic: String,
        /// What differs.
        reason: String,
    },
    /// Missing or malformed metadata.
    #[error("metadata `{key}`: {reason}")]
    Metadata {
        /// The key.
        key: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// Written in another format version.
    #[error("format version {found}, this build reads version {FORMAT_VERSION}; regenerate the demonstrations with this liftrl")]
    Version {
        /// The file's version.
        found: u32,
    },
    /// A message with the wrong size, numbering or content.
    #[error("message {index} on `{topic}`: {reason}")]
    Message {
        /// Topic.
        topic: &'static str,
        /// Message index on that topic (0-based).
        index: u64,
        /// What is wrong.
        reason: String,
    },
    /// Counts or structure that do not add up.
    #[error("{0}")]
    Inconsistent(String),
    /// A demonstration given to the writer has inconsistent shapes.
    #[error("cannot write demonstration {demo}: {reason}")]
    BadDemo {
        /// Its index.
        demo: u64,
        /// What is wrong.
        reason: String,
    },
    /// The MCAP writer failed.
    #[error("cannot write: {0}")]
    Write(String),
}

impl std::fmt::Display for DatasetError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "demonstrations `{}`: {}", self.path.display(), self.kind)
    }
}

impl std::error::Error for DatasetError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match &self.kind {
            DatasetErrorKind::Io(e) => Some(e),
            _ => None,
        }
    }
}

impl DatasetError {
    fn new(path: &Path, kind: impl Into<DatasetErrorKind>) -> Self {
        Self { path: path.to_path_buf(), kind: kind.into() }
    }
}

/// One demonstration, borrowed: what the writer takes and [`Demos::demo`] returns.
#[derive(Clone, Copy, Debug)]
pub struct DemoRef<'a> {
    /// `[n, 36]`: the observation before each step.
    pub obs: &'a [f32],
    /// `[n, 8]`: the action of each step.
    pub actions: &'a [f32],
    /// `[n]`: the reward of each step.
    pub rewards: &'a [f32],
    /// `[36]`: the observation after the last step.
    pub next_obs: &'a [f32],
    /// The expert episode it was cut from.
    pub source_episode: u64,
    /// Its first step's index in that episode.
    pub start_step: u32,
    /// How it ends.
    pub ending: Ending,
    /// The source episode succeeded.
    pub success: bool,
    /// The source episode lifted the cube.
    pub lifted: bool,
}

impl DemoRef<'_> {
    /// Control steps.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    /// Never true for a valid demonstration.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    fn check(&self, horizon: u32) -> Result<(), String> {
        let n = self.rewards.len();
        if n == 0 {
            return Err("no steps".into());
        }
        if n > horizon as usize {
            return Err(format!("{n} steps, longer than the horizon {horizon}"));
        }
        if self.obs.len() != n * OBS_DIM || self.actions.len() != n * ACT_DIM || self.next_obs.len() != OBS_DIM {
            return Err(format!(
                "shapes obs {} / actions {} / next_obs {} floats do not fit {n} steps ({n}×{OBS_DIM}, {n}×{ACT_DIM}, {OBS_DIM})",
                self.obs.len(),
                self.actions.len(),
                self.next_obs.len()
            ));
        }
        let finite = |s: &[f32]| s.iter().all(|v| v.is_finite());
        if !(finite(self.obs) && finite(self.actions) && finite(self.rewards) && finite(self.next_obs)) {
            return Err("non-finite value".into());
        }
        Ok(())
    }
}

/// Per-demonstration facts of a loaded dataset.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DemoInfo {
    /// Index of its first step in the [`Demos`] step arrays.
    pub first_step: usize,
    /// Control steps.
    pub len: usize,
    /// The expert episode it was cut from.
    pub source_episode: u64,
    /// Its first step's index in that episode.
    pub start_step: u32,
    /// How it ends.
    pub ending: Ending,
    /// The source episode succeeded.
    pub success: bool,
    /// The source episode lifted the cube.
    pub lifted: bool,
}

/// A whole dataset in memory, struct of arrays: the steps of all demonstrations one after the
/// other.
#[derive(Clone, Debug, PartialEq)]
pub struct Demos {
    /// The metadata record.
    pub meta: DemoMeta,
    /// `[steps, 36]`.
    pub obs: Vec<f32>,
    /// `[steps, 8]`.
    pub actions: Vec<f32>,
    /// `[steps]`.
    pub rewards: Vec<f32>,
    /// `[demos, 36]`: the observation after each demonstration's last step.
    pub next_obs: Vec<f32>,
    /// `[demos]`.
    pub demos: Vec<DemoInfo>,
}

impl Demos {
    /// Demonstrations.
    pub fn num_demos(&self) -> usize {
        self.demos.len()
    }

    /// Control steps over all demonstrations.
    pub fn num_steps(&self) -> usize {
        self.rewards.len()
    }

    /// Whether demonstration `i` is synthetic ([`DemoMeta::synthetic_from`]).
    pub fn is_synthetic(&self, i: usize) -> bool {
        self.meta.synthetic_from.is_some_and(|n| i as u64 >= n)
    }

    /// Synthetic demonstrations.
    pub fn num_synthetic(&self) -> usize {
        self.meta.synthetic_from.map_or(0, |n| self.num_demos() - n as usize)
    }

    /// Demonstration `i`.
    pub fn demo(&self, i: usize) -> DemoRef<'_> {
        let d = &self.demos[i];
        let r = d.first_step..d.first_step + d.len;
        DemoRef {
            obs: &self.obs[r.start * OBS_DIM..r.end * OBS_DIM],
            actions: &self.actions[r.start * ACT_DIM..r.end * ACT_DIM],
            rewards: &self.rewards[r],
            next_obs: &self.next_obs[i * OBS_DIM..(i + 1) * OBS_DIM],
            source_episode: d.source_episode,
            start_step: d.start_step,
            ending: d.ending,
            success: d.success,
            lifted: d.lifted,
        }
    }

    /// Reads and validates a dataset file (see the module docs for every check).
    pub fn read(path: &Path) -> Result<Self, DatasetError> {
        let bytes = std::fs::read(path).map_err(|e| DatasetError::new(path, e))?;
        Self::decode(&bytes).map_err(|k| DatasetError::new(path, k))
    }

    /// [`read`](Self::read) from bytes in memory.
    pub fn decode(buf: &[u8]) -> Result<Self, DatasetErrorKind> {
        check_envelope(buf)?;
        let corrupt = |e: mcap::McapError| DatasetErrorKind::Corrupt(e.to_string());
        // Profile, from the header record.
        let header = mcap::read::LinearReader::new(buf).map_err(corrupt)?.next();
        match header {
            Some(Ok(mcap::records::Record::Header(h))) if h.profile == PROFILE => {}
            Some(Ok(mcap::records::Record::Header(h))) => return Err(DatasetErrorKind::Profile { found: h.profile }),
            Some(Err(e)) => return Err(corrupt(e)),
            _ => return Err(DatasetErrorKind::Corrupt("the first record is not a header".into())),
        }
        let summary = mcap::Summary::read(buf).map_err(corrupt)?.ok_or_else(|| DatasetErrorKind::Corrupt("no summary section".into()))?;
        // Channels and schemas.
        for (topic, schema_name, schema_text) in [(STEP_TOPIC, STEP_SCHEMA_NAME, STEP_SCHEMA), (END_TOPIC, END_SCHEMA_NAME, END_SCHEMA)] {
            let ch = summary
                .channels
                .values()
                .find(|c| c.topic == topic)
                .ok_or_else(|| DatasetErrorKind::Schema { topic: topic.into(), reason: "missing".into() })?;
            check_channel(ch, topic, schema_name, schema_text)?;
        }
        if let Some(other) = summary.channels.values().find(|c| c.topic != STEP_TOPIC && c.topic != END_TOPIC) {
            return Err(DatasetErrorKind::Schema { topic: other.topic.clone(), reason: "not part of this format".into() });
        }
        // Metadata.
        let index = summary
            .metadata_indexes
            .iter()
            .find(|m| m.name == METADATA_NAME)
            .ok_or(DatasetErrorKind::Metadata { key: "liftrl.demos", reason: "no such metadata record".into() })?;
        let record = mcap::read::metadata(buf, index).map_err(corrupt)?;
        let meta = DemoMeta::from_record(&record.metadata)?;
        let (n_steps, n_demos) = (meta.steps as usize, meta.demos as usize);
        if let Some(stats) = &summary.stats {
            if stats.message_count != meta.steps + meta.demos {
                return Err(DatasetErrorKind::Inconsistent(format!(
                    "the statistics count {} messages, the metadata {} steps + {} demonstrations",
                    stats.message_count, meta.steps, meta.demos
                )));
            }
        }
        // Guard the allocations below against absurd counts from a damaged file.
        if n_steps > buf.len() / 64 || n_demos > n_steps {
            return Err(DatasetErrorKind::Inconsistent(format!(
                "the metadata claims {n_steps} steps in {n_demos} demonstrations, impossible in {} bytes",
                buf.len()
            )));
        }
        let mut d = Demos {
            obs: Vec::with_capacity(n_steps * OBS_DIM),
            actions: Vec::with_capacity(n_steps * ACT_DIM),
            rewards: Vec::with_capacity(n_steps),
            next_obs: Vec::with_capacity(n_demos * OBS_DIM),
            demos: Vec::with_capacity(n_demos),
            meta,
        };
        let mut dec = Decoder::default();
        let stream = mcap::MessageStream::new_with_options(buf, mcap::read::Options::ValidateChunkCrcs.into()).map_err(corrupt)?;
        for m in stream {
            let m = m.map_err(corrupt)?;
            match m.channel.topic.as_str() {
                STEP_TOPIC => dec.step(&mut d, &m.data)?,
                END_TOPIC => dec.end(&mut d, &m.data)?,
                other => return Err(DatasetErrorKind::Schema { topic: other.into(), reason: "not part of this format".into() }),
            }
        }
        if dec.open > 0 {
            return Err(DatasetErrorKind::Inconsistent(format!(
                "demonstration {} has {} steps but no `{END_TOPIC}` message",
                d.demos.len(),
                dec.open
            )));
        }
        if d.num_steps() != n_steps || d.num_demos() != n_demos {
            return Err(DatasetErrorKind::Inconsistent(format!(
                "the file holds {} steps in {} demonstrations, its metadata says {n_steps} in {n_demos}",
                d.num_steps(),
                d.num_demos()
            )));
        }
        if d.demos.is_empty() {
            return Err(DatasetErrorKind::Inconsistent("no demonstrations".into()));
        }
        Ok(d)
    }
}

/// Magic bytes, footer and both section CRCs.
fn check_envelope(buf: &[u8]) -> Result<(), DatasetErrorKind> {
    let not_mcap = |reason: &str| DatasetErrorKind::NotMcap { bytes: buf.len(), reason: reason.into() };
    const FOOTER_LEN: usize = 1 + 8 + 8 + 8 + 4;
    const DATA_END_LEN: usize = 1 + 8 + 4;
    let magic = mcap::MAGIC;
    if buf.len() < 2 * magic.len() + FOOTER_LEN + DATA_END_LEN || !buf.starts_with(magic) {
        return Err(not_mcap("no MCAP magic at the start"));
    }
    if !buf.ends_with(magic) {
        return Err(not_mcap("no MCAP magic at the end"));
    }
    let footer_pos = buf.len() - magic.len() - FOOTER_LEN;
    if buf[footer_pos] != op::FOOTER {
        return Err(not_mcap("no footer record before the end magic"));
    }
    let u64_at = |p: usize| u64::from_le_bytes(buf[p..p + 8].try_into().expect("8 bytes"));
    let u32_at = |p: usize| u32::from_le_bytes(buf[p..p + 4].try_into().expect("4 bytes"));
    let summary_start = u64_at(footer_pos + 9) as usize;
    let summary_crc = u32_at(footer_pos + 25);
    if summary_start == 0 || summary_start > footer_pos {
        return Err(DatasetErrorKind::Corrupt(format!("summary start {summary_start} is outside the file")));
    }
    let data_end = summary_start
        .checked_sub(DATA_END_LEN)
        .filter(|&p| p >= magic.len() && buf[p] == op::DATA_END && u64_at(p + 1) == 4)
        .ok_or_else(|| DatasetErrorKind::Corrupt("no data-end record before the summary".into()))?;
    let stored = u32_at(data_end + 9);
    if stored != 0 {
        let computed = crc32(&buf[..data_end]);
        if computed != stored {
            return Err(DatasetErrorKind::Crc { section: "data section", stored, computed });
        }
    }
    if summary_crc != 0 {
        let computed = crc32(&buf[summary_start..footer_pos + 25]);
        if computed != summary_crc {
            return Err(DatasetErrorKind::Crc { section: "summary section", stored: summary_crc, computed });
        }
    }
    Ok(())
}

fn check_channel(ch: &mcap::Channel<'_>, topic: &str, schema_name: &str, schema_text: &str) -> Result<(), DatasetErrorKind> {
    let bad = |reason: String| DatasetErrorKind::Schema { topic: topic.into(), reason };
    if ch.message_encoding != MESSAGE_ENCODING {
        return Err(bad(format!("message encoding {:?}, expected {MESSAGE_ENCODING:?}", ch.message_encoding)));
    }
    let schema = ch.schema.as_ref().ok_or_else(|| bad("has no schema".into()))?;
    if schema.name != schema_name {
        return Err(bad(format!("schema {:?}, expected {schema_name:?}", schema.name)));
    }
    if schema.encoding != SCHEMA_ENCODING {
        return Err(bad(format!("schema encoding {:?}, expected {SCHEMA_ENCODING:?}", schema.encoding)));
    }
    if schema.data.as_ref() != schema_text.as_bytes() {
        return Err(bad(format!("schema {schema_name} has other fields than this format's (version {FORMAT_VERSION})")));
    }
    Ok(())
}

/// Reassembles demonstrations from the message stream, checking the numbering.
#[derive(Default)]
struct Decoder {
    steps_seen: u64,
    ends_seen: u64,
    /// Steps of the demonstration in progress.
    open: usize,
    /// Flags of its last step so far.
    last_flags: (bool, bool),
}

struct Cursor<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl Cursor<'_> {
    fn u32(&mut self) -> u32 {
        let v = u32::from_le_bytes(self.buf[self.pos..self.pos + 4].try_into().expect("length checked"));
        self.pos += 4;
        v
    }
    fn u64(&mut self) -> u64 {
        let v = u64::from_le_bytes(self.buf[self.pos..self.pos + 8].try_into().expect("length checked"));
        self.pos += 8;
        v
    }
    fn u8(&mut self) -> u8 {
        self.pos += 1;
        self.buf[self.pos - 1]
    }
    fn f32s(&mut self, out: &mut Vec<f32>, n: usize) {
        out.extend(self.buf[self.pos..self.pos + 4 * n].chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))));
        self.pos += 4 * n;
    }
}

impl Decoder {
    fn step(&mut self, d: &mut Demos, data: &[u8]) -> Result<(), DatasetErrorKind> {
        let index = self.steps_seen;
        let bad = |reason: String| DatasetErrorKind::Message { topic: STEP_TOPIC, index, reason };
        if data.len() != STEP_MESSAGE_LEN || data[..4] != CDR_LE {
            return Err(bad(format!("{} bytes, expected {STEP_MESSAGE_LEN} of little-endian CDR", data.len())));
        }
        if self.open > 0 && (self.last_flags.0 || self.last_flags.1) {
            return Err(bad("a step follows a step that ended the episode".into()));
        }
        if self.open as u32 >= d.meta.horizon {
            return Err(bad(format!("demonstration {} is longer than the horizon {}", d.demos.len(), d.meta.horizon)));
        }
        if d.rewards.len() as u64 >= d.meta.steps {
            return Err(bad("more steps than the metadata counts".into()));
        }
        let mut c = Cursor { buf: data, pos: 4 };
        let (demo, step) = (c.u32(), c.u32());
        if demo as usize != d.demos.len() || step as usize != self.open {
            return Err(bad(format!("numbered demo {demo} step {step}, expected demo {} step {}", d.demos.len(), self.open)));
        }
        let (o0, a0, r0) = (d.obs.len(), d.actions.len(), d.rewards.len());
        c.f32s(&mut d.obs, OBS_DIM);
        c.f32s(&mut d.actions, ACT_DIM);
        c.f32s(&mut d.rewards, 1);
        let (terminated, truncated) = (c.u8(), c.u8());
        if terminated > 1 || truncated > 1 || (terminated == 1 && truncated == 1) {
            return Err(bad(format!("flags terminated {terminated} truncated {truncated}")));
        }
        let finite = d.obs[o0..].iter().chain(&d.actions[a0..]).chain(&d.rewards[r0..]).all(|v| v.is_finite());
        if !finite {
            return Err(bad("non-finite value".into()));
        }
        self.last_flags = (terminated == 1, truncated == 1);
        self.open += 1;
        self.steps_seen += 1;
        Ok(())
    }

    fn end(&mut self, d: &mut Demos, data: &[u8]) -> Result<(), DatasetErrorKind> {
        let index = self.ends_seen;
        let bad = |reason: String| DatasetErrorKind::Message { topic: END_TOPIC, index, reason };
        if data.len() != END_MESSAGE_LEN || data[..4] != CDR_LE {
            return Err(bad(format!("{} bytes, expected {END_MESSAGE_LEN} of little-endian CDR", data.len())));
        }
        if d.demos.len() as u64 >= d.meta.demos {
            return Err(bad("more demonstrations than the metadata counts".into()));
        }
        let mut c = Cursor { buf: data, pos: 4 };
        let (demo, length) = (c.u32(), c.u32());
        let (source_episode, start_step) = (c.u64(), c.u32());
        if demo as usize != d.demos.len() || length as usize != self.open || length == 0 {
            return Err(bad(format!(
                "demo {demo} of length {length}, expected demo {} with {} steps (at least 1)",
                d.demos.len(),
                self.open
            )));
        }
        let o0 = d.next_obs.len();
        c.f32s(&mut d.next_obs, OBS_DIM);
        if !d.next_obs[o0..].iter().all(|v| v.is_finite()) {
            return Err(bad("non-finite next_observation".into()));
        }
        let raw = c.u8();
        let ending = Ending::from_u8(raw).ok_or_else(|| bad(format!("ending {raw}, expected 0, 1 or 2")))?;
        let (success, lifted) = (c.u8(), c.u8());
        if success > 1 || lifted > 1 {
            return Err(bad(format!("flags success {success} lifted {lifted}")));
        }
        let flags = (ending == Ending::Terminated, ending == Ending::Truncated);
        if flags != self.last_flags {
            return Err(bad(format!("ending {ending:?} disagrees with its last step's flags {:?}", self.last_flags)));
        }
        d.demos.push(DemoInfo {
            first_step: d.rewards.len() - self.open,
            len: self.open,
            source_episode,
            start_step,
            ending,
            success: success == 1,
            lifted: lifted == 1,
        });
        self.open = 0;
        self.last_flags = (false, false);
        self.ends_seen += 1;
        Ok(())
    }
}

/// Streams demonstrations into an MCAP file. See the module docs.
pub struct DemoWriter {
    path: PathBuf,
    tmp: PathBuf,
    writer: Option<Writer<BufWriter<File>>>,
    step_channel: u16,
    end_channel: u16,
    step_ns: u64,
    meta: DemoMeta,
    last_source: Option<u64>,
    buf: Vec<u8>,
}

impl DemoWriter {
    /// Starts `path` (written to a temp file next to it until [`finish`](Self::finish));
    /// `meta`'s counts are ignored and filled in as demonstrations arrive.
    pub fn create(path: &Path, meta: DemoMeta) -> Result<Self, DatasetError> {
        let err = |k: DatasetErrorKind| DatasetError::new(path, k);
        if meta.horizon == 0 {
            return Err(err(DatasetErrorKind::Write("the horizon must be at least 1 step".into())));
        }
        let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        let name = path.file_name().ok_or_else(|| err(DatasetErrorKind::Write("the path has no file name".into())))?;
        let tmp = dir.join(format!(".{}.{}.tmp", name.to_string_lossy(), std::process::id()));
        let file = File::create(&tmp).map_err(|e| err(e.into()))?;
        let mcap_err = |e: mcap::McapError| err(DatasetErrorKind::Write(e.to_string()));
        let mut writer = WriteOptions::new()
            .profile(PROFILE)
            .library(concat!("liftrl ", env!("CARGO_PKG_VERSION")))
            .compression(Some(Compression::Lz4))
            .chunk_size(Some(4 << 20))
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(mcap_err)?;
        let mut channel = |topic: &str, name: &str, text: &str| -> Result<u16, DatasetError> {
            let sid = writer.add_schema(name, SCHEMA_ENCODING, text.as_bytes()).map_err(mcap_err)?;
            writer.add_channel(sid, topic, MESSAGE_ENCODING, &BTreeMap::new()).map_err(mcap_err)
        };
        let step_channel = channel(STEP_TOPIC, STEP_SCHEMA_NAME, STEP_SCHEMA)?;
        let end_channel = channel(END_TOPIC, END_SCHEMA_NAME, END_SCHEMA)?;
        let step_ns = (f64::from(meta.env.physics_dt) * f64::from(meta.env.decimation) * 1e9).round() as u64;
        let meta = DemoMeta {
            format_version: FORMAT_VERSION,
            demos: 0,
            steps: 0,
            source_episodes: 0,
            synthetic_from: None,
            augment: None,
            ..meta
        };
        Ok(Self {
            path: path.to_path_buf(),
            tmp,
            writer: Some(writer),
            step_channel,
            end_channel,
            step_ns,
            meta,
            last_source: None,
            buf: Vec::with_capacity(STEP_MESSAGE_LEN.max(END_MESSAGE_LEN)),
        })
    }

    /// Demonstrations written so far.
    pub fn demos(&self) -> u64 {
        self.meta.demos
    }

    /// Control steps written so far.
    pub fn steps(&self) -> u64 {
        self.meta.steps
    }

    /// Marks every demonstration written from now on as synthetic, with `provenance` (JSON)
    /// as the `augment` metadata. Once only.
    pub fn begin_synthetic(&mut self, provenance: String) {
        assert!(self.meta.synthetic_from.is_none(), "begin_synthetic is called once");
        self.meta.synthetic_from = Some(self.meta.demos);
        self.meta.augment = Some(provenance);
    }

    /// Replaces the `augment` provenance (e.g. with the final counts) before [`finish`](Self::finish).
    pub fn set_augment(&mut self, provenance: String) {
        self.meta.augment = Some(provenance);
    }

    /// Appends one demonstration (its steps, then its end record).
    pub fn write_demo(&mut self, demo: &DemoRef<'_>) -> Result<(), DatasetError> {
        let path = self.path.clone();
        demo.check(self.meta.horizon)
            .map_err(|reason| DatasetError::new(&path, DatasetErrorKind::BadDemo { demo: self.meta.demos, reason }))?;
        let writer = self.writer.as_mut().expect("a writer until finish");
        let wr = |e: mcap::McapError| DatasetError::new(&path, DatasetErrorKind::Write(e.to_string()));
        let n = demo.len();
        let id = self.meta.demos as u32;
        let mut t = self.meta.steps * self.step_ns;
        for s in 0..n {
            let b = &mut self.buf;
            b.clear();
            b.extend_from_slice(&CDR_LE);
            b.extend_from_slice(&id.to_le_bytes());
            b.extend_from_slice(&(s as u32).to_le_bytes());
            for v in &demo.obs[s * OBS_DIM..(s + 1) * OBS_DIM] {
                b.extend_from_slice(&v.to_le_bytes());
            }
            for v in &demo.actions[s * ACT_DIM..(s + 1) * ACT_DIM] {
                b.extend_from_slice(&v.to_le_bytes());
            }
            b.extend_from_slice(&demo.rewards[s].to_le_bytes());
            let last = s + 1 == n;
            b.push(u8::from(last && demo.ending == Ending::Terminated));
            b.push(u8::from(last && demo.ending == Ending::Truncated));
            debug_assert_eq!(b.len(), STEP_MESSAGE_LEN);
            t = (self.meta.steps + s as u64) * self.step_ns;
            let header = MessageHeader {
                channel_id: self.step_channel,
                sequence: (self.meta.steps + s as u64) as u32,
                log_time: t,
                publish_time: t,
            };
            writer.write_to_known_channel(&header, b).map_err(wr)?;
        }
        let b = &mut self.buf;
        b.clear();
        b.extend_from_slice(&CDR_LE);
        b.extend_from_slice(&id.to_le_bytes());
        b.extend_from_slice(&(n as u32).to_le_bytes());
        b.extend_from_slice(&demo.source_episode.to_le_bytes());
        b.extend_from_slice(&demo.start_step.to_le_bytes());
        for v in demo.next_obs {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.push(demo.ending as u8);
        b.push(u8::from(demo.success));
        b.push(u8::from(demo.lifted));
        debug_assert_eq!(b.len(), END_MESSAGE_LEN);
        let header = MessageHeader { channel_id: self.end_channel, sequence: id, log_time: t, publish_time: t };
        writer.write_to_known_channel(&header, b).map_err(wr)?;
        self.meta.demos += 1;
        self.meta.steps += n as u64;
        if self.last_source != Some(demo.source_episode) {
            self.meta.source_episodes += 1;
            self.last_source = Some(demo.source_episode);
        }
        Ok(())
    }

    /// Writes the metadata and the summary, fsyncs, and renames the file into place. Returns the
    /// final metadata (with the counts).
    pub fn finish(mut self) -> Result<DemoMeta, DatasetError> {
        let path = self.path.clone();
        let wr = |e: mcap::McapError| DatasetError::new(&path, DatasetErrorKind::Write(e.to_string()));
        let mut writer = self.writer.take().expect("a writer until finish");
        let record = self.meta.to_record().map_err(|k| DatasetError::new(&path, k))?;
        writer.write_metadata(&record).map_err(wr)?;
        writer.finish().map_err(wr)?;
        let io = |e: std::io::Error| DatasetError::new(&path, e);
        let file = writer.into_inner().into_inner().map_err(|e| io(e.into_error()))?;
        file.sync_all().map_err(io)?;
        drop(file);
        std::fs::rename(&self.tmp, &self.path).map_err(io)?;
        Ok(self.meta.clone())
    }
}

impl Drop for DemoWriter {
    fn drop(&mut self) {
        // Not finished (an error on the way): leave nothing behind.
        if self.writer.is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// CRC-32 (IEEE 802.3, reflected, as MCAP uses).
fn crc32(bytes: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut t = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
                k += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    };
    let mut c = !0u32;
    for &b in bytes {
        c = TABLE[((c ^ b as u32) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}

/// The chunk-level transitions of a dataset for one chunk length (see the module docs).
///
/// Per sample (struct of arrays, `N` samples): the global index of its first step, where its
/// next observation is, its discounted chunk reward and its end flags.
#[derive(Clone, Debug)]
pub struct ChunkSamples {
    k: usize,
    gamma: f32,
    /// `[N]`: global step index of a_t (the chunk's actions are steps `start .. start + k`).
    start: Vec<u32>,
    /// `[N]`: where s' is: `< num_steps` → `obs[next]`; otherwise `next_obs[next − num_steps]`.
    next: Vec<u32>,
    /// `[N]`: `R = Σⱼ γʲ r_{t+j}`, j < k.
    reward: Vec<f32>,
    /// `[N]`: the chunk's last step ended the episode by failure.
    terminated: Vec<u8>,
    /// `[N]`: the chunk's last step ended the episode by time-out.
    truncated: Vec<u8>,
    num_steps: usize,
}

impl ChunkSamples {
    /// Every chunk of `k` steps that lies inside a demonstration; with `only_success`, only from
    /// demonstrations whose source episode succeeded.
    pub fn new(demos: &Demos, k: usize, gamma: f32, only_success: bool) -> Self {
        assert!(k >= 1, "chunks have at least one action");
        let num_steps = demos.num_steps();
        let mut s = Self {
            k,
            gamma,
            start: Vec::new(),
            next: Vec::new(),
            reward: Vec::new(),
            terminated: Vec::new(),
            truncated: Vec::new(),
            num_steps,
        };
        for (i, d) in demos.demos.iter().enumerate() {
            if (only_success && !d.success) || d.len < k {
                continue;
            }
            for t in 0..=d.len - k {
                let g = d.first_step + t;
                let mut r = 0.0f32;
                let mut disc = 1.0f32;
                for j in 0..k {
                    r += disc * demos.rewards[g + j];
                    disc *= gamma;
                }
                let at_end = t + k == d.len;
                s.start.push(g as u32);
                s.next.push(if at_end { (num_steps + i) as u32 } else { (g + k) as u32 });
                s.reward.push(r);
                s.terminated.push(u8::from(at_end && d.ending == Ending::Terminated));
                s.truncated.push(u8::from(at_end && d.ending == Ending::Truncated));
            }
        }
        s
    }

    /// Samples.
    pub fn len(&self) -> usize {
        self.start.len()
    }

    /// No samples (every demonstration shorter than k).
    pub fn is_empty(&self) -> bool {
        self.start.is_empty()
    }

    /// The chunk length.
    pub fn chunk_len(&self) -> usize {
        self.k
    }

    /// The per-step discount the chunk rewards were summed with.
    pub fn gamma(&self) -> f32 {
        self.gamma
    }

    /// Copies samples `idx` of `demos` (the dataset this index was built from) into `out`
    /// (rows `0..idx.len()`); `out` must have room for them. Allocates nothing.
    pub fn gather(&self, demos: &Demos, idx: &[u32], out: &mut ChunkBatch) {
        assert!(idx.len() <= out.capacity(), "batch of {} > capacity {}", idx.len(), out.capacity());
        assert_eq!(out.k, self.k, "batch built for another chunk length");
        let ka = self.k * ACT_DIM;
        for (j, &i) in idx.iter().enumerate() {
            let i = i as usize;
            let g = self.start[i] as usize;
            out.obs[j * OBS_DIM..(j + 1) * OBS_DIM].copy_from_slice(&demos.obs[g * OBS_DIM..(g + 1) * OBS_DIM]);
            out.actions[j * ka..(j + 1) * ka].copy_from_slice(&demos.actions[g * ACT_DIM..g * ACT_DIM + ka]);
            let nx = self.next[i] as usize;
            let src = if nx < self.num_steps {
                &demos.obs[nx * OBS_DIM..(nx + 1) * OBS_DIM]
            } else {
                let d = nx - self.num_steps;
                &demos.next_obs[d * OBS_DIM..(d + 1) * OBS_DIM]
            };
            out.next_obs[j * OBS_DIM..(j + 1) * OBS_DIM].copy_from_slice(src);
            out.reward[j] = self.reward[i];
            out.terminated[j] = f32::from(self.terminated[i]);
            out.truncated[j] = f32::from(self.truncated[i]);
        }
        out.len = idx.len();
    }
}

/// A minibatch of chunk-level transitions, sized once (`B` = capacity, rows `0..len` valid).
#[derive(Clone, Debug)]
pub struct ChunkBatch {
    k: usize,
    /// Valid rows.
    pub len: usize,
    /// `[B, 36]`: s.
    pub obs: Vec<f32>,
    /// `[B, k, 8]`: A.
    pub actions: Vec<f32>,
    /// `[B]`: R (raw env reward units).
    pub reward: Vec<f32>,
    /// `[B, 36]`: s'.
    pub next_obs: Vec<f32>,
    /// `[B]`: 1 where the chunk's last step ended the episode by failure.
    pub terminated: Vec<f32>,
    /// `[B]`: 1 where it ended by time-out.
    pub truncated: Vec<f32>,
}

impl ChunkBatch {
    /// Room for `capacity` samples of chunk length `k`.
    pub fn new(capacity: usize, k: usize) -> Self {
        Self {
            k,
            len: 0,
            obs: vec![0.0; capacity * OBS_DIM],
            actions: vec![0.0; capacity * k * ACT_DIM],
            reward: vec![0.0; capacity],
            next_obs: vec![0.0; capacity * OBS_DIM],
            terminated: vec![0.0; capacity],
            truncated: vec![0.0; capacity],
        }
    }

    /// Largest batch.
    pub fn capacity(&self) -> usize {
        self.reward.len()
    }

    /// The chunk length.
    pub fn chunk_len(&self) -> usize {
        self.k
    }

    /// The valid rows of `obs`.
    pub fn obs(&self) -> &[f32] {
        &self.obs[..self.len * OBS_DIM]
    }

    /// The valid rows of `actions`.
    pub fn actions(&self) -> &[f32] {
        &self.actions[..self.len * self.k * ACT_DIM]
    }

    /// The valid rows of `next_obs`.
    pub fn next_obs(&self) -> &[f32] {
        &self.next_obs[..self.len * OBS_DIM]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmpdir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("liftrl-dataset-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// Two demonstrations: a 3-step cut window and a 2-step one that ends by time-out.
    fn sample() -> Demos {
        let obs: Vec<f32> = (0..5 * OBS_DIM).map(|i| i as f32 * 0.25 - 3.0).collect();
        let actions: Vec<f32> = (0..5 * ACT_DIM).map(|i| (i as f32 * 0.37).sin()).collect();
        Demos {
            meta: DemoMeta { demos: 2, steps: 5, source_episodes: 1, expert_noise: 0.1, seed: 9, ..DemoMeta::new(3, EnvConfig::default()) },
            obs,
            actions,
            rewards: vec![1.0, 2.0, 3.0, 4.0, 5.0],
            next_obs: (0..2 * OBS_DIM).map(|i| -(i as f32)).collect(),
            demos: vec![
                DemoInfo { first_step: 0, len: 3, source_episode: 4, start_step: 0, ending: Ending::Cut, success: true, lifted: true },
                DemoInfo {
                    first_step: 3,
                    len: 2,
                    source_episode: 4,
                    start_step: 3,
                    ending: Ending::Truncated,
                    success: true,
                    lifted: true,
                },
            ],
        }
    }

    fn write(d: &Demos, path: &Path) {
        let mut w = DemoWriter::create(path, d.meta.clone()).unwrap();
        for i in 0..d.num_demos() {
            w.write_demo(&d.demo(i)).unwrap();
        }
        let meta = w.finish().unwrap();
        assert_eq!(meta, d.meta);
    }

    #[test]
    fn crc32_matches_the_standard_check_value() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    }

    #[test]
    fn message_sizes_match_the_schemas() {
        assert_eq!(STEP_MESSAGE_LEN, 194);
        assert_eq!(END_MESSAGE_LEN, 171);
    }

    #[test]
    fn round_trip_and_chunk_samples() {
        let dir = tmpdir("rt");
        let path = dir.join("d.mcap");
        let d = sample();
        write(&d, &path);
        let back = Demos::read(&path).unwrap();
        assert_eq!(back, d);
        // k = 2, γ = 0.5: demo 0 gives t = 0, 1; demo 1 gives t = 0 (ends the episode).
        let s = ChunkSamples::new(&back, 2, 0.5, false);
        assert_eq!(s.len(), 3);
        let mut b = ChunkBatch::new(3, 2);
        s.gather(&back, &[0, 1, 2], &mut b);
        assert_eq!(b.reward, vec![1.0 + 0.5 * 2.0, 2.0 + 0.5 * 3.0, 4.0 + 0.5 * 5.0]);
        assert_eq!(&b.next_obs[..OBS_DIM], &d.obs[2 * OBS_DIM..3 * OBS_DIM]);
        assert_eq!(&b.next_obs[OBS_DIM..2 * OBS_DIM], &d.next_obs[..OBS_DIM], "t + k = length: the stored next observation");
        assert_eq!((b.truncated.clone(), b.terminated.clone()), (vec![0.0, 0.0, 1.0], vec![0.0; 3]));
        assert_eq!(&b.actions[2 * 16..3 * 16], &d.actions[3 * ACT_DIM..5 * ACT_DIM]);
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn damaged_files_are_refused() {
        let dir = tmpdir("bad");
        let path = dir.join("d.mcap");
        write(&sample(), &path);
        let good = std::fs::read(&path).unwrap();
        for cut in [10, good.len() / 2, good.len() - 1] {
            let e = Demos::decode(&good[..cut]).unwrap_err().to_string();
            assert!(e.contains("truncated") || e.contains("corrupt"), "cut at {cut}: {e}");
        }
        for pos in [60, good.len() / 3, good.len() / 2, good.len() - 40] {
            let mut bad = good.clone();
            bad[pos] ^= 0x5a;
            assert!(Demos::decode(&bad).is_err(), "a flipped byte at {pos} was accepted");
        }
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn the_writer_refuses_bad_shapes_and_leaves_nothing() {
        let dir = tmpdir("shape");
        let path = dir.join("d.mcap");
        let mut w = DemoWriter::create(&path, DemoMeta::new(2, EnvConfig::default())).unwrap();
        let d = sample();
        let e = w.write_demo(&d.demo(0)).unwrap_err().to_string();
        assert!(e.contains("longer than the horizon") && e.contains("d.mcap"), "{e}");
        drop(w);
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0, "an unfinished writer left a file");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
