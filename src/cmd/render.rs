//! `liftrl render`: one episode as a PNG filmstrip or an animated GIF.

use std::path::PathBuf;

use anyhow::bail;

use crate::viz::{self, filmstrip, video};

/// What `liftrl render --help` explains after the options.
const HELP: &str = "\
png (the default for an --out that does not end in .gif): a row of 8 frames: evenly spaced
control steps, plus the grasp (the first step closing the gripper with the TCP within 2 cm of
the cube) and the lift (the first step earning the lift term after the cube rested) when they
happen. Each frame has a side view (x-z) and a top view (x-y) of the links, fingers, cube, goal
(green circle: the success radius) and TCP (black dot), captioned with its step and reward.

gif (the default for --out *.gif): the same two views side by side, one frame every
50 / --fps control steps (the control rate is 50 Hz), played in real time and looping, each
captioned with its step, time, reward and phase (reach, grasp, lift).

The title gives the policy, the seed, the return and how the episode ended.

Examples:
  liftrl render --policy expert --seed 7 --out filmstrip.png
  liftrl render --policy runs/lift/checkpoints/final.safetensors --mean-action --out episode.gif --fps 25";

/// Output formats.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// PNG filmstrip.
    Png,
    /// Animated GIF.
    Gif,
}

/// Render one episode as a PNG filmstrip or an animated GIF; see [`HELP`].
#[derive(clap::Args, Debug)]
#[command(after_long_help = HELP)]
pub struct Args {
    #[command(flatten)]
    play: viz::Playback,
    /// Output file (written atomically; its folder must exist).
    #[arg(long)]
    out: PathBuf,
    /// png or gif (default: gif if --out ends in .gif, else png).
    #[arg(long, value_enum)]
    format: Option<Format>,
    /// Frames per second of a GIF (at most the control rate, 50).
    #[arg(long, default_value_t = 25.0)]
    fps: f32,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let is_gif = args.out.extension().is_some_and(|e| e.eq_ignore_ascii_case("gif"));
    let format = args.format.unwrap_or(if is_gif { Format::Gif } else { Format::Png });
    if !(args.fps.is_finite() && args.fps > 0.0) {
        bail!("--fps must be a positive number, not {}", args.fps);
    }
    viz::output::check(&args.out)?;
    let (cfg, choice, mut player) = args.play.start()?;
    let episode = player.record_episode()?;
    let title = viz::title(&args.play.policy, choice, args.play.seed);
    let ((w, h), what) = match format {
        Format::Png => {
            viz::output::write(&args.out, &filmstrip::render(&episode, &cfg, &title)?)?;
            (filmstrip::size(episode.frames.len()), "filmstrip".to_string())
        }
        Format::Gif => {
            let gif = video::render_gif(&episode, &cfg, &title, args.fps)?;
            viz::output::write(&args.out, &gif.bytes)?;
            (video::SIZE, format!("GIF of {} frames, {} ms each", gif.frames, 10 * gif.delay_cs as u32))
        }
    };
    println!("wrote {} ({what}, {w}×{h} px; episode of {} steps, return {:.2})", args.out.display(), episode.frames.len(), episode.end.ep_return);
    Ok(())
}
