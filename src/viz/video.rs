//! One episode as an animated GIF or an MP4 (H.264) video: the filmstrip's two orthographic
//! views side by side, one frame per shown control step, captioned with the step, the reward
//! and the phase.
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
//! The MP4 has the same frames, encoded by OpenH264 (built from source by the `openh264`
//! crate) and put in an MP4 container by the `mp4` crate.

use anyhow::{ensure, Context};
use plotters::prelude::*;
use shared::env_config::EnvConfig;

use super::chart::font;
use super::episode::Episode;
use super::filmstrip::{closes_on_the_cube, draw_view, ending, View, HEADER, PANEL, TITLE};

/// The video's size (px, width × height).
pub const SIZE: (u32, u32) = (2 * PANEL, TITLE + HEADER + PANEL);

/// Control steps per frame at `fps` (at least 1: at most one frame per control step).
fn stride_of(control_hz: f32, fps: f32) -> usize {
    (control_hz / fps).round().max(1.0) as usize
}

/// A GIF frame's delay in 1/100 s for `stride` control steps (at least 2: browsers slow
/// faster GIFs down).
fn gif_delay_cs(stride: usize, control_hz: f32) -> u16 {
    (100.0 * stride as f32 / control_hz).round().max(2.0) as u16
}

/// Which control steps a video of `steps` steps at `fps` shows (the last step always), and the
/// control steps per frame.
fn frame_plan(steps: usize, control_hz: f32, fps: f32) -> (Vec<usize>, usize) {
    let stride = stride_of(control_hz, fps);
    let mut shown: Vec<usize> = (0..steps).step_by(stride).collect();
    if steps > 0 && shown.last() != Some(&(steps - 1)) {
        shown.push(steps - 1);
    }
    (shown, stride)
}

/// A rendered video and how it plays.
pub struct Video {
    /// The file's bytes.
    pub bytes: Vec<u8>,
    /// Frames in it.
    pub frames: usize,
    /// How long each frame shows, in seconds.
    pub frame_s: f32,
}

/// Draws the frames of `episode` at `fps` (see the module docs) and hands each, as RGB8
/// `SIZE.0 × SIZE.1`, to `sink`. Returns the frames drawn.
fn draw_frames(
    episode: &Episode,
    cfg: &EnvConfig,
    title: &str,
    fps: f32,
    mut sink: impl FnMut(&[u8]) -> anyhow::Result<()>,
) -> anyhow::Result<usize> {
    ensure!(!episode.frames.is_empty(), "an episode without steps has no video");
    ensure!(fps.is_finite() && fps > 0.0, "--fps must be a positive number, not {fps}");
    let control_hz = 1.0 / cfg.control_dt();
    let (shown, _) = frame_plan(episode.frames.len(), control_hz, fps);
    let font = font()?;
    let (w, h) = SIZE;
    let title = format!("{title}    return {:.1}, {}", episode.end.ep_return, ending(episode));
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
        let phase = if lifted {
            "lift"
        } else if grasped {
            "grasp"
        } else {
            "reach"
        };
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
        sink(&rgb)?;
    }
    Ok(shown.len())
}

/// Renders `episode` as a GIF at `fps` frames per second; `title` heads every frame.
pub fn render_gif(episode: &Episode, cfg: &EnvConfig, title: &str, fps: f32) -> anyhow::Result<Video> {
    let control_hz = 1.0 / cfg.control_dt();
    let (w, h) = SIZE;
    let mut out = Vec::new();
    let delay = gif_delay_cs(stride_of(control_hz, fps), control_hz);
    let frames = {
        let mut enc = gif::Encoder::new(&mut out, w as u16, h as u16, &[]).context("encoding the GIF")?;
        enc.set_repeat(gif::Repeat::Infinite).context("encoding the GIF")?;
        draw_frames(episode, cfg, title, fps, |rgb| {
            let mut frame = gif::Frame::from_rgb_speed(w as u16, h as u16, rgb, 10);
            frame.delay = delay;
            enc.write_frame(&frame).context("encoding the GIF")
        })?
    };
    Ok(Video { bytes: out, frames, frame_s: f32::from(delay) / 100.0 })
}

/// Renders `episode` as an MP4 (H.264 at constant quality, a key frame every 2 s) at
/// `fps` frames per second; `title` heads every frame.
pub fn render_mp4(episode: &Episode, cfg: &EnvConfig, title: &str, fps: f32) -> anyhow::Result<Video> {
    use openh264::encoder::{Encoder, EncoderConfig, FrameRate, FrameType, IntraFramePeriod, QpRange, RateControlMode};
    use openh264::formats::{RgbSliceU8, YUVBuffer};

    let control_hz = 1.0 / cfg.control_dt();
    let stride = stride_of(control_hz, fps);
    let frame_fps = control_hz / stride as f32;
    let (w, h) = SIZE;
    let config = EncoderConfig::new()
        .max_frame_rate(FrameRate::from_hz(frame_fps))
        // Constant quality, no rate target: thin lines and small text stay sharp.
        .rate_control_mode(RateControlMode::Off)
        .qp(QpRange::new(20, 26))
        .skip_frames(false)
        .intra_frame_period(IntraFramePeriod::from_num_frames((2.0 * frame_fps).round().max(1.0) as u32));
    let api = openh264::OpenH264API::from_source();
    let mut enc = Encoder::with_api_config(api, config).context("starting the H.264 encoder")?;
    // Time in 1/10000 s; each frame lasts `stride` control steps.
    const TIMESCALE: u32 = 10_000;
    let duration = (TIMESCALE as f32 * stride as f32 / control_hz).round() as u32;
    let (mut sps, mut pps) = (None, None);
    let mut samples: Vec<(bool, Vec<u8>)> = Vec::new();
    let frames = draw_frames(episode, cfg, title, fps, |rgb| {
        let yuv = YUVBuffer::from_rgb_source(RgbSliceU8::new(rgb, (w as usize, h as usize)));
        let bits = enc.encode(&yuv).context("encoding a frame as H.264")?;
        let sync = matches!(bits.frame_type(), FrameType::IDR | FrameType::I);
        // Annex B NAL units (start code + unit) → MP4's length-prefixed units; the parameter
        // sets go into the track's configuration instead.
        let mut sample = Vec::new();
        for layer in (0..bits.num_layers()).filter_map(|l| bits.layer(l)) {
            for nal in (0..layer.nal_count()).filter_map(|n| layer.nal_unit(n)) {
                let unit = strip_start_code(nal);
                match unit.first().map(|b| b & 0x1f) {
                    Some(7) => sps = Some(unit.to_vec()),
                    Some(8) => pps = Some(unit.to_vec()),
                    Some(_) => {
                        sample.extend_from_slice(&(unit.len() as u32).to_be_bytes());
                        sample.extend_from_slice(unit);
                    }
                    None => {}
                }
            }
        }
        // Empty: a frame the encoder skipped (the previous one shows longer).
        samples.push((sync, sample));
        Ok(())
    })?;
    let (Some(sps), Some(pps)) = (sps, pps) else { anyhow::bail!("the H.264 encoder wrote no parameter sets") };
    let mp4_config = mp4::Mp4Config {
        major_brand: "isom".parse().expect("a four-character code"),
        minor_version: 512,
        compatible_brands: ["isom", "iso2", "avc1", "mp41"].iter().map(|b| b.parse().expect("a four-character code")).collect(),
        timescale: TIMESCALE,
    };
    let mut mp4 = mp4::Mp4Writer::write_start(std::io::Cursor::new(Vec::new()), &mp4_config).context("writing the MP4")?;
    let avc = mp4::AvcConfig { width: w as u16, height: h as u16, seq_param_set: sps, pic_param_set: pps };
    mp4.add_track(&mp4::TrackConfig {
        track_type: mp4::TrackType::Video,
        timescale: TIMESCALE,
        language: "und".into(),
        media_conf: mp4::MediaConfig::AvcConfig(avc),
    })
    .context("writing the MP4")?;
    let mut start_time = 0u64;
    let mut pending: Option<mp4::Mp4Sample> = None;
    for (sync, bytes) in samples {
        if bytes.is_empty() {
            if let Some(p) = &mut pending {
                p.duration += duration;
            }
        } else {
            if let Some(p) = pending.take() {
                mp4.write_sample(1, &p).context("writing the MP4")?;
            }
            pending = Some(mp4::Mp4Sample { start_time, duration, rendering_offset: 0, is_sync: sync, bytes: bytes.into() });
        }
        start_time += u64::from(duration);
    }
    if let Some(p) = pending {
        mp4.write_sample(1, &p).context("writing the MP4")?;
    }
    mp4.write_end().context("writing the MP4")?;
    Ok(Video { bytes: mp4.into_writer().into_inner(), frames, frame_s: stride as f32 / control_hz })
}

/// `nal` without its Annex B start code (`00 00 01` or `00 00 00 01`).
fn strip_start_code(nal: &[u8]) -> &[u8] {
    let zeros = nal.iter().take_while(|&&b| b == 0).count();
    if zeros >= 2 && nal.get(zeros) == Some(&1) {
        &nal[zeros + 1..]
    } else {
        nal
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_play_in_real_time_and_end_on_the_last_step() {
        // 50 Hz control, 25 fps: every 2nd step, 4/100 s each; the last step always shown.
        let (shown, stride) = frame_plan(7, 50.0, 25.0);
        assert_eq!((shown, stride, gif_delay_cs(stride, 50.0)), (vec![0, 2, 4, 6], 2, 4));
        let (shown, stride) = frame_plan(6, 50.0, 25.0);
        assert_eq!((shown, stride), (vec![0, 2, 4, 5], 2));
        // Faster than the control rate: every step, at the control rate.
        assert_eq!(frame_plan(3, 50.0, 200.0), (vec![0, 1, 2], 1));
        assert_eq!(gif_delay_cs(1, 50.0), 2);
        // 10 fps: every 5th step, 1/10 s.
        assert_eq!(gif_delay_cs(frame_plan(250, 50.0, 10.0).1, 50.0), 10);
        assert_eq!(frame_plan(250, 50.0, 10.0).0.len(), 51);
    }

    #[test]
    fn annex_b_start_codes_are_stripped() {
        assert_eq!(strip_start_code(&[0, 0, 0, 1, 0x67, 5]), &[0x67, 5]);
        assert_eq!(strip_start_code(&[0, 0, 1, 0x68]), &[0x68]);
        assert_eq!(strip_start_code(&[0x65, 0, 0, 1]), &[0x65, 0, 0, 1]);
    }
}
