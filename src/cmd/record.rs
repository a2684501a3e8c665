//! `liftrl record`: play episodes with a policy and write them as an MCAP file for Foxglove.

use std::path::PathBuf;

use crate::viz;
use crate::viz::mcap_out::McapRecording;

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
    #[command(flatten)]
    play: viz::Playback,
    /// Episodes to record, one after the other.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    episodes: u32,
    /// Output file (written atomically; its folder must exist).
    #[arg(long)]
    out: PathBuf,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    viz::output::check(&args.out)?;
    let (cfg, choice, mut player) = args.play.start()?;
    let mut recording = McapRecording::create(&args.out, &cfg, viz::recording_info(&args.play.policy, choice, args.play.seed))?;
    let mut ends = Vec::new();
    let mut steps = 0;
    for episode in 0..args.episodes as usize {
        let end = player.play_episode(|f| {
            steps += 1;
            recording.write_frame(episode, f)
        })?;
        ends.push(end);
    }
    let bytes = recording.finish()?;
    println!("wrote {} ({} episodes, {steps} steps, {} KiB)", args.out.display(), ends.len(), bytes / 1024);
    for (i, end) in ends.iter().enumerate() {
        println!(
            "  episode {i}: {} steps, return {:.2}, lifted {}, success {}, dropped {}",
            end.ep_length, end.ep_return, end.lifted, end.success, end.terminated
        );
    }
    Ok(())
}
