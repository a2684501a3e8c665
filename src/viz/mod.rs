//! Seeing the robot: episodes recorded as MCAP for Foxglove, and as a PNG filmstrip.
//!
//! Brief overview, in the order the data flows:
//!
//! - [`policy`]: [`PolicySpec`] (`random`, `expert` or a checkpoint path) and the loaded
//!   [`Policy`] that acts one control step at a time.
//! - [`episode`]: [`episode::play`] runs episodes in one env and keeps a [`episode::Frame`] per
//!   control step — scene snapshot, observation, TCP, action, reward and terms, how it ended.
//! - [`foxglove`]: the JSON messages (`foxglove.SceneUpdate`, `foxglove.FrameTransforms`,
//!   `liftrl.Step`) and their embedded schemas (`schemas/`); [`mcap_out`] puts them in an MCAP
//!   file, one message per topic per step, log time = simulated time.
//! - [`filmstrip`]: one episode as a row of side and top views, as PNG.
//! - [`geom`]: quaternion helpers on snapshot poses.
//!
//! `liftrl record` and `liftrl render` are thin wrappers; [`record_checkpoint`] is what
//! `liftrl train --record-every N` calls. Every output is built in memory and written atomically
//! (temp file + rename) only once everything succeeded: on any error nothing is written.

pub mod episode;
pub mod filmstrip;
pub mod foxglove;
pub mod geom;
pub mod mcap_out;
pub mod policy;

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Context};
use shared::config::RunConfig;
use shared::env_config::EnvConfig;
use simworker::robot::RobotModel;

pub use policy::{ActionChoice, Policy, PolicySpec};

use episode::Episode;
use mcap_out::RecordingInfo;

/// Plays `count` episodes of `spec` in env 0 of a batch seeded with `seed`.
///
/// The checkpoint (if any) is loaded and validated before the first step.
pub fn play(spec: &PolicySpec, choice: ActionChoice, cfg: &EnvConfig, seed: u64, count: usize) -> anyhow::Result<Vec<Episode>> {
    if count == 0 {
        bail!("nothing to record: the episode count must be at least 1");
    }
    cfg.validate().context("invalid env config")?;
    let robot = Arc::new(RobotModel::embedded().context("loading the robot")?);
    let mut policy = Policy::load(spec, cfg, &robot, seed, choice)?;
    episode::play(cfg, robot, &mut policy, seed, count)
}

/// The recording's metadata for `spec`.
pub fn recording_info(spec: &PolicySpec, choice: ActionChoice, seed: u64) -> RecordingInfo {
    let action_choice = match (spec, choice) {
        (PolicySpec::Checkpoint(_), ActionChoice::Sample) => "sample",
        (PolicySpec::Checkpoint(_), ActionChoice::Mean) => "mean",
        _ => "",
    };
    RecordingInfo { policy: spec.to_string(), action_choice: action_choice.into(), seed }
}

/// The filmstrip's title line.
pub fn filmstrip_title(spec: &PolicySpec, choice: ActionChoice, seed: u64) -> String {
    let info = recording_info(spec, choice, seed);
    let name = match spec {
        PolicySpec::Checkpoint(p) => p.file_name().map_or_else(|| info.policy.clone(), |n| n.to_string_lossy().into_owned()),
        _ => info.policy.clone(),
    };
    match info.action_choice.as_str() {
        "" => format!("policy {name}, seed {seed}"),
        choice => format!("policy {name} ({choice} action), seed {seed}"),
    }
}

/// Records one evaluation episode of a checkpoint with the mean action into `mcap_out` (MCAP
/// for Foxglove) and `png_out` (filmstrip): what `liftrl train --record-every N` does every N
/// iterations.
///
/// The episode is env 0 of a batch seeded with `seed` under `env_cfg`; rewards use the
/// curriculum's initial weights. Both files are written atomically, and only once both are
/// encoded; if writing the second fails the first is removed, so on any error neither file is
/// left behind (a file that existed before may have been replaced). Errors name the checkpoint
/// or the output path.
// `train --record-every` is its caller; until that is wired only the tests call it.
#[cfg_attr(not(test), allow(dead_code))]
pub fn record_checkpoint(checkpoint: &Path, env_cfg: &EnvConfig, seed: u64, mcap_out: &Path, png_out: &Path) -> anyhow::Result<()> {
    check_output(mcap_out)?;
    check_output(png_out)?;
    let spec = PolicySpec::Checkpoint(checkpoint.to_path_buf());
    let episodes = play(&spec, ActionChoice::Mean, env_cfg, seed, 1)?;
    let mcap = mcap_out::encode(&episodes, env_cfg, &recording_info(&spec, ActionChoice::Mean, seed))?;
    let png = filmstrip::render(&episodes[0], env_cfg, &filmstrip_title(&spec, ActionChoice::Mean, seed))?;
    write_output(mcap_out, &mcap)?;
    if let Err(e) = write_output(png_out, &png) {
        let _ = std::fs::remove_file(mcap_out);
        return Err(e);
    }
    Ok(())
}

/// The task config: the built-in default, or the `[env]` table of a run config file (a run's
/// `config.toml`).
pub fn env_config(run_config: Option<&Path>) -> anyhow::Result<EnvConfig> {
    match run_config {
        None => Ok(EnvConfig::default()),
        Some(p) => Ok(RunConfig::load(p).with_context(|| format!("cannot read the run config `{}`", p.display()))?.env),
    }
}

/// Fails unless `path` can be created: its folder exists and it is not itself a folder. Run it
/// before any work, so a typo in the path fails at once.
pub fn check_output(path: &Path) -> anyhow::Result<()> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    if !dir.is_dir() {
        bail!("cannot write `{}`: the folder `{}` does not exist", path.display(), dir.display());
    }
    if path.is_dir() {
        bail!("cannot write `{}`: it is a folder; give a file name", path.display());
    }
    Ok(())
}

/// Writes `bytes` to `path` atomically (temp file in the same folder, then rename).
pub fn write_output(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    shared::fsutil::write_atomic(path, bytes).with_context(|| format!("cannot write `{}`", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::nn::{checkpoint, ActorCritic, ModelConfig};

    fn short_task() -> EnvConfig {
        EnvConfig { episode_length_s: 0.4, ..EnvConfig::default() } // 20 control steps
    }

    #[test]
    fn record_checkpoint_writes_both_files() {
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("iter_000010.safetensors");
        checkpoint::save(&ck, &ActorCritic::new(ModelConfig::preset("small", 4).unwrap(), 1).unwrap(), None).unwrap();
        let (mcap, png) = (dir.path().join("iter_000010.mcap"), dir.path().join("iter_000010.png"));
        record_checkpoint(&ck, &short_task(), 4, &mcap, &png).unwrap();
        let bytes = std::fs::read(&mcap).unwrap();
        let steps = mcap::MessageStream::new(&bytes).unwrap().filter(|m| m.as_ref().unwrap().channel.topic == "/step").count();
        assert_eq!(steps, 20);
        assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
    }

    #[test]
    fn record_checkpoint_writes_nothing_on_error() {
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("missing.safetensors");
        let (mcap, png) = (dir.path().join("a.mcap"), dir.path().join("a.png"));
        let err = record_checkpoint(&ck, &short_task(), 4, &mcap, &png).unwrap_err();
        assert!(format!("{err:#}").contains("missing.safetensors"), "{err:#}");
        let err = record_checkpoint(&ck, &short_task(), 4, &mcap, &dir.path().join("no/dir/a.png")).unwrap_err();
        assert!(format!("{err:#}").contains("does not exist"), "{err:#}");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }
}
