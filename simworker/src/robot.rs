//! The robot description: a URDF parsed with urdf-rs into a [`RobotModel`].
//!
//! The lift task's robot is `assets/franka_panda.urdf` (written from Franka's published DH
//! parameters, limits and masses; see the file's header). It is embedded in the binary
//! ([`EMBEDDED_URDF`]); [`RobotModel::from_file`] loads an override.
//!
//! # What the loader does
//!
//! 1. **Parse** with urdf-rs. If urdf-rs rejects the file, the loader finds the culprit itself:
//!    XML well-formedness first (line:column), then each `<link>`/`<joint>` on its own, so the
//!    error names the element (`<joint name="panda_joint3">: missing field `limit``…).
//! 2. **Merge fixed joints.** Links joined by `fixed` joints become one rigid body (masses and
//!    inertias summed about the common frame), so the Franka becomes 10 bodies (base, 7 arm
//!    links — link 7 carrying the flange, hand and TCP frames — and 2 fingers) joined by 9 movable
//!    joints. Every URDF link stays addressable as a [`Link`]: its body and its pose in that
//!    body (the TCP is such a frame).
//! 3. **Validate** what the simulator relies on: a single tree, Franka joint and link names,
//!    revolute arm joints forming one chain from the base, prismatic fingers on the hand, finite
//!    limits and positive effort and velocity limits, positive masses, primitive shapes only (no
//!    meshes).
//!
//! What the URDF carries that rapier3d-urdf ignores — effort limits and `<mimic>` — is kept here
//! and applied when the world is built ([`crate::world`]).
//!
//! Frames follow URDF: z up, the child link frame of a joint is the joint frame, revolute axes
//! rotate and prismatic axes translate the child about/along `axis` (in the joint frame).
//! Capsules and cylinders are along their local z axis (URDF convention).

use std::collections::HashMap;
use std::path::Path;

use rapier3d::math::{Matrix, Pose, Rotation, Vector};
use rapier3d::prelude::MassProperties;
use shared::layout::{ARM_DOF, FINGER_DOF, ROBOT_DOF};

use crate::error::UrdfError;

/// The default robot, built into the binary.
pub const EMBEDDED_URDF: &str = include_str!("../../assets/franka_panda.urdf");
/// How the embedded URDF is named in error messages.
pub const EMBEDDED_SOURCE: &str = "<embedded franka_panda.urdf>";
/// Arm joints, in observation order.
pub const ARM_JOINTS: [&str; ARM_DOF] =
    ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"];
/// Finger joints, in observation order.
pub const FINGER_JOINTS: [&str; FINGER_DOF] = ["panda_finger_joint1", "panda_finger_joint2"];
/// The hand link (the fingers are mounted on it).
pub const HAND_LINK: &str = "panda_hand";
/// The tool centre point frame (Isaac Lab's end effector: hand origin + 0.1034 m along z).
pub const TCP_LINK: &str = "panda_hand_tcp";

/// A primitive collision shape. Capsules and cylinders are along their local z axis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Geometry {
    /// A box with the given half extents (m).
    Box {
        /// Half extents along x, y, z (m).
        half_extents: Vector,
    },
    /// A capsule: a cylinder of `2·half_length` capped by two hemispheres (m).
    Capsule {
        /// Radius (m).
        radius: f32,
        /// Half length of the cylindrical part (m).
        half_length: f32,
    },
    /// A solid cylinder (m).
    Cylinder {
        /// Radius (m).
        radius: f32,
        /// Half length (m).
        half_length: f32,
    },
    /// A sphere (m).
    Sphere {
        /// Radius (m).
        radius: f32,
    },
}

/// One `<collision>` element of a link.
#[derive(Clone, Debug, PartialEq)]
pub struct Shape {
    /// The `<collision name>` attribute, if any.
    pub name: Option<String>,
    /// The primitive.
    pub geometry: Geometry,
    /// Pose of the shape in its link's frame.
    pub pose: Pose,
}

/// One URDF link: a named frame on a rigid body, with its collision shapes.
#[derive(Clone, Debug, PartialEq)]
pub struct Link {
    /// The link name.
    pub name: String,
    /// Index of the body it belongs to in [`RobotModel::bodies`].
    pub body: usize,
    /// Pose of the link frame in the body frame (identity for the link that defines the body).
    pub pose_in_body: Pose,
    /// Collision shapes, posed in the link frame.
    pub shapes: Vec<Shape>,
}

/// One rigid body of the robot: a link plus every link fixed to it.
#[derive(Clone, Debug, PartialEq)]
pub struct Body {
    /// Name of the link that defines the body frame.
    pub name: String,
    /// Mass properties in the body frame (summed over its links).
    pub mass_properties: MassProperties,
    /// The movable joint whose child this body is (`None` for the root).
    pub parent_joint: Option<usize>,
}

/// Joint type of a movable joint.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JointKind {
    /// Rotation about the axis (rad).
    Revolute,
    /// Translation along the axis (m).
    Prismatic,
}

/// `<mimic>`: this joint follows `multiplier · q[joint] + offset`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mimic {
    /// Index of the leading joint in [`RobotModel::joints`].
    pub joint: usize,
    /// Gain.
    pub multiplier: f32,
    /// Offset (rad or m).
    pub offset: f32,
}

/// A movable joint between two bodies.
#[derive(Clone, Debug, PartialEq)]
pub struct Joint {
    /// The joint name.
    pub name: String,
    /// Revolute or prismatic.
    pub kind: JointKind,
    /// Parent body index.
    pub parent: usize,
    /// Child body index; the child body frame is the joint frame.
    pub child: usize,
    /// Joint frame in the parent body frame at q = 0.
    pub origin: Pose,
    /// Unit axis in the joint frame.
    pub axis: Vector,
    /// Lower limit (rad or m).
    pub lower: f32,
    /// Upper limit (rad or m).
    pub upper: f32,
    /// Effort limit (N·m or N): the largest force its drive may apply.
    pub effort: f32,
    /// Velocity limit (rad/s or m/s), informational (Isaac Lab does not enforce it either).
    pub velocity: f32,
    /// Coupling to another joint, from `<mimic>`.
    pub mimic: Option<Mimic>,
}

impl Joint {
    /// Pose of the child body in the parent body frame at joint position `q`.
    pub fn child_pose(&self, q: f32) -> Pose {
        match self.kind {
            JointKind::Revolute => self.origin * Pose::from_rotation(Rotation::from_axis_angle(self.axis, q)),
            JointKind::Prismatic => self.origin * Pose::from_translation(self.axis * q),
        }
    }
}

/// A validated lift robot: bodies, movable joints and link frames. See the module docs.
#[derive(Clone, Debug, PartialEq)]
pub struct RobotModel {
    /// Where it was loaded from (a path, or [`EMBEDDED_SOURCE`]).
    pub source: String,
    /// The `<robot name>`.
    pub name: String,
    /// Rigid bodies; index 0 is the root (fixed to the world at the env origin), and every body
    /// comes after its parent.
    pub bodies: Vec<Body>,
    /// Movable joints; `joints[i]` has `child == i + 1`, so joints are in tree order too.
    pub joints: Vec<Joint>,
    /// Every URDF link, in file order.
    pub links: Vec<Link>,
    /// Indices into `joints` of the arm joints, in [`ARM_JOINTS`] order.
    pub arm_joints: [usize; ARM_DOF],
    /// Indices into `joints` of the finger joints, in [`FINGER_JOINTS`] order.
    pub finger_joints: [usize; FINGER_DOF],
    /// Index into `links` of [`HAND_LINK`].
    pub hand_link: usize,
    /// Index into `links` of [`TCP_LINK`].
    pub tcp_link: usize,
}

impl RobotModel {
    /// The robot built into the binary (`assets/franka_panda.urdf`).
    pub fn embedded() -> Result<Self, UrdfError> {
        Self::from_urdf_str(EMBEDDED_URDF, EMBEDDED_SOURCE)
    }

    /// Loads a URDF file.
    pub fn from_file(path: &Path) -> Result<Self, UrdfError> {
        let text = std::fs::read_to_string(path).map_err(|err| UrdfError::Read { path: path.to_owned(), err })?;
        Self::from_urdf_str(&text, &path.display().to_string())
    }

    /// Parses and validates URDF text; `source` names it in errors.
    pub fn from_urdf_str(text: &str, source: &str) -> Result<Self, UrdfError> {
        let robot = urdf_rs::read_from_string(text).map_err(|err| diagnose(text, source, err))?;
        build(&robot, source)
    }

    /// Index into `links` of the link called `name`.
    pub fn link_index(&self, name: &str) -> Option<usize> {
        self.links.iter().position(|l| l.name == name)
    }

    /// World poses of every body for the robot joint positions `q` (`joints.len()` values, in
    /// `joints` order), with the root at `base`. Writes `out[b]` for every body `b`.
    pub fn body_poses(&self, base: Pose, q: &[f32], out: &mut [Pose]) {
        out[0] = base;
        for (j, joint) in self.joints.iter().enumerate() {
            out[joint.child] = out[joint.parent] * joint.child_pose(q[j]);
        }
    }

    /// Joint positions in `joints` order from the observation's robot order (7 arm joints, then
    /// 2 fingers).
    pub fn joints_from_robot_order(&self, robot_q: &[f32; ROBOT_DOF], out: &mut [f32]) {
        for (i, &j) in self.arm_joints.iter().chain(self.finger_joints.iter()).enumerate() {
            out[j] = robot_q[i];
        }
    }
}

/// Names an XML element for an error message: `<joint name="panda_joint3">`.
fn describe(e: &xml::Element) -> String {
    match e.get_attribute("name", None) {
        Some(name) => format!("<{} name=\"{name}\">", e.name),
        None => format!("<{}>", e.name),
    }
}

/// Finds which element made urdf-rs fail (see the module docs).
fn diagnose(text: &str, source: &str, err: urdf_rs::UrdfError) -> UrdfError {
    let root: xml::Element = match text.parse() {
        Ok(root) => root,
        Err(e) => return UrdfError::Xml { file: source.to_owned(), message: e.to_string() },
    };
    let element_error = |element: String, message: String| UrdfError::Element { file: source.to_owned(), element, message };
    if root.name != "robot" {
        return element_error(describe(&root), "the root element must be <robot>".to_owned());
    }
    for child in root.children.iter().filter_map(|c| match c {
        xml::Xml::ElementNode(e) if e.name == "link" || e.name == "joint" => Some(e),
        _ => None,
    }) {
        let probe = format!("<robot name=\"probe\">{child}</robot>");
        if let Err(e) = urdf_rs::read_from_string(&probe) {
            return element_error(describe(child), e.to_string());
        }
    }
    element_error(describe(&root), err.to_string())
}

fn v3(v: &urdf_rs::Vec3) -> Vector {
    Vector::new(v[0] as f32, v[1] as f32, v[2] as f32)
}

/// URDF `<origin xyz rpy>`: fixed-axis roll-pitch-yaw, i.e. `Rz(yaw)·Ry(pitch)·Rx(roll)`.
fn urdf_pose(p: &urdf_rs::Pose) -> Pose {
    let rotation = Rotation::from_euler(rapier3d::math::glamx::glam::EulerRot::ZYX, p.rpy[2] as f32, p.rpy[1] as f32, p.rpy[0] as f32);
    Pose::from_parts(v3(&p.xyz), rotation)
}

fn build(robot: &urdf_rs::Robot, source: &str) -> Result<RobotModel, UrdfError> {
    let link_el = |name: &str| format!("<link name=\"{name}\">");
    let joint_el = |name: &str| format!("<joint name=\"{name}\">");
    let fail = |element: String, message: String| UrdfError::Element { file: source.to_owned(), element, message };
    let missing = |element: String| UrdfError::Missing { file: source.to_owned(), element };

    // Names are unique, references resolve, every link has at most one parent.
    let mut link_index: HashMap<&str, usize> = HashMap::new();
    for (i, l) in robot.links.iter().enumerate() {
        if link_index.insert(l.name.as_str(), i).is_some() {
            return Err(fail(link_el(&l.name), "link name used twice".into()));
        }
    }
    let mut parent_joint: Vec<Option<usize>> = vec![None; robot.links.len()];
    let mut joint_names: HashMap<&str, usize> = HashMap::new();
    for (j, joint) in robot.joints.iter().enumerate() {
        if joint_names.insert(joint.name.as_str(), j).is_some() {
            return Err(fail(joint_el(&joint.name), "joint name used twice".into()));
        }
        let parent = *link_index
            .get(joint.parent.link.as_str())
            .ok_or_else(|| fail(joint_el(&joint.name), format!("parent link \"{}\" is not defined", joint.parent.link)))?;
        let child = *link_index
            .get(joint.child.link.as_str())
            .ok_or_else(|| fail(joint_el(&joint.name), format!("child link \"{}\" is not defined", joint.child.link)))?;
        if parent == child {
            return Err(fail(joint_el(&joint.name), "parent and child are the same link".into()));
        }
        if let Some(other) = parent_joint[child] {
            return Err(fail(
                joint_el(&joint.name),
                format!("link \"{}\" already has parent joint \"{}\"", joint.child.link, robot.joints[other].name),
            ));
        }
        parent_joint[child] = Some(j);
    }
    let roots: Vec<usize> = (0..robot.links.len()).filter(|&i| parent_joint[i].is_none()).collect();
    let root = match roots.as_slice() {
        [r] => *r,
        [] => return Err(fail("<robot>".into(), "no root link (the joints form a loop)".into())),
        many => {
            let names: Vec<&str> = many.iter().map(|&i| robot.links[i].name.as_str()).collect();
            return Err(fail("<robot>".into(), format!("several root links {names:?}; a robot is one tree")));
        }
    };

    // Children of each link, in file order, for a deterministic traversal.
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); robot.links.len()];
    for (j, joint) in robot.joints.iter().enumerate() {
        children[link_index[joint.parent.link.as_str()]].push(j);
    }

    // Depth-first from the root: fixed joints merge into the parent's body.
    let mut link_body: Vec<Option<(usize, Pose)>> = vec![None; robot.links.len()];
    let mut bodies = vec![Body { name: robot.links[root].name.clone(), mass_properties: MassProperties::default(), parent_joint: None }];
    let mut joints: Vec<Joint> = Vec::new();
    let mut joint_of_urdf: Vec<Option<usize>> = vec![None; robot.joints.len()];
    link_body[root] = Some((0, Pose::IDENTITY));
    let mut stack = vec![root];
    let mut visited = 0;
    while let Some(l) = stack.pop() {
        visited += 1;
        let (body, pose_in_body) = link_body[l].expect("visited links have a body");
        for &j in children[l].iter().rev() {
            let uj = &robot.joints[j];
            let child = link_index[uj.child.link.as_str()];
            let origin = pose_in_body * urdf_pose(&uj.origin);
            let kind = match &uj.joint_type {
                urdf_rs::JointType::Fixed => {
                    link_body[child] = Some((body, origin));
                    stack.push(child);
                    continue;
                }
                urdf_rs::JointType::Revolute => JointKind::Revolute,
                urdf_rs::JointType::Prismatic => JointKind::Prismatic,
                other => {
                    return Err(fail(joint_el(&uj.name), format!("joint type {other:?} is not supported (fixed, revolute or prismatic)")))
                }
            };
            let axis = v3(&uj.axis.xyz);
            if !axis.is_finite() || axis.length() < 1e-6 {
                return Err(fail(joint_el(&uj.name), format!("axis {axis:?} is not a direction")));
            }
            let (lower, upper) = (uj.limit.lower as f32, uj.limit.upper as f32);
            if !(lower.is_finite() && upper.is_finite() && lower < upper) {
                return Err(fail(joint_el(&uj.name), format!("<limit lower=\"{lower}\" upper=\"{upper}\">: need finite lower < upper")));
            }
            let effort = uj.limit.effort as f32;
            if !(effort.is_finite() && effort > 0.0) {
                return Err(fail(joint_el(&uj.name), format!("<limit effort=\"{effort}\">: need a finite effort > 0")));
            }
            let velocity = uj.limit.velocity as f32;
            if !(velocity.is_finite() && velocity > 0.0) {
                return Err(fail(joint_el(&uj.name), format!("<limit velocity=\"{velocity}\">: need a finite velocity > 0")));
            }
            let child_body = bodies.len();
            joint_of_urdf[j] = Some(joints.len());
            bodies.push(Body { name: uj.child.link.clone(), mass_properties: MassProperties::default(), parent_joint: Some(joints.len()) });
            joints.push(Joint {
                name: uj.name.clone(),
                kind,
                parent: body,
                child: child_body,
                origin,
                axis: axis.normalize(),
                lower,
                upper,
                effort,
                velocity,
                mimic: None,
            });
            link_body[child] = Some((child_body, Pose::IDENTITY));
            stack.push(child);
        }
    }
    debug_assert_eq!(visited, robot.links.len(), "a tree with one root reaches every link");

    // `<mimic>` references, resolved now that every movable joint has its index.
    for (j, uj) in robot.joints.iter().enumerate() {
        let (Some(mimic), Some(me)) = (&uj.mimic, joint_of_urdf[j]) else { continue };
        let lead = joint_names
            .get(mimic.joint.as_str())
            .and_then(|&u| joint_of_urdf[u])
            .ok_or_else(|| fail(joint_el(&uj.name), format!("<mimic joint=\"{}\">: no such movable joint", mimic.joint)))?;
        let (multiplier, offset) = (mimic.multiplier.unwrap_or(1.0) as f32, mimic.offset.unwrap_or(0.0) as f32);
        if !(multiplier.is_finite() && offset.is_finite()) {
            return Err(fail(joint_el(&uj.name), format!("<mimic multiplier=\"{multiplier}\" offset=\"{offset}\">: need finite numbers")));
        }
        joints[me].mimic = Some(Mimic { joint: lead, multiplier, offset });
    }

    // Links: frames, shapes and mass.
    let mut links = Vec::with_capacity(robot.links.len());
    for (i, ul) in robot.links.iter().enumerate() {
        let (body, pose_in_body) = link_body[i].expect("every link was visited");
        let mut shapes = Vec::with_capacity(ul.collision.len());
        for c in &ul.collision {
            let positive = |what: &str, v: f64| {
                if v.is_finite() && v > 0.0 {
                    Ok(v as f32)
                } else {
                    Err(fail(link_el(&ul.name), format!("<collision>: {what} = {v}, need a finite value > 0")))
                }
            };
            let geometry = match &c.geometry {
                urdf_rs::Geometry::Box { size } => Geometry::Box {
                    half_extents: Vector::new(
                        positive("box size x", size[0])? / 2.0,
                        positive("box size y", size[1])? / 2.0,
                        positive("box size z", size[2])? / 2.0,
                    ),
                },
                urdf_rs::Geometry::Capsule { radius, length } => Geometry::Capsule {
                    radius: positive("capsule radius", *radius)?,
                    half_length: positive("capsule length", *length)? / 2.0,
                },
                urdf_rs::Geometry::Cylinder { radius, length } => Geometry::Cylinder {
                    radius: positive("cylinder radius", *radius)?,
                    half_length: positive("cylinder length", *length)? / 2.0,
                },
                urdf_rs::Geometry::Sphere { radius } => Geometry::Sphere { radius: positive("sphere radius", *radius)? },
                urdf_rs::Geometry::Mesh { filename, .. } => {
                    return Err(fail(
                        link_el(&ul.name),
                        format!("<collision> mesh \"{filename}\": only primitive shapes (box, capsule, cylinder, sphere) are supported"),
                    ))
                }
            };
            shapes.push(Shape { name: c.name.clone(), geometry, pose: urdf_pose(&c.origin) });
        }

        let inertial = &ul.inertial;
        let mass = inertial.mass.value as f32;
        if !(mass.is_finite() && mass >= 0.0) {
            return Err(fail(link_el(&ul.name), format!("<mass value=\"{mass}\">: need a finite mass >= 0")));
        }
        if mass > 0.0 {
            let t = &inertial.inertia;
            let inertia = Matrix::from_cols_array(&[
                t.ixx as f32,
                t.ixy as f32,
                t.ixz as f32,
                t.ixy as f32,
                t.iyy as f32,
                t.iyz as f32,
                t.ixz as f32,
                t.iyz as f32,
                t.izz as f32,
            ]);
            if !inertia.is_finite() || t.ixx <= 0.0 || t.iyy <= 0.0 || t.izz <= 0.0 {
                return Err(fail(link_el(&ul.name), "<inertia>: need finite values and a positive diagonal".into()));
            }
            let frame = pose_in_body * urdf_pose(&inertial.origin);
            // The inertia tensor is given in the inertial frame; express it in the link frame.
            let rot = Matrix::from_quat(frame.rotation);
            let inertia_body = rot * inertia * rot.transpose();
            bodies[body].mass_properties += MassProperties::with_inertia_matrix(frame.translation, mass, inertia_body);
        }
        links.push(Link { name: ul.name.clone(), body, pose_in_body, shapes });
    }
    for body in bodies.iter().skip(1) {
        let mass = body.mass_properties.mass();
        if mass.is_nan() || mass <= 0.0 {
            return Err(fail(
                link_el(&body.name),
                "a moving body needs a mass > 0 (<inertial><mass>) on it or on a link fixed to it".into(),
            ));
        }
    }

    // The names the lift task needs.
    let find_joint = |name: &str| {
        joints.iter().position(|j| j.name == name).ok_or_else(|| {
            if joint_names.contains_key(name) {
                fail(joint_el(name), "must be movable (revolute or prismatic)".into())
            } else {
                missing(joint_el(name))
            }
        })
    };
    let mut arm_joints = [0; ARM_DOF];
    for (slot, name) in arm_joints.iter_mut().zip(ARM_JOINTS) {
        *slot = find_joint(name)?;
    }
    let mut finger_joints = [0; FINGER_DOF];
    for (slot, name) in finger_joints.iter_mut().zip(FINGER_JOINTS) {
        *slot = find_joint(name)?;
    }
    let find_link = |name: &str| links.iter().position(|l: &Link| l.name == name).ok_or_else(|| missing(link_el(name)));
    let hand_link = find_link(HAND_LINK)?;
    let tcp_link = find_link(TCP_LINK)?;

    // The arm is one revolute chain from the root to the hand; the fingers slide on the hand.
    let mut expected_parent = 0;
    for &j in &arm_joints {
        let joint = &joints[j];
        if joint.kind != JointKind::Revolute {
            return Err(fail(joint_el(&joint.name), "arm joints must be revolute".into()));
        }
        if joint.parent != expected_parent {
            return Err(fail(
                joint_el(&joint.name),
                format!("must follow the previous arm joint (its parent is body \"{}\")", bodies[joint.parent].name),
            ));
        }
        expected_parent = joint.child;
    }
    let hand_body = links[hand_link].body;
    if hand_body != expected_parent {
        return Err(fail(link_el(HAND_LINK), "must be fixed to the child of panda_joint7".into()));
    }
    if links[tcp_link].body != hand_body {
        return Err(fail(link_el(TCP_LINK), "must be fixed to panda_hand".into()));
    }
    for &j in &finger_joints {
        let joint = &joints[j];
        if joint.kind != JointKind::Prismatic || joint.parent != hand_body {
            return Err(fail(joint_el(&joint.name), "finger joints must be prismatic joints on panda_hand".into()));
        }
    }
    if joints.len() != ROBOT_DOF {
        let extra: Vec<&str> = joints
            .iter()
            .enumerate()
            .filter(|(i, _)| !arm_joints.contains(i) && !finger_joints.contains(i))
            .map(|(_, j)| j.name.as_str())
            .collect();
        return Err(fail("<robot>".into(), format!("movable joints {extra:?} are not part of the lift robot")));
    }

    Ok(RobotModel {
        source: source.to_owned(),
        name: robot.name.clone(),
        bodies,
        joints,
        links,
        arm_joints,
        finger_joints,
        hand_link,
        tcp_link,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err_of(text: &str) -> String {
        RobotModel::from_urdf_str(text, "bad.urdf").unwrap_err().to_string()
    }

    #[test]
    fn embedded_franka_has_ten_bodies_and_nine_joints() {
        let m = RobotModel::embedded().unwrap();
        assert_eq!(m.bodies.len(), 10);
        assert_eq!(m.joints.len(), 9);
        assert_eq!(m.links[m.tcp_link].body, m.links[m.hand_link].body);
        let fingers = m.finger_joints.map(|j| &m.joints[j]);
        assert_eq!(fingers[1].mimic, Some(Mimic { joint: m.finger_joints[0], multiplier: 1.0, offset: 0.0 }));
        assert_eq!(m.joints[m.arm_joints[0]].effort, 87.0);
        assert_eq!(m.joints[m.arm_joints[6]].effort, 12.0);
        assert_eq!(fingers[0].effort, 200.0);
        // Link 7 carries link 8 and the hand: 0.74 + 0.73 kg.
        let b7 = m.joints[m.arm_joints[6]].child;
        assert!((m.bodies[b7].mass_properties.mass() - 1.47).abs() < 1e-5);
    }

    /// Franka's "ready" pose puts the flange at (0.307, 0, 0.590) with the hand pointing down:
    /// a check of the DH → URDF conversion against Franka's published forward kinematics.
    #[test]
    fn ready_pose_matches_franka_forward_kinematics() {
        let m = RobotModel::embedded().unwrap();
        let ready = [
            0.0,
            -std::f32::consts::FRAC_PI_4,
            0.0,
            -3.0 * std::f32::consts::FRAC_PI_4,
            0.0,
            std::f32::consts::FRAC_PI_2,
            std::f32::consts::FRAC_PI_4,
            0.0,
            0.0,
        ];
        let mut q = [0.0; 9];
        m.joints_from_robot_order(&ready, &mut q);
        let mut poses = vec![Pose::IDENTITY; m.bodies.len()];
        m.body_poses(Pose::IDENTITY, &q, &mut poses);
        let hand = poses[m.links[m.hand_link].body] * m.links[m.hand_link].pose_in_body;
        assert!((hand.translation - Vector::new(0.3069, 0.0, 0.5903)).length() < 1e-3, "{:?}", hand.translation);
        let z = hand.rotation * Vector::Z;
        assert!((z - Vector::new(0.0, 0.0, -1.0)).length() < 1e-4, "{z:?}");
        let tcp = poses[m.links[m.tcp_link].body] * m.links[m.tcp_link].pose_in_body;
        assert!((tcp.translation.z - (0.5903 - 0.1034)).abs() < 1e-3);
    }

    #[test]
    fn malformed_xml_names_the_position() {
        let e = err_of("<robot name=\"r\"><link name=\"a\"></robot>");
        assert!(e.starts_with("URDF bad.urdf: not well-formed XML"), "{e}");
    }

    #[test]
    fn bad_element_is_named() {
        let text = EMBEDDED_URDF.replace(
            r#"<limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.175"/>
  </joint>
  <link name="panda_link3">"#,
            r#"<limit lower="oops" upper="2.8973" effort="87" velocity="2.175"/>
  </joint>
  <link name="panda_link3">"#,
        );
        assert_ne!(text, EMBEDDED_URDF);
        let e = err_of(&text);
        assert!(e.contains("<joint name=\"panda_joint3\">"), "{e}");
    }

    #[test]
    fn missing_joint_is_named() {
        let text = EMBEDDED_URDF.replace("panda_joint5", "panda_jointX");
        let e = err_of(&text);
        assert!(e.contains("missing <joint name=\"panda_joint5\">"), "{e}");
    }

    #[test]
    fn unknown_parent_and_meshes_are_rejected() {
        let e = err_of(&EMBEDDED_URDF.replace("<parent link=\"panda_link5\"/>", "<parent link=\"nowhere\"/>"));
        assert!(e.contains("<joint name=\"panda_joint6\">: parent link \"nowhere\" is not defined"), "{e}");
        let e = err_of(
            &EMBEDDED_URDF
                .replace(r#"<geometry><box size="0.06 0.2 0.06"/></geometry>"#, r#"<geometry><mesh filename="hand.stl"/></geometry>"#),
        );
        assert!(e.contains("<link name=\"panda_hand\">: <collision> mesh \"hand.stl\""), "{e}");
    }

    #[test]
    fn missing_file_names_the_path() {
        let e = RobotModel::from_file(Path::new("/nonexistent/robot.urdf")).unwrap_err().to_string();
        assert!(e.starts_with("URDF /nonexistent/robot.urdf: cannot read the file"), "{e}");
    }
}
