//! Foxglove messages (JSON encoding) built from episode frames, and the schemas they follow.
//!
//! # Frames
//!
//! One root frame, [`ROOT_FRAME`] (`world` = the robot base frame = the env origin, z up). Every
//! object of the scene snapshot — each URDF link (`panda_link0` … `panda_hand`,
//! `panda_hand_tcp`, `panda_leftfinger`, `panda_rightfinger`), `cube`, `table`, `goal` — is a
//! child frame of `world`, named after the object, with the object's world pose. The tree is
//! flat on purpose: each transform is exactly the simulator's world pose, with no chain to
//! compose.
//!
//! # Scene
//!
//! One entity per object that has shapes, with the object's name as `id` and `frame_id` and
//! `frame_locked: true`, so it moves with its frame; its primitives are the collision primitives
//! of the snapshot, posed in the object's frame. Foxglove has no capsule primitive: a capsule is
//! drawn as a cylinder plus a sphere at each end. The goal, a pure frame in the snapshot, is drawn
//! as a translucent sphere whose radius is the success threshold. Each step's update replaces
//! every entity by id; nothing is ever deleted. Every field the published schema requires is
//! written, the unused primitive arrays as `[]`.
//!
//! # Step
//!
//! `liftrl.Step` ([`STEP_SCHEMA`]) carries what the 3-D panel cannot show: the observation (by
//! [`shared::layout::OBS_GROUPS`] group), the TCP, the action, the reward and its terms, the
//! return so far and how the episode ended.

use serde::ser::{SerializeMap, Serializer};
use serde::Serialize;
use shared::env_config::EnvConfig;
use shared::layout::{ACT_DIM, OBS_DIM, OBS_GROUPS};
use simworker::reward::RewardTerms;
use simworker::snapshot::{ObjectSnapshot, PoseSnapshot, SceneSnapshot, ShapeKind};

use super::episode::Frame;
use super::geom;

/// JSON schema of `foxglove.SceneUpdate`, as Foxglove publishes it (`schemas/README.md`).
pub const SCENE_UPDATE_SCHEMA: &str = include_str!("schemas/foxglove.SceneUpdate.json");
/// JSON schema of `foxglove.FrameTransforms`, as Foxglove publishes it.
pub const FRAME_TRANSFORMS_SCHEMA: &str = include_str!("schemas/foxglove.FrameTransforms.json");
/// JSON schema of liftrl's per-step channel.
pub const STEP_SCHEMA: &str = include_str!("schemas/liftrl.Step.json");

/// The root of the frame tree: the robot base frame.
pub const ROOT_FRAME: &str = "world";

/// A point in time (`time` in the schemas), from nanoseconds.
#[derive(Clone, Copy, Debug, Serialize)]
struct Time {
    sec: u64,
    nsec: u32,
}

impl Time {
    fn from_ns(ns: u64) -> Self {
        Self { sec: ns / 1_000_000_000, nsec: (ns % 1_000_000_000) as u32 }
    }
}

#[derive(Serialize)]
struct Vector3 {
    x: f32,
    y: f32,
    z: f32,
}

impl From<[f32; 3]> for Vector3 {
    fn from([x, y, z]: [f32; 3]) -> Self {
        Self { x, y, z }
    }
}

#[derive(Serialize)]
struct Quaternion {
    x: f32,
    y: f32,
    z: f32,
    w: f32,
}

impl From<[f32; 4]> for Quaternion {
    /// From `[w, x, y, z]`.
    fn from([w, x, y, z]: [f32; 4]) -> Self {
        Self { x, y, z, w }
    }
}

#[derive(Serialize)]
struct Pose {
    position: Vector3,
    orientation: Quaternion,
}

impl From<PoseSnapshot> for Pose {
    fn from(p: PoseSnapshot) -> Self {
        Self { position: p.pos.into(), orientation: p.quat.into() }
    }
}

/// An RGBA colour, each channel 0..=1.
#[derive(Clone, Copy, Debug, Serialize)]
struct Color {
    r: f32,
    g: f32,
    b: f32,
    a: f32,
}

#[derive(Serialize)]
struct CubePrimitive {
    pose: Pose,
    size: Vector3,
    color: Color,
}

#[derive(Serialize)]
struct SpherePrimitive {
    pose: Pose,
    size: Vector3,
    color: Color,
}

#[derive(Serialize)]
struct CylinderPrimitive {
    pose: Pose,
    size: Vector3,
    bottom_scale: f32,
    top_scale: f32,
    color: Color,
}

#[derive(Serialize)]
struct KeyValuePair {
    key: &'static str,
    value: String,
}

/// liftrl draws no arrows, lines, triangles, texts or models; the schema requires the arrays.
type Unused = [(); 0];

#[derive(Serialize)]
struct SceneEntity {
    timestamp: Time,
    frame_id: String,
    id: String,
    /// Zero: the entity stays until the next step replaces it.
    lifetime: Time,
    frame_locked: bool,
    metadata: Vec<KeyValuePair>,
    arrows: Unused,
    cubes: Vec<CubePrimitive>,
    spheres: Vec<SpherePrimitive>,
    cylinders: Vec<CylinderPrimitive>,
    lines: Unused,
    triangles: Unused,
    texts: Unused,
    models: Unused,
}

#[derive(Serialize)]
struct SceneUpdate {
    /// Always empty: every entity is replaced by id at each step.
    deletions: Unused,
    entities: Vec<SceneEntity>,
}

#[derive(Serialize)]
struct FrameTransform {
    timestamp: Time,
    parent_frame_id: &'static str,
    child_frame_id: String,
    translation: Vector3,
    rotation: Quaternion,
}

#[derive(Serialize)]
struct FrameTransforms {
    transforms: Vec<FrameTransform>,
}

/// Colour of the robot's non-colliding links.
const LINK_COLOR: Color = Color { r: 0.62, g: 0.68, b: 0.76, a: 1.0 };
/// Colour of the links that take part in contacts (hand, fingers).
const GRIPPER_COLOR: Color = Color { r: 0.91, g: 0.56, b: 0.20, a: 1.0 };
const CUBE_COLOR: Color = Color { r: 0.80, g: 0.18, b: 0.18, a: 1.0 };
const TABLE_COLOR: Color = Color { r: 0.85, g: 0.78, b: 0.64, a: 1.0 };
const GOAL_COLOR: Color = Color { r: 0.15, g: 0.75, b: 0.30, a: 0.35 };

/// Every object of a snapshot, in a fixed order: links (URDF order), cube, table, goal.
fn objects(scene: &SceneSnapshot) -> impl Iterator<Item = &ObjectSnapshot> {
    scene.links.iter().chain([&scene.cube, &scene.table, &scene.goal])
}

/// The `/tf` message of a frame at time `ns`: every object's world pose as a child of `world`.
pub fn frame_transforms(scene: &SceneSnapshot, ns: u64) -> serde_json::Result<Vec<u8>> {
    let timestamp = Time::from_ns(ns);
    let transforms = objects(scene)
        .map(|o| FrameTransform {
            timestamp,
            parent_frame_id: ROOT_FRAME,
            child_frame_id: o.name.clone(),
            translation: o.pose.pos.into(),
            rotation: o.pose.quat.into(),
        })
        .collect();
    serde_json::to_vec(&FrameTransforms { transforms })
}

/// The `/scene` message of a frame at time `ns`. See the module docs.
pub fn scene_update(scene: &SceneSnapshot, cfg: &EnvConfig, ns: u64) -> serde_json::Result<Vec<u8>> {
    let timestamp = Time::from_ns(ns);
    let entity = |o: &ObjectSnapshot| SceneEntity {
        timestamp,
        frame_id: o.name.clone(),
        id: o.name.clone(),
        lifetime: Time::from_ns(0),
        frame_locked: true,
        metadata: vec![KeyValuePair { key: "colliding", value: o.colliding.to_string() }],
        arrows: [],
        cubes: Vec::new(),
        spheres: Vec::new(),
        cylinders: Vec::new(),
        lines: [],
        triangles: [],
        texts: [],
        models: [],
    };
    let colored = scene
        .links
        .iter()
        .map(|l| (l, if l.colliding { GRIPPER_COLOR } else { LINK_COLOR }))
        .chain([(&scene.cube, CUBE_COLOR), (&scene.table, TABLE_COLOR)]);
    let mut entities = Vec::new();
    for (o, color) in colored.filter(|(o, _)| !o.shapes.is_empty()) {
        let mut e = entity(o);
        for s in &o.shapes {
            add_shape(&mut e, s.kind, s.local_pose, color);
        }
        entities.push(e);
    }
    let mut goal = entity(&scene.goal);
    let d = 2.0 * cfg.success_threshold;
    goal.metadata.push(KeyValuePair { key: "radius", value: format!("{} (success threshold, m)", cfg.success_threshold) });
    goal.spheres.push(SpherePrimitive { pose: identity().into(), size: [d, d, d].into(), color: GOAL_COLOR });
    entities.push(goal);
    serde_json::to_vec(&SceneUpdate { deletions: [], entities })
}

fn identity() -> PoseSnapshot {
    PoseSnapshot { pos: [0.0; 3], quat: [1.0, 0.0, 0.0, 0.0] }
}

/// Appends the primitives of one snapshot shape, posed in its owner's frame.
fn add_shape(e: &mut SceneEntity, kind: ShapeKind, pose: PoseSnapshot, color: Color) {
    match kind {
        ShapeKind::Box { half_extents: [x, y, z] } => {
            e.cubes.push(CubePrimitive { pose: pose.into(), size: [2.0 * x, 2.0 * y, 2.0 * z].into(), color })
        }
        ShapeKind::Sphere { radius } => {
            let d = 2.0 * radius;
            e.spheres.push(SpherePrimitive { pose: pose.into(), size: [d, d, d].into(), color })
        }
        ShapeKind::Cylinder { radius, half_length } => e.cylinders.push(cylinder(pose, radius, half_length, color)),
        ShapeKind::Capsule { radius, half_length } => {
            // No capsule primitive in Foxglove: the cylindrical part plus a sphere at each end.
            e.cylinders.push(cylinder(pose, radius, half_length, color));
            let d = 2.0 * radius;
            for end in [-half_length, half_length] {
                let centre = geom::compose(&pose, &PoseSnapshot { pos: [0.0, 0.0, end], quat: [1.0, 0.0, 0.0, 0.0] });
                e.spheres.push(SpherePrimitive { pose: centre.into(), size: [d, d, d].into(), color });
            }
        }
    }
}

fn cylinder(pose: PoseSnapshot, radius: f32, half_length: f32, color: Color) -> CylinderPrimitive {
    let d = 2.0 * radius;
    CylinderPrimitive { pose: pose.into(), size: [d, d, 2.0 * half_length].into(), bottom_scale: 1.0, top_scale: 1.0, color }
}

/// The observation as a map of its groups, each a float array.
struct Observation<'a>(&'a [f32; OBS_DIM]);

impl Serialize for Observation<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(OBS_GROUPS.len()))?;
        for g in OBS_GROUPS {
            m.serialize_entry(g.name, &self.0[g.offset..g.offset + g.len])?;
        }
        m.end()
    }
}

#[derive(Serialize)]
struct Flags {
    terminated: bool,
    truncated: bool,
    success: bool,
    lifted: bool,
    bad_action: bool,
    bad_state: bool,
}

#[derive(Serialize)]
struct Step<'a> {
    episode: usize,
    step: u32,
    time: f64,
    observation: Observation<'a>,
    tcp: [f32; 3],
    action: [f32; ACT_DIM],
    reward: f32,
    reward_terms: RewardTerms,
    episode_return: f32,
    done: bool,
    flags: Flags,
}

/// The `/step` message of frame `f` of episode `episode`; `step_ns` is one control step.
pub fn step(episode: usize, f: &Frame, step_ns: u64) -> serde_json::Result<Vec<u8>> {
    let e = f.end.unwrap_or_default();
    serde_json::to_vec(&Step {
        episode,
        step: f.step,
        time: (u64::from(f.step) * step_ns) as f64 / 1e9,
        observation: Observation(&f.obs),
        tcp: f.tcp,
        action: f.action,
        reward: f.reward,
        reward_terms: f.terms,
        episode_return: f.episode_return,
        done: f.end.is_some(),
        flags: Flags {
            terminated: e.terminated,
            truncated: e.truncated,
            success: e.success,
            lifted: e.lifted,
            bad_action: e.bad_action,
            bad_state: e.bad_state,
        },
    })
}
