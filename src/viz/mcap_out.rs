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

use std::collections::BTreeMap;
use std::io::Cursor;

use anyhow::Context;
use mcap::records::{MessageHeader, Metadata};
use mcap::{Compression, WriteOptions};
use shared::env_config::EnvConfig;

use super::episode::Episode;
use super::foxglove;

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
pub fn step_ns(cfg: &EnvConfig) -> u64 {
    (f64::from(cfg.physics_dt) * f64::from(cfg.decimation) * 1e9).round() as u64
}

/// Encodes `episodes` as an MCAP file in memory. See the module docs.
pub fn encode(episodes: &[Episode], cfg: &EnvConfig, info: &RecordingInfo) -> anyhow::Result<Vec<u8>> {
    write(episodes, cfg, info).context("encoding the MCAP recording")
}

fn write(episodes: &[Episode], cfg: &EnvConfig, info: &RecordingInfo) -> anyhow::Result<Vec<u8>> {
    let mut w = WriteOptions::new()
        .compression(Some(Compression::Lz4))
        .library(concat!("liftrl ", env!("CARGO_PKG_VERSION")))
        .create(Cursor::new(Vec::new()))?;
    let no_meta = BTreeMap::new();
    let scene_schema = w.add_schema("foxglove.SceneUpdate", "jsonschema", foxglove::SCENE_UPDATE_SCHEMA.as_bytes())?;
    let tf_schema = w.add_schema("foxglove.FrameTransforms", "jsonschema", foxglove::FRAME_TRANSFORMS_SCHEMA.as_bytes())?;
    let step_schema = w.add_schema("liftrl.Step", "jsonschema", foxglove::STEP_SCHEMA.as_bytes())?;
    let scene = w.add_channel(scene_schema, SCENE_TOPIC, "json", &no_meta)?;
    let tf = w.add_channel(tf_schema, TF_TOPIC, "json", &no_meta)?;
    let step = w.add_channel(step_schema, STEP_TOPIC, "json", &no_meta)?;
    w.write_metadata(&Metadata {
        name: "liftrl.recording".into(),
        metadata: BTreeMap::from([
            ("policy".into(), info.policy.clone()),
            ("action_choice".into(), info.action_choice.clone()),
            ("seed".into(), info.seed.to_string()),
            ("episodes".into(), episodes.len().to_string()),
            ("control_dt_ns".into(), step_ns(cfg).to_string()),
            ("env_config".into(), serde_json::to_string(cfg)?),
        ]),
    })?;

    let dt = step_ns(cfg);
    let mut sequence = 0u32;
    for (e, episode) in episodes.iter().enumerate() {
        for f in &episode.frames {
            let ns = u64::from(sequence) * dt;
            let header = |channel_id| MessageHeader { channel_id, sequence, log_time: ns, publish_time: ns };
            w.write_to_known_channel(&header(scene), &foxglove::scene_update(&f.scene, cfg, ns)?)?;
            w.write_to_known_channel(&header(tf), &foxglove::frame_transforms(&f.scene, ns)?)?;
            w.write_to_known_channel(&header(step), &foxglove::step(e, f, dt)?)?;
            sequence += 1;
        }
    }
    w.finish()?;
    Ok(w.into_inner().into_inner())
}
