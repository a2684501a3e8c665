//! `liftrl render`: one episode as a PNG filmstrip, an animated GIF or an MP4 video.

use std::path::PathBuf;

use anyhow::bail;

use crate::viz::{self, filmstrip, video};

/// What `liftrl render --help` explains after the options.
const HELP: &str = "\
png (the default for an --out that ends in neither .gif nor .mp4): a row of 8 frames: evenly spaced
control steps, plus the grasp (the first step closing the gripper with the TCP within 2 cm of
the cube) and the lift (the first step earning the lift term after the cube rested) when they
happen. Each frame has a side view (x-z) and a top view (x-y) of the links, fingers, cube, goal
(green circle: the success radius) and TCP (black dot), captioned with its step and reward.

gif (the default for --out *.gif): the same two views side by side, one frame every
50 / --fps control steps (the control rate is 50 Hz), played in real time and looping, each
captioned with its step, time, reward and phase (reach, grasp, lift).

mp4 (the default for --out *.mp4): the GIF's frames as H.264 (OpenH264, built from source
with liftrl) in an MP4 file, at the same frame rate; about a tenth of the GIF's size, plays in
browsers, ffmpeg and every video player.

The title gives the policy, the seed, the return and how the episode ended.

Examples:
  liftrl render --policy expert --seed 7 --out filmstrip.png
  liftrl render --policy runs/lift/checkpoints/final.safetensors --mean-action --out episode.gif --fps 25
  liftrl render --policy runs/lift/checkpoints/final.safetensors --mean-action --out episode.mp4 --fps 50";

/// Output formats.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// PNG filmstrip.
    Png,
    /// Animated GIF.
    Gif,
    /// H.264 video in an MP4 file.
    Mp4,
}

/// Render one episode as a PNG filmstrip, an animated GIF or an MP4; see [`HELP`].
#[derive(clap::Args, Debug)]
#[command(after_long_help = HELP)]
pub struct Args {
    #[command(flatten)]
    play: viz::Playback,
    /// Output file (written atomically; its folder must exist).
    #[arg(long)]
    out: PathBuf,
    /// png, gif or mp4 (default: from --out's extension, .gif or .mp4; else png).
    #[arg(long, value_enum)]
    format: Option<Format>,
    /// Frames per second of a GIF or MP4 (at most the control rate, 50).
    #[arg(long, default_value_t = 25.0)]
    fps: f32,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let ext = |x: &str| args.out.extension().is_some_and(|e| e.eq_ignore_ascii_case(x));
    let format = args.format.unwrap_or(if ext("gif") {
        Format::Gif
    } else if ext("mp4") {
        Format::Mp4
    } else {
        Format::Png
    });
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
        Format::Gif | Format::Mp4 => {
            let (video, kind) = if format == Format::Gif {
                (video::render_gif(&episode, &cfg, &title, args.fps)?, "GIF")
            } else {
                (video::render_mp4(&episode, &cfg, &title, args.fps)?, "MP4 (H.264)")
            };
            viz::output::write(&args.out, &video.bytes)?;
            (video::SIZE, format!("{kind} of {} frames, {:.0} ms each", video.frames, 1000.0 * video.frame_s))
        }
    };
    println!(
        "wrote {} ({what}, {w}×{h} px; episode of {} steps, return {:.2})",
        args.out.display(),
        episode.frames.len(),
        episode.end.ep_return
    );
    Ok(())
}
