//! One env's physics: a rapier3d world holding the robot (one multibody), the table and the cube.
//!
//! [`World::new`] builds it from a [`RobotModel`] and the [`EnvConfig`]:
//!
//! - **Robot.** One rigid body per [`crate::robot::Body`] (its mass properties from the URDF,
//!   colliders of density 0 so they add no mass), joined into one reduced-coordinate
//!   [`Multibody`] rooted at the fixed base. rapier inserts every joint at q = 0; the default pose
//!   is set afterwards by [`World::set_robot_state`]. Self-contacts are off (neighbouring links
//!   overlap by design), and only the links in `scene.colliding_links` get colliders at all.
//! - **Drives.** Each joint has a PD drive with the URDF effort limit as its largest force
//!   (arm: stiffness 80 / damping 4; fingers: 2000 / 100, from the config). It is built from
//!   rapier's implicit joint spring and joint damping, integrated inside the multibody's mass
//!   matrix like PhysX's implicit drives in Isaac Lab, so it adds no solver constraint
//!   (see [`World::step`] for the effort, velocity and joint limits). Each joint also carries
//!   the configured armature (reflected rotor inertia).
//! - **Fingers coupled.** A URDF `<mimic>` becomes a multibody DoF coupling
//!   `q_mimic = multiplier · q_lead + offset` (a bilateral velocity constraint), so the fingers
//!   move as one, like the real gripper's rack.
//! - **Gravity compensation.** With `control.gravity_compensation`, the robot links have gravity
//!   scale 0: the arm feels no weight of its own, which is exactly what the Franka's model-based
//!   gravity torques achieve when the model is exact. The cube keeps its weight, so a held cube
//!   still loads the arm through the pad contacts. (Computing compensating torques and adding them
//!   to the drives would give the same motion at the cost of an inverse-dynamics pass per step.)
//! - **Table.** A fixed box whose top is at z = 0; the world has no floor, a cube pushed off the
//!   table falls and the env terminates the episode.
//! - **Cube.** A dynamic box with the configured mass and friction. Grasping is friction only:
//!   nothing ever attaches the cube to the hand. It may sleep once at rest (`scene.cube_can_sleep`);
//!   the robot never sleeps (its drive targets change every step).
//!
//! Gravity is −z (rapier's default is −y). CCD is off: nothing here moves fast enough to tunnel
//! through 4 cm of cube or 5 cm of table in 0.01 s.

use rapier3d::prelude::*;
use shared::env_config::EnvConfig;

use crate::error::EnvError;
use crate::robot::{JointKind, RobotModel};

/// Half thickness of the table slab (m). Thick enough that nothing tunnels through it.
pub(crate) const TABLE_HALF_THICKNESS: f32 = 0.025;

/// Most robot DoFs a world supports (the lift robot has 9; a validated model has exactly 9).
const MAX_DOFS: usize = 16;

/// One joint's PD drive and limits.
#[derive(Clone, Copy, Debug)]
struct Drive {
    /// Link id inside the robot multibody.
    link: usize,
    /// Index of the DoF in the joint's spatial coordinates (`3` = AngX for revolute joints,
    /// `0` = LinX for prismatic ones: how rapier maps one-DoF joints, whose free axis is the
    /// local X of the joint frames).
    coord: usize,
    /// Index of the DoF in the multibody's generalized coordinates.
    dof: usize,
    /// PD stiffness (N·m/rad or N/m).
    stiffness: f32,
    /// Largest drive force (N·m or N): the URDF effort limit.
    max_force: f32,
    /// Largest joint speed (rad/s or m/s): the URDF velocity limit.
    max_velocity: f32,
    /// Joint limits (rad or m).
    lower: f32,
    upper: f32,
    /// Current PD target, inside the limits.
    target: f32,
}

/// A rapier world for one env. See the module docs.
pub struct World {
    physics: PhysicsWorld,
    /// The robot multibody.
    robot: MultibodyIndex,
    /// Rigid body of each robot body (same order as `RobotModel::bodies`).
    robot_bodies: Vec<RigidBodyHandle>,
    /// Drive of each robot joint (same order as `RobotModel::joints`).
    drives: Vec<Drive>,
    cube: RigidBodyHandle,
}

impl World {
    /// Builds the world with the robot at q = 0 and the cube at the spawn centre; call
    /// [`World::set_robot_state`] and [`World::set_cube`] before stepping.
    pub fn new(cfg: &EnvConfig, model: &RobotModel) -> Result<Self, EnvError> {
        let mut physics = PhysicsWorld::new();
        physics.narrow_phase = crate::contacts::narrow_phase();
        physics.gravity = Vector::new(0.0, 0.0, -cfg.scene.gravity);
        configure(&mut physics.integration_parameters, cfg);

        // Which bodies get colliders.
        let mut colliding_bodies = vec![false; model.bodies.len()];
        let mut colliding_links = vec![false; model.links.len()];
        for name in &cfg.scene.colliding_links {
            let l = model.link_index(name).ok_or_else(|| EnvError::ConfigVsRobot {
                field: "scene.colliding_links",
                message: format!("\"{name}\" is not a link of {}", model.source),
            })?;
            colliding_links[l] = true;
            colliding_bodies[model.links[l].body] = true;
        }
        let finger_bodies: Vec<usize> = model.finger_joints.iter().map(|&j| model.joints[j].child).collect();

        // Bodies at their q = 0 poses (forward kinematics overwrites them anyway).
        let zeros = vec![0.0; model.joints.len()];
        let mut poses = vec![Pose::IDENTITY; model.bodies.len()];
        model.body_poses(Pose::IDENTITY, &zeros, &mut poses);
        let gravity_scale = if cfg.control.gravity_compensation { 0.0 } else { 1.0 };
        let mut robot_bodies = Vec::with_capacity(model.bodies.len());
        for (b, body) in model.bodies.iter().enumerate() {
            let builder = if b == 0 { RigidBodyBuilder::fixed() } else { RigidBodyBuilder::dynamic() };
            let rb = builder
                .pose(poses[b])
                .additional_mass_properties(body.mass_properties)
                .gravity_scale(gravity_scale)
                .can_sleep(false)
                .build();
            robot_bodies.push(physics.bodies.insert(rb));
        }
        for (l, link) in model.links.iter().enumerate() {
            if !colliding_links[l] {
                continue;
            }
            let friction = if finger_bodies.contains(&link.body) { cfg.scene.pad_friction } else { cfg.scene.table_friction };
            for shape in &link.shapes {
                let (builder, shape_frame) = collider_for(shape.geometry);
                let collider = builder.position(link.pose_in_body * shape.pose * shape_frame).density(0.0).friction(friction).build();
                physics.colliders.insert_with_parent(collider, robot_bodies[link.body], &mut physics.bodies);
            }
        }

        // Joints, in tree order.
        for joint in &model.joints {
            let locked = match joint.kind {
                JointKind::Revolute => JointAxesMask::LOCKED_REVOLUTE_AXES,
                JointKind::Prismatic => JointAxesMask::LOCKED_PRISMATIC_AXES,
            };
            // The joint's free axis is the local X of both joint frames.
            let basis = Pose::from_rotation(GenericJoint::complete_ang_frame(joint.axis));
            let data =
                GenericJointBuilder::new(locked).local_frame1(joint.origin * basis).local_frame2(basis).contacts_enabled(false).build();
            physics
                .multibody_joints
                .insert(robot_bodies[joint.parent], robot_bodies[joint.child], data, false)
                .expect("a validated tree inserts as one multibody");
        }
        let robot = physics.multibody_joints.rigid_body_link(robot_bodies[0]).expect("the root is part of the multibody").multibody;
        let links: Vec<usize> =
            model.joints.iter().map(|j| physics.multibody_joints.rigid_body_link(robot_bodies[j.child]).expect("inserted").id).collect();
        let mb = physics.multibody_joints.get_multibody_mut(robot).expect("robot multibody");
        mb.set_self_contacts_enabled(false);
        mb.set_implicit_coriolis(cfg.solver.implicit_coriolis);
        // Resolve the fixed root now (rapier would do it in the first step): 9 DoFs from here on.
        mb.forward_kinematics(&physics.bodies, true);

        // The PD drives.
        let c = &cfg.control;
        let mut drives = Vec::with_capacity(model.joints.len());
        for (j, (joint, &link)) in model.joints.iter().zip(&links).enumerate() {
            let coord = match joint.kind {
                JointKind::Revolute => 3,
                JointKind::Prismatic => 0,
            };
            let finger = model.finger_joints.contains(&j);
            let (stiffness, damping, armature) = if finger {
                (c.finger_stiffness, c.finger_damping, c.finger_armature)
            } else {
                (c.arm_stiffness, c.arm_damping, c.arm_armature)
            };
            let dof = mb.link(link).expect("inserted").assembly_id();
            // The damping half of the PD: rapier integrates joint damping implicitly.
            mb.damping_mut()[dof] = damping;
            mb.armature_mut()[dof] = armature;
            drives.push(Drive {
                link,
                coord,
                dof,
                stiffness,
                max_force: joint.effort,
                max_velocity: joint.velocity,
                lower: joint.lower,
                upper: joint.upper,
                target: 0.0,
            });
        }
        for (joint, drive) in model.joints.iter().zip(&drives) {
            let Some(mimic) = joint.mimic else { continue };
            let lead = drives[mimic.joint];
            // One-DoF joints: the coupled DoF is the link's only free DoF (local index 0).
            mb.add_dof_coupling(MultibodyDofCoupling {
                link1: lead.link,
                dof1: 0,
                axis1: lead.coord,
                link2: drive.link,
                dof2: 0,
                axis2: drive.coord,
                coeff: mimic.multiplier,
                offset: mimic.offset,
            });
        }

        // Table: its top face at z = 0.
        let [cx, cy] = cfg.scene.table_center;
        let [hx, hy] = cfg.scene.table_half_extents;
        physics.colliders.insert(
            ColliderBuilder::cuboid(hx, hy, TABLE_HALF_THICKNESS)
                .translation(Vector::new(cx, cy, -TABLE_HALF_THICKNESS))
                .friction(cfg.scene.table_friction)
                .build(),
        );

        // Cube.
        let h = cfg.scene.cube_size / 2.0;
        let [sx, sy, sz] = cfg.scene.cube_spawn;
        let cube = physics
            .bodies
            .insert(RigidBodyBuilder::dynamic().translation(Vector::new(sx, sy, sz)).can_sleep(cfg.scene.cube_can_sleep).build());
        physics.colliders.insert_with_parent(
            ColliderBuilder::cuboid(h, h, h).mass(cfg.scene.cube_mass).friction(cfg.scene.cube_friction).build(),
            cube,
            &mut physics.bodies,
        );

        Ok(Self { physics, robot, robot_bodies, drives, cube })
    }

    /// Sets the PD target of robot joint `j` (rad or m, `RobotModel::joints` order). Targets
    /// beyond a joint limit are clamped to it (the joint could not go there anyway).
    pub fn set_target(&mut self, j: usize, target: f32) {
        let d = &mut self.drives[j];
        d.target = target.clamp(d.lower, d.upper);
    }

    /// Advances the physics by one `physics_dt`: updates the drives, steps rapier, then
    /// enforces the joint limits.
    ///
    /// The PD drive `τ = k·(target − q) − d·q̇` is rapier's implicit joint spring (rest point)
    /// plus implicit joint damping, so it costs no solver constraint and is stable at any gain.
    /// The effort limit clamps the spring part: the rest point is moved to within
    /// `max_force / k` of the current position. Joint speeds are clamped to the URDF velocity
    /// limits at the start of each step (Isaac Lab's actuators set PhysX's joint max velocity
    /// the same way), and to the speed that lands exactly on a joint limit (an inelastic stop).
    ///
    /// rapier's own limit constraint only reacts once a joint is already past its limit, so the
    /// limits are enforced here instead: a joint that ends the step beyond a limit (pushed there
    /// within the step by the motion of the other joints) is put back on it with its outward
    /// velocity removed. With the velocity clamp these corrections are rare and small
    /// (`joint_limits_are_never_exceeded` drives every joint into its limits).
    pub fn step(&mut self) {
        let dt = self.physics.integration_parameters.dt;
        let mb = self.physics.multibody_joints.get_multibody_mut(self.robot).expect("robot multibody");
        for d in &self.drives {
            let q = mb.link(d.link).expect("drive link").joint().coords()[d.coord];
            let v = &mut mb.generalized_velocity_mut()[d.dof];
            *v = v.clamp(-d.max_velocity, d.max_velocity).clamp((d.lower - q) / dt, (d.upper - q) / dt);
            let reach = d.max_force / d.stiffness;
            let rest = q + (d.target - q).clamp(-reach, reach);
            mb.link_mut(d.link).expect("drive link").joint.set_spring(d.coord, d.stiffness, rest);
        }
        {
            #[cfg(test)]
            let _rapier = crate::alloc_count::in_rapier();
            self.physics.step();
        }
        self.enforce_limits();
    }

    /// Puts joints found beyond their limits back on them (see [`World::step`]).
    fn enforce_limits(&mut self) {
        let mb = self.physics.multibody_joints.get_multibody_mut(self.robot).expect("robot multibody");
        let mut disp = [0.0; MAX_DOFS];
        let mut any = false;
        for d in &self.drives {
            let q = mb.link(d.link).expect("drive link").joint().coords()[d.coord];
            let v = &mut mb.generalized_velocity_mut()[d.dof];
            if q > d.upper {
                disp[d.dof] = d.upper - q;
                *v = v.min(0.0);
                any = true;
            } else if q < d.lower {
                disp[d.dof] = d.lower - q;
                *v = v.max(0.0);
                any = true;
            }
        }
        if any {
            #[cfg(test)]
            let _rapier = crate::alloc_count::in_rapier();
            mb.apply_displacements(&disp[..mb.ndofs()]);
            mb.forward_kinematics(&self.physics.bodies, false);
            mb.update_rigid_bodies(&mut self.physics.bodies, true);
        }
    }

    /// Position (rad or m) and velocity (rad/s or m/s) of robot joint `j`.
    pub fn joint_state(&self, j: usize) -> (f32, f32) {
        let d = self.drives[j];
        let mb = self.physics.multibody_joints.get_multibody(self.robot).expect("robot multibody");
        let link = mb.link(d.link).expect("drive link");
        (link.joint().coords()[d.coord], mb.generalized_velocity()[d.dof])
    }

    /// Teleports the robot to joint positions `q` (in `RobotModel::joints` order) at rest.
    pub fn set_robot_state(&mut self, q: &[f32]) {
        #[cfg(test)]
        let _rapier = crate::alloc_count::in_rapier();
        let mb = self.physics.multibody_joints.get_multibody_mut(self.robot).expect("robot multibody");
        let mut disp = [0.0; MAX_DOFS];
        for (j, d) in self.drives.iter().enumerate() {
            let link = mb.link(d.link).expect("drive link");
            disp[link.assembly_id()] = q[j] - link.joint().coords()[d.coord];
        }
        mb.apply_displacements(&disp[..mb.ndofs()]);
        mb.generalized_velocity_mut().fill(0.0);
        mb.forward_kinematics(&self.physics.bodies, false);
        mb.update_rigid_bodies(&mut self.physics.bodies, true);
    }

    /// Teleports the cube to `pose` (m, world = robot base frame), at rest.
    pub fn set_cube(&mut self, pose: Pose) {
        #[cfg(test)]
        let _rapier = crate::alloc_count::in_rapier();
        let rb = &mut self.physics.bodies[self.cube];
        rb.set_position(pose, true);
        rb.set_linvel(Vector::ZERO, true);
        rb.set_angvel(Vector::ZERO, true);
    }

    /// The cube's pose.
    pub fn cube_pose(&self) -> Pose {
        *self.physics.bodies[self.cube].position()
    }

    /// Whether rapier has put the cube to sleep (at rest long enough, if `scene.cube_can_sleep`).
    pub fn cube_is_sleeping(&self) -> bool {
        self.physics.bodies[self.cube].is_sleeping()
    }

    /// The cube's linear velocity (m/s).
    pub fn cube_linvel(&self) -> Vector {
        self.physics.bodies[self.cube].linvel()
    }

    /// World pose of robot body `b` (same indexing as `RobotModel::bodies`).
    pub fn body_pose(&self, b: usize) -> Pose {
        *self.physics.bodies[self.robot_bodies[b]].position()
    }
}

/// A rapier collider builder for a URDF primitive, and the pose of rapier's shape frame in the
/// URDF shape frame (rapier's cylinders are along y, URDF's along z).
fn collider_for(geometry: crate::robot::Geometry) -> (ColliderBuilder, Pose) {
    use crate::robot::Geometry;
    match geometry {
        Geometry::Box { half_extents: h } => (ColliderBuilder::cuboid(h.x, h.y, h.z), Pose::IDENTITY),
        Geometry::Capsule { radius, half_length } => (ColliderBuilder::capsule_z(half_length, radius), Pose::IDENTITY),
        Geometry::Sphere { radius } => (ColliderBuilder::ball(radius), Pose::IDENTITY),
        Geometry::Cylinder { radius, half_length } => {
            (ColliderBuilder::cylinder(half_length, radius), Pose::from_rotation(Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2)))
        }
    }
}

/// Applies the config's solver settings.
fn configure(p: &mut IntegrationParameters, cfg: &EnvConfig) {
    p.dt = cfg.physics_dt;
    p.num_solver_iterations = cfg.solver.iterations as usize;
    p.num_internal_pgs_iterations = cfg.solver.pgs_iterations as usize;
    p.num_internal_stabilization_iterations = cfg.solver.stabilization_iterations as usize;
    let (f, zeta) = (cfg.solver.contact_natural_frequency, cfg.solver.contact_damping_ratio);
    p.contact_softness = SpringCoefficients::new(f, zeta);
    // Against fixed bodies (the table) rapier uses twice the frequency by default; keep that.
    p.static_contact_softness = SpringCoefficients::new(2.0 * f, zeta);
    // CCD off entirely (see the module docs).
    p.max_ccd_substeps = 0;
    p.contact_recycling = cfg.solver.contact_recycling;
}

#[cfg(test)]
mod tests {
    use super::*;
    use rapier3d::na::{DMatrix, DVector};

    /// Uniform numbers in [-1, 1) from a 64-bit LCG seeded with `seed` (test matrices).
    fn uniform(mut seed: u64) -> impl FnMut() -> f32 {
        move || {
            seed = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        }
    }

    /// The in-place LU rapier's multibodies factor their mass matrices with (patched in
    /// `vendor/rapier3d`: nalgebra's `LU::new` allocated twice per factorization) gives the
    /// bits of nalgebra's `LU::new(block).solve_mut` — pivoting, a zero column, a leading block
    /// of a larger matrix, several right-hand sides, the sizes it solves on the stack (up to 16)
    /// and one above them — while one value is refactored at sizes that change and come back.
    #[test]
    fn rapiers_in_place_lu_gives_nalgebras_bits() {
        use rapier3d::dynamics::MassMatrixLu;
        use rapier3d::na::LU;
        let mut rnd = uniform(0x2545_f491_4f6c_dd1d);
        let mut lu = MassMatrixLu::default();
        let mut pivoted = 0;
        for (case, &(size, dim)) in [(1, 1), (3, 3), (9, 9), (12, 9), (9, 9), (5, 4), (2, 2), (9, 9), (16, 16), (20, 18)].iter().enumerate()
        {
            let mut m = DMatrix::<f32>::from_fn(size, size, |_, _| rnd());
            if case == 4 {
                m.column_mut(3).fill(0.0); // singular: no pivot in column 3
            }
            if case == 7 {
                // A mass matrix: symmetric, positive definite.
                let a = m.clone();
                m = &a * a.transpose() + DMatrix::<f32>::identity(size, size) * 0.1;
            }
            lu.factor(&m, dim);
            let reference = LU::new(m.view((0, 0), (dim, dim)).into_owned());
            let b = DMatrix::<f32>::from_fn(dim, 3, |_, _| rnd());
            let (mut got, mut want) = (b.clone(), b.clone());
            assert_eq!(lu.solve_mut(&mut got), reference.solve_mut(&mut want), "case {case}: the singular flag differs");
            let (g, w): (Vec<u32>, Vec<u32>) = (got.iter().map(|x| x.to_bits()).collect(), want.iter().map(|x| x.to_bits()).collect());
            assert_eq!(g, w, "case {case} ({size}x{size}, block {dim}): {got} against {want}");
            let order = DVector::<f32>::from_fn(dim, |i, _| i as f32);
            let mut permuted = order.clone();
            reference.p().permute_rows(&mut permuted);
            pivoted += (permuted != order) as usize;
        }
        assert!(pivoted >= 4, "only {pivoted} cases pivoted");
    }

    /// After `invert` (what rapier's solver calls in a step with contacts on the arm; patched
    /// in `vendor/rapier3d`) `solve_mut` is a product with `M⁻¹`: it solves mass matrices of
    /// sizes 1–16 to within rounding of the factors' answers, a singular matrix keeps the
    /// factors' `false`, and the next `factor` drops the inverse (nalgebra's bits again).
    #[test]
    fn rapiers_inverted_mass_matrix_solves_like_its_factors() {
        use rapier3d::dynamics::MassMatrixLu;
        use rapier3d::na::LU;
        let mut rnd = uniform(0x9e37_79b9_7f4a_7c15);
        let mut lu = MassMatrixLu::default();
        for dim in [1, 2, 5, 9, 16] {
            let a = DMatrix::<f32>::from_fn(dim, dim, |_, _| rnd());
            let m = &a * a.transpose() + DMatrix::<f32>::identity(dim, dim) * 0.5;
            let b = DMatrix::<f32>::from_fn(dim, 3, |_, _| rnd());
            lu.factor(&m, dim);
            let mut want = b.clone();
            assert!(lu.solve_mut(&mut want));
            lu.invert();
            let mut got = b.clone();
            assert!(lu.solve_mut(&mut got));
            let err = (&got - &want).amax() / want.amax();
            assert!(err < 1e-4, "size {dim}: {got} against the factors' {want} (relative error {err})");
            let residual = (&m * &got - &b).amax() / b.amax();
            assert!(residual < 1e-4, "size {dim}: M x - b is {residual} of b");
            // A new factorization drops the inverse.
            let m2 = DMatrix::<f32>::from_fn(dim, dim, |_, _| rnd()) + DMatrix::<f32>::identity(dim, dim) * 3.0;
            lu.factor(&m2, dim);
            let (mut got, mut want) = (b.clone(), b.clone());
            assert_eq!(lu.solve_mut(&mut got), LU::new(m2.clone()).solve_mut(&mut want));
            assert_eq!(got, want, "size {dim}: after a new factor, not nalgebra's bits");
        }
        let mut singular = DMatrix::<f32>::identity(4, 4);
        singular.column_mut(2).fill(0.0);
        lu.factor(&singular, 4);
        lu.invert();
        assert!(!lu.solve_mut(&mut DMatrix::<f32>::from_element(4, 1, 1.0)), "a singular matrix solved");
    }

    /// The joint-space mass matrix rapier factors for the robot (rapier's own code, patched in
    /// `vendor/rapier3d`) is `M = Σᵢ Jᵢᵀ · diag(mᵢ, mᵢ, mᵢ, Iᵢ) · Jᵢ + diag(armature)`, summed here
    /// link by link from the public body jacobians, masses and world inertias: solving rapier's
    /// factors against `M · q̇` gives back `q̇`, in a bent pose with every joint moving.
    #[test]
    fn the_robots_mass_matrix_is_the_sum_of_its_links_inertias() {
        let cfg = EnvConfig::default();
        let model = RobotModel::embedded().unwrap();
        let mut world = World::new(&cfg, &model).unwrap();
        let q: Vec<f32> = (0..model.joints.len()).map(|j| if j < 7 { 0.6 * ((j as f32) * 1.7).sin() } else { 0.02 }).collect();
        world.set_robot_state(&q);
        // rapier computes the bodies' mass properties from their colliders in its first step.
        world.step();
        let PhysicsWorld { bodies, multibody_joints, .. } = &mut world.physics;
        let mb = multibody_joints.get_multibody_mut(world.robot).unwrap();
        // Forward kinematics, then the mass matrix with dt = 0 (no damping or spring terms).
        let inv_diag = mb.dof_inverse_inertia(bodies);
        let n = mb.ndofs();
        assert_eq!(n, 9);

        let mut m = DMatrix::<f32>::from_diagonal(mb.armature());
        let mut total = 0.0;
        for (i, link) in mb.links().enumerate() {
            let rb = &bodies[link.rigid_body_handle()];
            total += rb.mass();
            let w = rb.mass_properties().effective_angular_inertia();
            let inertia = [[w.m11, w.m12, w.m13], [w.m12, w.m22, w.m23], [w.m13, w.m23, w.m33]];
            let mut d = DMatrix::<f32>::zeros(6, 6);
            for k in 0..3 {
                d[(k, k)] = rb.mass();
                for l in 0..3 {
                    d[(3 + k, 3 + l)] = inertia[k][l];
                }
            }
            let j = DMatrix::<f32>::from_column_slice(6, n, mb.body_jacobian(i).as_slice());
            m += j.transpose() * d * &j;
        }
        assert!(total > 10.0, "the links weigh {total} kg");
        let qd = DVector::<f32>::from_fn(n, |i, _| 0.5 + 0.3 * (i as f32 * 2.3).cos());
        let mut x = &m * &qd;
        assert!(mb.inv_augmented_mass().solve_mut(&mut x), "rapier's mass matrix is singular");
        let err = (&x - &qd).norm() / qd.norm();
        assert!(err < 1e-4, "M⁻¹ (M q̇) = {x} for q̇ = {qd} (relative error {err})");
        // And its inverse's diagonal is what the reference gives.
        let m_inv = m.try_inverse().unwrap();
        for k in 0..n {
            let rel = (inv_diag[k] - m_inv[(k, k)]).abs() / m_inv[(k, k)];
            assert!(rel < 1e-3, "diag(M⁻¹)[{k}] = {} against {}", inv_diag[k], m_inv[(k, k)]);
        }
    }
}
