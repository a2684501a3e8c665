//! A serialisable picture of one env's scene, for visualisation: every robot link with its world
//! pose and primitive shapes, the cube, the table and the goal.
//!
//! Conventions: positions in metres in the robot base frame (= the env origin; z up);
//! quaternions as `[w, x, y, z]`; a shape's `local_pose` is relative to its owner's frame;
//! capsules and cylinders run along their local z axis. Shapes of links that are not in
//! `scene.colliding_links` are drawn but not simulated for contact (`colliding: false`).

use rapier3d::math::{Pose, Vector};
use serde::Serialize;
use shared::env_config::EnvConfig;

use crate::robot::{Geometry, RobotModel};

/// A pose as plain arrays.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PoseSnapshot {
    /// Position (m).
    pub pos: [f32; 3],
    /// Orientation, `[w, x, y, z]`.
    pub quat: [f32; 4],
}

impl From<Pose> for PoseSnapshot {
    fn from(p: Pose) -> Self {
        let q = p.rotation;
        Self { pos: p.translation.to_array(), quat: [q.w, q.x, q.y, q.z] }
    }
}

/// The kind and dimensions of a primitive.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ShapeKind {
    /// A box.
    Box {
        /// Half extents (m).
        half_extents: [f32; 3],
    },
    /// A capsule along local z.
    Capsule {
        /// Radius (m).
        radius: f32,
        /// Half length of the cylindrical part (m).
        half_length: f32,
    },
    /// A cylinder along local z.
    Cylinder {
        /// Radius (m).
        radius: f32,
        /// Half length (m).
        half_length: f32,
    },
    /// A sphere.
    Sphere {
        /// Radius (m).
        radius: f32,
    },
}

impl From<Geometry> for ShapeKind {
    fn from(g: Geometry) -> Self {
        match g {
            Geometry::Box { half_extents } => ShapeKind::Box { half_extents: half_extents.to_array() },
            Geometry::Capsule { radius, half_length } => ShapeKind::Capsule { radius, half_length },
            Geometry::Cylinder { radius, half_length } => ShapeKind::Cylinder { radius, half_length },
            Geometry::Sphere { radius } => ShapeKind::Sphere { radius },
        }
    }
}

/// One primitive of an object.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ShapeSnapshot {
    /// Kind and dimensions.
    #[serde(flatten)]
    pub kind: ShapeKind,
    /// Pose in the owner's frame.
    pub local_pose: PoseSnapshot,
}

/// One object of the scene.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ObjectSnapshot {
    /// URDF link name, or `cube`, `table`, `goal`.
    pub name: String,
    /// World pose of the object's frame.
    pub pose: PoseSnapshot,
    /// Its shapes (empty for pure frames such as the TCP and the goal marker).
    pub shapes: Vec<ShapeSnapshot>,
    /// Whether these shapes take part in contacts.
    pub colliding: bool,
}

/// The scene of one env. See the module docs.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SceneSnapshot {
    /// Every URDF link (in file order; the fingers are `panda_leftfinger`/`panda_rightfinger`).
    pub links: Vec<ObjectSnapshot>,
    /// The cube.
    pub cube: ObjectSnapshot,
    /// The table (its top face at z = 0).
    pub table: ObjectSnapshot,
    /// The goal position (orientation identity), drawn as a marker.
    pub goal: ObjectSnapshot,
}

impl SceneSnapshot {
    /// Assembles a snapshot from body poses (`RobotModel::bodies` order), the cube pose and the
    /// goal.
    pub(crate) fn new(cfg: &EnvConfig, model: &RobotModel, body_poses: &[Pose], cube: Pose, goal: Vector) -> Self {
        let links = model
            .links
            .iter()
            .map(|l| ObjectSnapshot {
                name: l.name.clone(),
                pose: (body_poses[l.body] * l.pose_in_body).into(),
                shapes: l.shapes.iter().map(|s| ShapeSnapshot { kind: s.geometry.into(), local_pose: s.pose.into() }).collect(),
                colliding: cfg.scene.colliding_links.contains(&l.name),
            })
            .collect();
        let h = cfg.scene.cube_size / 2.0;
        let [cx, cy] = cfg.scene.table_center;
        let [hx, hy] = cfg.scene.table_half_extents;
        let table_half_thickness = crate::world::TABLE_HALF_THICKNESS;
        let box_shape = |half_extents: [f32; 3]| ShapeSnapshot { kind: ShapeKind::Box { half_extents }, local_pose: Pose::IDENTITY.into() };
        Self {
            links,
            cube: ObjectSnapshot { name: "cube".into(), pose: cube.into(), shapes: vec![box_shape([h, h, h])], colliding: true },
            table: ObjectSnapshot {
                name: "table".into(),
                pose: Pose::from_translation(Vector::new(cx, cy, -table_half_thickness)).into(),
                shapes: vec![box_shape([hx, hy, table_half_thickness])],
                colliding: true,
            },
            goal: ObjectSnapshot { name: "goal".into(), pose: Pose::from_translation(goal).into(), shapes: Vec::new(), colliding: false },
        }
    }
}
