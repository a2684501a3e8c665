//! `liftrl render`: one episode as a PNG filmstrip.

use std::path::PathBuf;

use crate::viz::{self, filmstrip};

/// What `liftrl render --help` explains after the options.
const HELP: &str = "\
A row of 8 frames: evenly spaced control steps, plus the grasp (the first step closing the
gripper with the TCP within 2 cm of the cube) and the lift (the first step earning the lift
term after the cube rested) when they happen. Each frame has a side view (x-z) and a top view
(x-y) of the links, fingers, cube, goal (green circle: the success radius) and TCP (black dot),
captioned with its step and reward. The title gives the policy, the seed, the return and how
the episode ended.

Example: liftrl render --policy expert --seed 7 --out filmstrip.png";

/// Render one episode as a PNG filmstrip; see [`HELP`].
#[derive(clap::Args, Debug)]
#[command(after_long_help = HELP)]
pub struct Args {
    #[command(flatten)]
    play: viz::Playback,
    /// Output PNG (written atomically; its folder must exist).
    #[arg(long)]
    out: PathBuf,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    viz::output::check(&args.out)?;
    let (cfg, choice, mut player) = args.play.start()?;
    let episode = player.record_episode()?;
    let bytes = filmstrip::render(&episode, &cfg, &viz::title(&args.play.policy, choice, args.play.seed))?;
    viz::output::write(&args.out, &bytes)?;
    let (w, h) = filmstrip::size(episode.frames.len());
    println!("wrote {} ({w}×{h} px; episode of {} steps, return {:.2})", args.out.display(), episode.frames.len(), episode.end.ep_return);
    Ok(())
}
