//! One episode as an animated GIF: the filmstrip's two orthographic views side by side, one
//! frame per shown control step, captioned with the step, the reward and the phase.
//!
//! ```text
//! ┌──────── title: policy, seed, return, how the episode ended ────────┐
//! │ step 87 · t 1.74 s · r 16.20 · lift                                 │
//! │ side (x–z)                     │ top (x–y)                          │
//! └─────────────────────────────────────────────────────────────────────┘
//! ```
//!
//! The views, colours and text are the filmstrip's ([`super::filmstrip`]). `fps` picks every
//! n-th control step (n = control rate / fps, at least 1) and sets the frame delay to match, so
//! the GIF plays in real time; the last frame is always shown. The phase is *reach* until the
//! grasp (the gripper closes with the TCP within [`GRASP_DISTANCE`] of the cube), *grasp* until
//! the reward holds the lift term, then *lift*. Colours are quantised per frame by the `gif`
//! crate (NeuQuant); the file is GIF89a with an infinite loop, which browsers and ffmpeg play.

use anyhow::{ensure, Context};
use plotters::prelude::*;
use shared::env_config::EnvConfig;

use super::chart::font;
use super::episode::Episode;
use super::filmstrip::{closes_on_the_cube, draw_view, ending, View, HEADER, PANEL, TITLE};

/// The GIF's size (px, width × height).
pub const SIZE: (u32, u32) = (2 * PANEL, TITLE + HEADER + PANEL);

/// Which control steps a GIF of `steps` steps at `fps` shows, and each frame's delay in 1/100 s.
fn frame_plan(steps: usize, control_hz: f32, fps: f32) -> (Vec<usize>, u16) {
    let stride = (control_hz / fps).round().max(1.0) as usize;
    let mut shown: Vec<usize> = (0..steps).step_by(stride).collect();
    if steps > 0 && shown.last() != Some(&(steps - 1)) {
        shown.push(steps - 1);
    }
    let delay = (100.0 * stride as f32 / control_hz).round().max(2.0) as u16;
    (shown, delay)
}

/// A rendered GIF and how it plays.
pub struct Gif {
    /// The file's bytes.
    pub bytes: Vec<u8>,
    /// Frames in it.
    pub frames: usize,
    /// Delay of each frame, 1/100 s.
    pub delay_cs: u16,
}

/// Renders `episode` as a GIF at `fps` frames per second; `title` heads every frame.
pub fn render_gif(episode: &Episode, cfg: &EnvConfig, title: &str, fps: f32) -> anyhow::Result<Gif> {
    ensure!(!episode.frames.is_empty(), "an episode without steps has no video");
    ensure!(fps.is_finite() && fps > 0.0, "--fps must be a positive number, not {fps}");
    let control_hz = 1.0 / cfg.control_dt();
    let (shown, delay) = frame_plan(episode.frames.len(), control_hz, fps);
    let font = font()?;
    let (w, h) = SIZE;
    let title = format!("{title}    return {:.1}, {}", episode.end.ep_return, ending(episode));
    let mut out = Vec::new();
    {
        let mut enc = gif::Encoder::new(&mut out, w as u16, h as u16, &[]).context("encoding the GIF")?;
        enc.set_repeat(gif::Repeat::Infinite).context("encoding the GIF")?;
        let mut rgb = vec![255u8; (w * h * 3) as usize];
        let (mut grasped, mut lifted) = (false, false);
        let mut next = shown.iter().peekable();
        for (i, f) in episode.frames.iter().enumerate() {
            // The phase follows every step, shown or not.
            grasped |= closes_on_the_cube(f);
            lifted |= grasped && f.terms.lift > 0.0;
            if next.peek() != Some(&&i) {
                continue;
            }
            next.next();
            let phase = if lifted { "lift" } else if grasped { "grasp" } else { "reach" };
            rgb.fill(255);
            {
                let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
                let text = TextStyle::from((font, 15).into_font()).color(&BLACK);
                root.draw_text(&title, &TextStyle::from((font, 14).into_font()).color(&BLACK), (8, 6))?;
                let reward = if f.reward.abs() < 0.005 { 0.0 } else { f.reward };
                let caption = format!("step {}  ·  t {:.2} s  ·  r {reward:.2}  ·  {phase}", f.step, f.step as f32 / control_hz);
                root.draw_text(&caption, &text, (8, TITLE as i32 + 10))?;
                let y = (TITLE + HEADER) as i32;
                draw_view(&root, font, &View::SIDE, (0, y), &f.scene, f.tcp, cfg)?;
                draw_view(&root, font, &View::TOP, (PANEL as i32, y), &f.scene, f.tcp, cfg)?;
                root.present()?;
            }
            let mut frame = gif::Frame::from_rgb_speed(w as u16, h as u16, &rgb, 10);
            frame.delay = delay;
            enc.write_frame(&frame).context("encoding the GIF")?;
        }
    }
    Ok(Gif { bytes: out, frames: shown.len(), delay_cs: delay })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_play_in_real_time_and_end_on_the_last_step() {
        // 50 Hz control, 25 fps: every 2nd step, 4/100 s each; the last step always shown.
        let (shown, delay) = frame_plan(7, 50.0, 25.0);
        assert_eq!((shown, delay), (vec![0, 2, 4, 6], 4));
        let (shown, delay) = frame_plan(6, 50.0, 25.0);
        assert_eq!((shown, delay), (vec![0, 2, 4, 5], 4));
        // Faster than the control rate: every step, at the control rate.
        assert_eq!(frame_plan(3, 50.0, 200.0), (vec![0, 1, 2], 2));
        // 10 fps: every 5th step, 1/10 s.
        assert_eq!(frame_plan(250, 50.0, 10.0).1, 10);
        assert_eq!(frame_plan(250, 50.0, 10.0).0.len(), 51);
    }
}
