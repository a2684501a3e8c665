//! One episode as a PNG filmstrip: a row of frames, each a side view and a top view of the scene.
//!
//! ```text
//! ┌─────────── title: policy, seed, return, how the episode ended ───────────┐
//! │ step 0     │ step 50    │ step 87    │ … │  one column per picked frame,
//! │ r 0.41     │ r 0.77     │ r 16.20    │   │  with its step, reward and tag
//! │ side (x–z) │ side (x–z) │ side (x–z) │   │  (grasp / lift)
//! │ top (x–y)  │ top (x–y)  │ top (x–y)  │   │
//! └──────────────────────────────────────────────────────────────────────────┘
//! ```
//!
//! **Frames.** Up to [`MAX_FRAMES`]: the first and the last step and evenly spaced ones in
//! between, plus two moments when they happen — *grasp*, the first step whose action closes the
//! gripper with the TCP within [`GRASP_DISTANCE`] of the cube centre, and *lift*, the first step
//! whose reward holds the lift term after the cube had rested on the table. Gaps are filled until
//! there are `MAX_FRAMES` columns (fewer only for episodes shorter than that), so the image size
//! is fixed: `MAX_FRAMES · PANEL` × `TITLE + HEADER + 2 · PANEL` pixels.
//!
//! **Views.** Orthographic, 1.2 m × 1.2 m each, robot base at the origin: the side view looks
//! along +y (x right, z up), the top view down −z (x right, y up). Every collision primitive is
//! drawn as the exact outline of its projection (the convex hull of its corners or rims; a
//! capsule is the hull of its two end circles), far shapes first. Colours: links grey-blue, the
//! colliding gripper links orange, the cube red, the table tan; the goal is a green circle with
//! the success threshold as radius; the TCP a black dot.
//!
//! **Text** uses DejaVu Sans from the `dejavu` crate (the font embedded in the binary; plotters'
//! `ab_glyph` backend needs one registered from bytes, and no system font is assumed).

use std::collections::BTreeMap;

use anyhow::ensure;
use plotters::prelude::*;
use plotters::style::FontFamily;
use shared::env_config::EnvConfig;
use shared::layout::GRIPPER_ACTION;
use simworker::snapshot::{ObjectSnapshot, PoseSnapshot, SceneSnapshot, ShapeKind};

use super::chart::{encode_png, font};
use super::episode::{Episode, Frame};
use super::geom;

/// Most frames in a filmstrip.
pub const MAX_FRAMES: usize = 8;
/// Side of one view (px).
pub const PANEL: u32 = 260;
/// Height of the title band (px).
pub const TITLE: u32 = 28;
/// Height of each frame's caption (px).
pub const HEADER: u32 = 40;
/// TCP-to-cube distance under which closing the gripper counts as the grasp (m).
pub const GRASP_DISTANCE: f32 = 0.02;

/// Metres shown along each axis of a view.
const SPAN: f32 = 1.2;
/// Points per circle or rim when outlining round shapes.
const ROUND: usize = 24;

/// The picture's size for an episode of `steps` control steps (px, width × height).
pub fn size(steps: usize) -> (u32, u32) {
    (steps.min(MAX_FRAMES) as u32 * PANEL, TITLE + HEADER + 2 * PANEL)
}

/// Renders `episode` as PNG bytes; `title` heads the strip.
pub fn render(episode: &Episode, cfg: &EnvConfig, title: &str) -> anyhow::Result<Vec<u8>> {
    ensure!(!episode.frames.is_empty(), "an episode without steps has no filmstrip");
    let font = font()?;
    let (w, h) = size(episode.frames.len());
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        let title = format!("{title}    return {:.1}, {}", episode.end.ep_return, ending(episode));
        root.draw_text(&title, &TextStyle::from((font, 16).into_font()).color(&BLACK), (8, 6))?;
        for (col, (index, tag)) in pick_frames(episode).into_iter().enumerate() {
            let x0 = col as i32 * PANEL as i32;
            draw_frame(&root, font, &episode.frames[index], tag, cfg, x0)?;
        }
        root.present()?;
    }
    encode_png(&rgb, w, h)
}

/// How the episode ended, in words.
pub(super) fn ending(episode: &Episode) -> &'static str {
    let e = &episode.end;
    match (e.terminated, e.success, e.lifted) {
        (true, _, _) => "cube dropped",
        (false, true, _) => "success",
        (false, false, true) => "lifted, goal missed",
        (false, false, false) => "not lifted",
    }
}

/// Whether the step's action closes the gripper with the TCP within [`GRASP_DISTANCE`] of the
/// cube centre (the *grasp*).
pub(super) fn closes_on_the_cube(f: &Frame) -> bool {
    let d: f32 = (0..3).map(|i| (f.scene.cube.pose.pos[i] - f.tcp[i]).powi(2)).sum::<f32>().sqrt();
    f.action[GRIPPER_ACTION] < 0.0 && d < GRASP_DISTANCE
}

/// The frames to show, in step order, with their tags. See the module docs.
fn pick_frames(episode: &Episode) -> Vec<(usize, Option<&'static str>)> {
    let frames = &episode.frames;
    let n = frames.len();
    let want = n.min(MAX_FRAMES);
    let grasp = frames.iter().position(closes_on_the_cube);
    let rested = frames.iter().position(|f| f.terms.lift == 0.0);
    let lift = rested.and_then(|r| frames[r..].iter().position(|f| f.terms.lift > 0.0).map(|i| r + i));
    let mut tags: Vec<_> = [(grasp, "grasp"), (lift, "lift")].into_iter().filter_map(|(i, t)| Some((i?, t))).collect();
    if want < tags.len() + 2 {
        tags.clear(); // too short for tags: evenly spaced steps only
    }
    let even = want - tags.len();
    let mut picks: BTreeMap<usize, Option<&'static str>> = BTreeMap::new();
    for i in 0..even {
        picks.insert(if even == 1 { 0 } else { i * (n - 1) / (even - 1) }, None);
    }
    for (i, t) in tags {
        picks.insert(i, Some(t));
    }
    // Fill the widest gaps until the strip has its full width.
    while picks.len() < want {
        let keys: Vec<usize> = picks.keys().copied().collect();
        let (a, b) = keys.windows(2).map(|w| (w[0], w[1])).max_by_key(|(a, b)| b - a).expect("at least two picks");
        picks.insert((a + b) / 2, None);
    }
    picks.into_iter().collect()
}

pub(super) type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// One column: caption, side view, top view.
fn draw_frame(root: &Area, font: FontFamily, f: &Frame, tag: Option<&str>, cfg: &EnvConfig, x0: i32) -> anyhow::Result<()> {
    let text = TextStyle::from((font, 15).into_font()).color(&BLACK);
    let y0 = TITLE as i32;
    let caption = match tag {
        Some(t) => format!("step {}  ·  {t}", f.step),
        None => format!("step {}", f.step),
    };
    root.draw_text(&caption, &text, (x0 + 8, y0 + 2))?;
    let reward = if f.reward.abs() < 0.005 { 0.0 } else { f.reward }; // no "-0.00"
    root.draw_text(&format!("r {reward:.2}"), &text, (x0 + 8, y0 + 20))?;
    for (i, view) in [View::SIDE, View::TOP].iter().enumerate() {
        let origin = (x0, y0 + HEADER as i32 + i as i32 * PANEL as i32);
        draw_view(root, font, view, origin, &f.scene, f.tcp, cfg)?;
    }
    Ok(())
}

/// An orthographic view: which world axes go right and up, and which one is depth.
pub(super) struct View {
    label: &'static str,
    /// World axis drawn to the right, and its lowest value (m).
    right: (usize, f32),
    /// World axis drawn upwards, and its lowest value (m).
    up: (usize, f32),
    /// World axis along which the viewer looks, and the sign that makes far shapes sort first.
    depth: (usize, f32),
}

impl View {
    /// Looking along +y: far is large y.
    pub(super) const SIDE: View = View { label: "side (x–z)", right: (0, -0.25), up: (2, -0.15), depth: (1, -1.0) };
    /// Looking down −z: far is low z.
    pub(super) const TOP: View = View { label: "top (x–y)", right: (0, -0.25), up: (1, -0.6), depth: (2, 1.0) };

    /// Pixel of a world point, for a view whose top-left corner is `origin`.
    fn pixel(&self, origin: (i32, i32), p: (f32, f32)) -> (i32, i32) {
        let scale = PANEL as f32 / SPAN;
        let x = origin.0 as f32 + (p.0 - self.right.1) * scale;
        let y = origin.1 as f32 + (self.up.1 + SPAN - p.1) * scale;
        (x.round() as i32, y.round() as i32)
    }

    fn project(&self, p: [f32; 3]) -> (f32, f32) {
        (p[self.right.0], p[self.up.0])
    }
}

const LINK: RGBColor = RGBColor(158, 173, 194);
const GRIPPER: RGBColor = RGBColor(232, 143, 51);
const CUBE: RGBColor = RGBColor(204, 46, 46);
const TABLE: RGBColor = RGBColor(238, 228, 206);
const GOAL: RGBColor = RGBColor(38, 166, 76);
const GRID: RGBColor = RGBColor(222, 222, 222);
const AXIS: RGBColor = RGBColor(185, 185, 185);
const OUTLINE: RGBColor = RGBColor(60, 60, 60);

/// One shape's projected outline, ready to fill.
struct Outline {
    /// Sort key: far shapes have the smaller value.
    depth: f32,
    pixels: Vec<(i32, i32)>,
    color: RGBColor,
}

pub(super) fn draw_view(
    root: &Area,
    font: FontFamily,
    view: &View,
    origin: (i32, i32),
    scene: &SceneSnapshot,
    tcp: [f32; 3],
    cfg: &EnvConfig,
) -> anyhow::Result<()> {
    let px = |p: (f32, f32)| view.pixel(origin, p);
    let mut shapes: Vec<Outline> = Vec::new();
    let mut add = |o: &ObjectSnapshot, color: RGBColor| {
        for s in &o.shapes {
            let pose = geom::compose(&o.pose, &s.local_pose);
            let hull = convex_hull(outline(view, s.kind, &pose));
            let depth = view.depth.1 * pose.pos[view.depth.0];
            shapes.push(Outline { depth, pixels: hull.into_iter().map(px).collect(), color });
        }
    };
    add(&scene.table, TABLE);
    for l in &scene.links {
        add(l, if l.colliding { GRIPPER } else { LINK });
    }
    add(&scene.cube, CUBE);
    // The table first (it is under everything), the grid on it, then far to near.
    let table = scene.table.shapes.len();
    shapes[table..].sort_by(|a, b| a.depth.total_cmp(&b.depth));
    for (i, Outline { pixels, color, .. }) in shapes.into_iter().enumerate() {
        if i == table {
            draw_grid(root, view, origin)?;
        }
        root.draw(&Polygon::new(pixels.clone(), color.filled()))?;
        let mut closed = pixels;
        closed.push(closed[0]);
        root.draw(&PathElement::new(closed, OUTLINE.stroke_width(1)))?;
    }

    let goal = view.project(scene.goal.pose.pos);
    let r = (cfg.success_threshold * PANEL as f32 / SPAN).round().max(2.0) as i32;
    root.draw(&Circle::new(px(goal), r, GOAL.stroke_width(2)))?;
    let (gx, gy) = px(goal);
    root.draw(&PathElement::new(vec![(gx - 4, gy), (gx + 4, gy)], GOAL.stroke_width(2)))?;
    root.draw(&PathElement::new(vec![(gx, gy - 4), (gx, gy + 4)], GOAL.stroke_width(2)))?;
    root.draw(&Circle::new(px(view.project(tcp)), 2, BLACK.filled()))?;

    let (x, y) = origin;
    let (w, h) = (PANEL as i32 - 1, PANEL as i32 - 1);
    root.draw(&PathElement::new(vec![(x, y), (x + w, y), (x + w, y + h), (x, y + h), (x, y)], RGBColor(180, 180, 180)))?;
    root.draw_text(view.label, &TextStyle::from((font, 13).into_font()).color(&RGBColor(110, 110, 110)), (x + 6, y + 4))?;
    Ok(())
}

/// Grid lines every 0.1 m, the axes through the origin a little darker.
fn draw_grid(root: &Area, view: &View, origin: (i32, i32)) -> anyhow::Result<()> {
    let px = |p: (f32, f32)| view.pixel(origin, p);
    let (lo_r, lo_u) = (view.right.1, view.up.1);
    for k in -6..=12 {
        let v = k as f32 * 0.1;
        let color = if k == 0 { AXIS } else { GRID };
        if v >= lo_r && v <= lo_r + SPAN {
            root.draw(&PathElement::new(vec![px((v, lo_u)), px((v, lo_u + SPAN))], color))?;
        }
        if v >= lo_u && v <= lo_u + SPAN {
            root.draw(&PathElement::new(vec![px((lo_r, v)), px((lo_r + SPAN, v))], color))?;
        }
    }
    Ok(())
}

/// Points whose convex hull is the projection of a shape posed at `pose` (world frame).
fn outline(view: &View, kind: ShapeKind, pose: &PoseSnapshot) -> Vec<(f32, f32)> {
    let circle = |c: (f32, f32), r: f32| {
        (0..ROUND).map(move |i| {
            let a = i as f32 * std::f32::consts::TAU / ROUND as f32;
            (c.0 + r * a.cos(), c.1 + r * a.sin())
        })
    };
    match kind {
        ShapeKind::Box { half_extents: [x, y, z] } => {
            let corners = (0..8).map(|i| {
                let s = |bit: usize, h: f32| if i & bit == 0 { -h } else { h };
                [s(1, x), s(2, y), s(4, z)]
            });
            corners.map(|c| view.project(geom::transform(pose, c))).collect()
        }
        ShapeKind::Sphere { radius } => circle(view.project(pose.pos), radius).collect(),
        ShapeKind::Capsule { radius, half_length } => [-half_length, half_length]
            .into_iter()
            .flat_map(|z| circle(view.project(geom::transform(pose, [0.0, 0.0, z])), radius))
            .collect(),
        ShapeKind::Cylinder { radius, half_length } => [-half_length, half_length]
            .into_iter()
            .flat_map(|z| {
                (0..ROUND).map(move |i| {
                    let a = i as f32 * std::f32::consts::TAU / ROUND as f32;
                    [radius * a.cos(), radius * a.sin(), z]
                })
            })
            .map(|p| view.project(geom::transform(pose, p)))
            .collect(),
    }
}

/// Andrew's monotone chain; counter-clockwise, without the closing point.
fn convex_hull(mut pts: Vec<(f32, f32)>) -> Vec<(f32, f32)> {
    pts.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let cross = |o: (f32, f32), a: (f32, f32), b: (f32, f32)| (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0);
    let mut hull: Vec<(f32, f32)> = Vec::with_capacity(2 * pts.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &(f32, f32)>> = if pass == 0 { Box::new(pts.iter()) } else { Box::new(pts.iter().rev()) };
        for &p in iter {
            while hull.len() >= start + 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0 {
                hull.pop();
            }
            hull.push(p);
        }
        hull.pop();
    }
    hull
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hull_of_a_square_with_an_inner_point() {
        let hull = convex_hull(vec![(0.0, 0.0), (1.0, 0.0), (0.5, 0.5), (1.0, 1.0), (0.0, 1.0)]);
        assert_eq!(hull, vec![(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]);
    }

    #[test]
    fn views_put_the_origin_inside_and_up_is_up() {
        for v in [View::SIDE, View::TOP] {
            let (x, y) = v.pixel((0, 0), (0.0, 0.0));
            assert!((0..PANEL as i32).contains(&x) && (0..PANEL as i32).contains(&y));
            let (_, higher) = v.pixel((0, 0), (0.0, 0.3));
            assert!(higher < y, "{}: larger values must be drawn higher", v.label);
        }
    }
}
