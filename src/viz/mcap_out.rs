//! Episodes as one MCAP file that opens in Foxglove's 3-D panel with no setup.
//!
//! | topic    | schema (`jsonschema`)      | message (`json`)                                   |
//! |----------|----------------------------|----------------------------------------------------|
//! | `/scene` | `foxglove.SceneUpdate`     | every link, the cube, the table and the goal as shapes |
//! | `/tf`    | `foxglove.FrameTransforms` | every object's world pose, child of `world`        |
//! | `/step`  | `liftrl.Step`              | observation, TCP, action, reward and terms, flags  |
//!
//! Each topic has one message per control step (see [`super::episode`] for what a step holds),
//! all three at the same log time: the simulated time, `physics_dt · decimation` (0.02 s) per
//! step, from 0 for the first step of the first episode. Episodes follow each other without a
//! gap, so log times increase strictly along every topic. Message timestamps inside the JSON
//! equal the log time. Chunks are lz4-compressed. A `liftrl.recording` metadata record names the
//! policy, the seed, the episode count and the env config.
//!
//! [`McapRecording`] streams: frames go to disk as they are played, so the memory a recording
//! needs does not grow with its length.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek};
use std::path::{Path, PathBuf};

use anyhow::Context;
use mcap::records::{MessageHeader, Metadata};
use mcap::{Compression, WriteOptions, Writer};
use shared::env_config::EnvConfig;

use super::episode::Frame;
use super::foxglove;
use super::output::PendingFile;

/// The scene topic.
pub const SCENE_TOPIC: &str = "/scene";
/// The transforms topic.
pub const TF_TOPIC: &str = "/tf";
/// The per-step data topic.
pub const STEP_TOPIC: &str = "/step";

/// What a recording was made from, for its metadata record.
#[derive(Clone, Debug)]
pub struct RecordingInfo {
    /// The policy, as named on the command line (`random`, `expert` or the checkpoint path).
    pub policy: String,
    /// `sample` or `mean` for a checkpoint; empty otherwise.
    pub action_choice: String,
    /// The recording's seed.
    pub seed: u64,
}

/// One control step in nanoseconds.
fn step_ns(cfg: &EnvConfig) -> u64 {
    (f64::from(cfg.physics_dt) * f64::from(cfg.decimation) * 1e9).round() as u64
}

/// An MCAP file being written: frames stream into a temp file next to the destination, which
/// [`finish`](Self::finish) completes and renames into place. Dropped unfinished (an error on
/// the way), it leaves nothing behind.
pub struct McapRecording {
    writer: Writer<BufWriter<File>>,
    pending: PendingFile,
    path: PathBuf,
    cfg: EnvConfig,
    info: RecordingInfo,
    channels: [u16; 3],
    step_ns: u64,
    /// Frames written so far (= the next message's sequence number).
    frames: u32,
    episodes: usize,
}

impl McapRecording {
    /// Starts the file at `path`: header, schemas, channels.
    pub fn create(path: &Path, cfg: &EnvConfig, info: RecordingInfo) -> anyhow::Result<Self> {
        let (pending, file) = PendingFile::create(path)?;
        let context = || format!("cannot write the MCAP file `{}`", path.display());
        let mut writer = WriteOptions::new()
            .compression(Some(Compression::Lz4))
            .library(concat!("liftrl ", env!("CARGO_PKG_VERSION")))
            .create(file)
            .with_context(context)?;
        let mut channel = |topic: &str, schema: &str, data: &str| -> anyhow::Result<u16> {
            let id = writer.add_schema(schema, "jsonschema", data.as_bytes()).with_context(context)?;
            writer.add_channel(id, topic, "json", &BTreeMap::new()).with_context(context)
        };
        let channels = [
            channel(SCENE_TOPIC, "foxglove.SceneUpdate", foxglove::SCENE_UPDATE_SCHEMA)?,
            channel(TF_TOPIC, "foxglove.FrameTransforms", foxglove::FRAME_TRANSFORMS_SCHEMA)?,
            channel(STEP_TOPIC, "liftrl.Step", foxglove::STEP_SCHEMA)?,
        ];
        Ok(Self {
            writer,
            pending,
            path: path.to_path_buf(),
            cfg: cfg.clone(),
            info,
            channels,
            step_ns: step_ns(cfg),
            frames: 0,
            episodes: 0,
        })
    }

    /// Appends frame `f` of episode `episode` (0-based, episodes in order) on every topic.
    pub fn write_frame(&mut self, episode: usize, f: &Frame) -> anyhow::Result<()> {
        let ns = u64::from(self.frames) * self.step_ns;
        let [scene, tf, step] = self.channels;
        let messages = [
            (scene, foxglove::scene_update(&f.scene, &self.cfg, ns)?),
            (tf, foxglove::frame_transforms(&f.scene, ns)?),
            (step, foxglove::step(episode, f, self.step_ns)?),
        ];
        for (channel_id, data) in messages {
            let header = MessageHeader { channel_id, sequence: self.frames, log_time: ns, publish_time: ns };
            self.writer
                .write_to_known_channel(&header, &data)
                .with_context(|| format!("cannot write the MCAP file `{}`", self.path.display()))?;
        }
        self.frames += 1;
        self.episodes = self.episodes.max(episode + 1);
        Ok(())
    }

    /// Writes the metadata record and the summary, and moves the file into place. Returns its
    /// size in bytes.
    pub fn finish(mut self) -> anyhow::Result<u64> {
        let context = || format!("cannot write the MCAP file `{}`", self.path.display());
        let metadata = Metadata {
            name: "liftrl.recording".into(),
            metadata: BTreeMap::from([
                ("policy".into(), self.info.policy.clone()),
                ("action_choice".into(), self.info.action_choice.clone()),
                ("seed".into(), self.info.seed.to_string()),
                ("episodes".into(), self.episodes.to_string()),
                ("control_dt_ns".into(), self.step_ns.to_string()),
                ("env_config".into(), serde_json::to_string(&self.cfg)?),
            ]),
        };
        self.writer.write_metadata(&metadata).with_context(context)?;
        self.writer.finish().with_context(context)?;
        let mut file = self.writer.into_inner();
        let size = file.stream_position().with_context(context)?;
        self.pending.commit(file)?;
        Ok(size)
    }
}
