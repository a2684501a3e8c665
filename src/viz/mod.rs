//! Seeing the robot: episodes recorded as MCAP for Foxglove, and as a PNG filmstrip.
//!
//! Brief overview, in the order the data flows:
//!
//! - [`policy`]: [`PolicySpec`] (`random`, `expert` or a checkpoint path) and the loaded
//!   [`policy::Policy`] that acts one control step at a time.
//! - [`episode`]: a [`Player`] runs episodes in one env and hands out an [`episode::Frame`] per
//!   control step — scene snapshot, observation, TCP, action, reward and terms, how it ended.
//! - [`foxglove`]: the JSON messages (`foxglove.SceneUpdate`, `foxglove.FrameTransforms`,
//!   `liftrl.Step`) and their embedded schemas (`schemas/`); [`mcap_out`] puts them in an MCAP
//!   file, one message per topic per step, log time = simulated time.
//! - [`filmstrip`]: one episode as a row of side and top views, as PNG; [`video`]: the same
//!   views as an animated GIF or an MP4.
//! - [`geom`]: quaternion helpers on snapshot poses; [`output`]: files written atomically.
//!
//! `liftrl record` and `liftrl render` are thin wrappers; [`record_checkpoint`] is what
//! `liftrl train --record-every N` calls. Inputs (config, checkpoint, output folders) are checked
//! before the first step, and every output is written to a temp file that is renamed into place
//! only once it is complete: on any error nothing is written.

pub mod chart;
pub mod episode;
pub mod filmstrip;
pub mod foxglove;
pub mod geom;
pub mod mcap_out;
pub mod output;
pub mod policy;
pub mod video;

use std::path::Path;

use anyhow::Context;
use shared::config::RunConfig;
use shared::env_config::EnvConfig;

pub use episode::Player;
pub use policy::{ActionChoice, PolicySpec};

use mcap_out::{McapRecording, RecordingInfo};

/// Frames per second of the GIFs `train --record-every` writes.
pub const RECORDING_FPS: f32 = 25.0;

/// Records one evaluation episode of a checkpoint with the mean action into `<stem>.mcap`
/// (MCAP for Foxglove), `<stem>.png` (filmstrip) and `<stem>.gif` (video at
/// [`RECORDING_FPS`]): what `liftrl train --record-every N` does every N iterations.
///
/// The episode is env 0 of a batch seeded with `seed` under `env_cfg`; rewards use the
/// curriculum's initial weights. The files are written atomically; if anything fails none is
/// left behind (a file that already existed at a path may have been replaced when the failure
/// comes after its rename). Errors name the checkpoint or the output path.
pub fn record_checkpoint(checkpoint: &Path, env_cfg: &EnvConfig, seed: u64, stem: &Path) -> anyhow::Result<()> {
    let (mcap_out, png_out, gif_out) = (stem.with_extension("mcap"), stem.with_extension("png"), stem.with_extension("gif"));
    let (mcap_out, png_out, gif_out) = (mcap_out.as_path(), png_out.as_path(), gif_out.as_path());
    for p in [mcap_out, png_out, gif_out] {
        output::check(p)?;
    }
    let spec = PolicySpec::Checkpoint(checkpoint.to_path_buf());
    let choice = ActionChoice::Mean;
    let mut player = Player::new(env_cfg, &spec, choice, seed)?;
    let mut mcap = McapRecording::create(mcap_out, env_cfg, recording_info(&spec, choice, seed))?;
    let mut frames = Vec::new();
    let end = player.play_episode(|f| {
        mcap.write_frame(0, f)?;
        frames.push(f.clone());
        Ok(())
    })?;
    let episode = episode::Episode { frames, end };
    let title = title(&spec, choice, seed);
    let png = filmstrip::render(&episode, env_cfg, &title)?;
    let gif = video::render_gif(&episode, env_cfg, &title, RECORDING_FPS)?;
    mcap.finish()?;
    let written = output::write(png_out, &png).and_then(|()| output::write(gif_out, &gif.bytes));
    if written.is_err() {
        for p in [mcap_out, png_out] {
            let _ = std::fs::remove_file(p);
        }
    }
    written
}

/// The metadata of a recording of `spec`.
pub fn recording_info(spec: &PolicySpec, choice: ActionChoice, seed: u64) -> RecordingInfo {
    RecordingInfo { policy: spec.to_string(), action_choice: choice_name(spec, choice).into(), seed }
}

/// The filmstrip's title: the policy (a checkpoint by its file name), how it acts, the seed.
pub fn title(spec: &PolicySpec, choice: ActionChoice, seed: u64) -> String {
    let name = match spec {
        PolicySpec::Checkpoint(p) => p.file_name().unwrap_or(p.as_os_str()).to_string_lossy().into_owned(),
        _ => spec.to_string(),
    };
    match choice_name(spec, choice) {
        "" => format!("policy {name}, seed {seed}"),
        how => format!("policy {name} ({how} action), seed {seed}"),
    }
}

/// `sample` or `mean` for a checkpoint, empty for the others.
fn choice_name(spec: &PolicySpec, choice: ActionChoice) -> &'static str {
    match (spec, choice) {
        (PolicySpec::Checkpoint(_), ActionChoice::Sample) => "sample",
        (PolicySpec::Checkpoint(_), ActionChoice::Mean) => "mean",
        _ => "",
    }
}

/// The options `record` and `render` share: which policy plays which episode, on which task.
#[derive(clap::Args, Debug)]
pub struct Playback {
    /// `random` (uniform actions), `expert` (the scripted grasp) or a checkpoint
    /// `.safetensors` file.
    #[arg(long, value_parser = PolicySpec::parse)]
    pub policy: PolicySpec,
    /// Seed of the env (cube spawn, goal) and of the policy's random draws.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// With a checkpoint: act with the policy's mean instead of sampling.
    #[arg(long)]
    pub mean_action: bool,
    /// Take the task's parameters from this run config (a run's `config.toml`, its `[env]`
    /// table); default: the built-in task.
    #[arg(long)]
    pub config: Option<std::path::PathBuf>,
}

impl Playback {
    /// The task config, how the policy acts, and a player ready for the first episode; every
    /// bad input (run config, policy, checkpoint) is an error here, before anything is written.
    pub fn start(&self) -> anyhow::Result<(EnvConfig, ActionChoice, Player)> {
        let cfg = env_config(self.config.as_deref())?;
        let choice = ActionChoice::from_flag(&self.policy, self.mean_action)?;
        let player = Player::new(&cfg, &self.policy, choice, self.seed)?;
        Ok((cfg, choice, player))
    }
}

/// The task config: the built-in default, or the `[env]` table of a run config file (a run's
/// `config.toml`).
pub fn env_config(run_config: Option<&Path>) -> anyhow::Result<EnvConfig> {
    match run_config {
        None => Ok(EnvConfig::default()),
        Some(p) => Ok(RunConfig::load(p).with_context(|| format!("cannot read the run config `{}`", p.display()))?.env),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::nn::{checkpoint, ActorCritic, ModelConfig};

    fn short_task() -> EnvConfig {
        EnvConfig { episode_length_s: 0.4, ..EnvConfig::default() } // 20 control steps
    }

    #[test]
    fn record_checkpoint_writes_all_three_files() {
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("iter_000010.safetensors");
        checkpoint::save(&ck, &ActorCritic::new(ModelConfig::preset("small", 4).unwrap(), 1).unwrap(), None).unwrap();
        let (mcap, png) = (dir.path().join("iter_000010.mcap"), dir.path().join("iter_000010.png"));
        record_checkpoint(&ck, &short_task(), 4, &dir.path().join("iter_000010")).unwrap();
        assert!(std::fs::read(dir.path().join("iter_000010.gif")).unwrap().starts_with(b"GIF89a"));
        let bytes = std::fs::read(&mcap).unwrap();
        let steps = mcap::MessageStream::new(&bytes).unwrap().filter(|m| m.as_ref().unwrap().channel.topic == "/step").count();
        assert_eq!(steps, 20);
        assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
    }

    #[test]
    fn record_checkpoint_writes_nothing_on_error() {
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("missing.safetensors");
        let err = record_checkpoint(&ck, &short_task(), 4, &dir.path().join("a")).unwrap_err();
        assert!(format!("{err:#}").contains("missing.safetensors"), "{err:#}");
        let err = record_checkpoint(&ck, &short_task(), 4, &dir.path().join("no/dir/a")).unwrap_err();
        assert!(format!("{err:#}").contains("does not exist"), "{err:#}");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }
}
