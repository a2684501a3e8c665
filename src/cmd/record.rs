//! `liftrl record`: play episodes with a policy and write them as an MCAP file for Foxglove.

use std::path::PathBuf;

use crate::viz::{self, mcap_out, ActionChoice, PolicySpec};

/// What `liftrl record --help` explains after the options.
const HELP: &str = "\
Per control step, three topics at the simulated time (0.02 s per step, from 0):
  /scene  foxglove.SceneUpdate      every link, the fingers, the cube, the table and the goal,
                                    drawn as their collision primitives
  /tf     foxglove.FrameTransforms  each object's world pose, a child of the root frame `world`
  /step   liftrl.Step               observation, TCP, action, reward and its terms, return,
                                    episode flags
All JSON, with their JSON schemas embedded in the file.

Open the file in Foxglove (Open local file) and add a 3D panel: the robot plays with no
further setup. Plot /step.reward or /step.reward_terms.lift for the numbers.

Example: liftrl record --policy expert --episodes 2 --seed 7 --out episode.mcap";

/// Record episodes as MCAP for Foxglove's 3-D panel; see [`HELP`].
#[derive(clap::Args, Debug)]
#[command(after_long_help = HELP)]
pub struct Args {
    /// `random` (uniform actions), `expert` (the scripted grasp) or a checkpoint
    /// `.safetensors` file.
    #[arg(long, value_parser = PolicySpec::parse)]
    policy: PolicySpec,
    /// Episodes to record, one after the other.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    episodes: u32,
    /// Seed of the env (cube spawn, goal) and of the policy's random draws.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output file (written atomically; its folder must exist).
    #[arg(long)]
    out: PathBuf,
    /// With a checkpoint: act with the policy's mean instead of sampling.
    #[arg(long)]
    mean_action: bool,
    /// Take the task's parameters from this run config (a run's `config.toml`, its `[env]`
    /// table); default: the built-in task.
    #[arg(long)]
    config: Option<PathBuf>,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    viz::check_output(&args.out)?;
    let cfg = viz::env_config(args.config.as_deref())?;
    let choice = ActionChoice::from_flag(&args.policy, args.mean_action)?;
    let episodes = viz::play(&args.policy, choice, &cfg, args.seed, args.episodes as usize)?;
    let bytes = mcap_out::encode(&episodes, &cfg, &viz::recording_info(&args.policy, choice, args.seed))?;
    viz::write_output(&args.out, &bytes)?;
    let steps: usize = episodes.iter().map(|e| e.frames.len()).sum();
    println!("wrote {} ({} episodes, {steps} steps, {} KiB)", args.out.display(), episodes.len(), bytes.len() / 1024);
    for (i, e) in episodes.iter().enumerate() {
        let end = &e.end;
        println!(
            "  episode {i}: {} steps, return {:.2}, lifted {}, success {}, dropped {}",
            e.frames.len(),
            end.ep_return,
            end.lifted,
            end.success,
            end.terminated
        );
    }
    Ok(())
}
