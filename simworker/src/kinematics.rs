//! Arm kinematics for the scripted expert: forward kinematics of the TCP, its geometric
//! Jacobian, and one damped-least-squares (DLS) IK step — computed from the [`RobotModel`] (whose
//! joint origins are the Franka's DH parameters), never from the physics engine, so the expert can
//! be run from observations alone. Fixed-size arithmetic, no allocation.

use rapier3d::math::{Pose, Rotation, Vector};
use shared::layout::{ARM_DOF, ROBOT_DOF};

use crate::robot::RobotModel;

/// The arm's kinematic chain from the base to the TCP (the finger joints do not move the TCP).
#[derive(Clone, Debug)]
pub struct ArmKinematics {
    /// Joint frames at q = 0 relative to the previous joint's child frame (the first relative to
    /// the base).
    origins: [Pose; ARM_DOF],
    /// Joint axes in their joint frames.
    axes: [Vector; ARM_DOF],
    /// TCP in the last arm body's frame.
    tcp: Pose,
    /// Joint limits (rad).
    lower: [f32; ARM_DOF],
    upper: [f32; ARM_DOF],
}

/// TCP pose and its Jacobian at one arm configuration.
#[derive(Clone, Copy, Debug)]
pub struct TcpState {
    /// TCP pose in the base frame.
    pub pose: Pose,
    /// Geometric Jacobian: rows 0–2 linear velocity, rows 3–5 angular velocity (base frame), per
    /// unit joint velocity.
    pub jacobian: [[f32; ARM_DOF]; 6],
}

impl ArmKinematics {
    /// Extracts the arm chain of a validated model (its arm joints form one chain from the base).
    pub fn new(model: &RobotModel) -> Self {
        let mut origins = [Pose::IDENTITY; ARM_DOF];
        let mut axes = [Vector::Z; ARM_DOF];
        let mut lower = [0.0; ARM_DOF];
        let mut upper = [0.0; ARM_DOF];
        for (i, &j) in model.arm_joints.iter().enumerate() {
            let joint = &model.joints[j];
            origins[i] = joint.origin;
            axes[i] = joint.axis;
            lower[i] = joint.lower;
            upper[i] = joint.upper;
        }
        let tcp = model.links[model.tcp_link].pose_in_body;
        Self { origins, axes, tcp, lower, upper }
    }

    /// Joint limits (rad): `(lower, upper)`.
    pub fn limits(&self) -> (&[f32; ARM_DOF], &[f32; ARM_DOF]) {
        (&self.lower, &self.upper)
    }

    /// TCP pose and Jacobian at arm joint positions `q` (rad).
    pub fn tcp(&self, q: &[f32; ARM_DOF]) -> TcpState {
        let mut frame = Pose::IDENTITY;
        let mut axis_world = [Vector::ZERO; ARM_DOF];
        let mut origin_world = [Vector::ZERO; ARM_DOF];
        for i in 0..ARM_DOF {
            frame *= self.origins[i];
            axis_world[i] = frame.rotation * self.axes[i];
            origin_world[i] = frame.translation;
            frame *= Pose::from_rotation(Rotation::from_axis_angle(self.axes[i], q[i]));
        }
        let pose = frame * self.tcp;
        let mut jacobian = [[0.0; ARM_DOF]; 6];
        for i in 0..ARM_DOF {
            let v = axis_world[i].cross(pose.translation - origin_world[i]);
            let w = axis_world[i];
            for (r, x) in [v.x, v.y, v.z, w.x, w.y, w.z].into_iter().enumerate() {
                jacobian[r][i] = x;
            }
        }
        TcpState { pose, jacobian }
    }

    /// One DLS step toward `target`: the joint change `dq` that best moves the TCP by the pose
    /// error (position error `dx` in m, orientation error as a rotation vector in rad), with
    /// damping `lambda` and a null-space pull `rest_gain · (q_rest − q)` that keeps the elbow
    /// away from its limits. Returns `dq`.
    pub fn dls_step(
        &self,
        state: &TcpState,
        q: &[f32; ARM_DOF],
        target: &Pose,
        lambda: f32,
        q_rest: &[f32; ARM_DOF],
        rest_gain: f32,
    ) -> [f32; ARM_DOF] {
        let dx = target.translation - state.pose.translation;
        let r = target.rotation * state.pose.rotation.inverse();
        // The shortest rotation (q and −q are the same rotation).
        let dr = if r.w < 0.0 { -r } else { r }.to_scaled_axis();
        let e = [dx.x, dx.y, dx.z, dr.x, dr.y, dr.z];
        let j = &state.jacobian;

        // A = J Jᵀ + λ² I (6×6, symmetric positive definite), solve A y = e, dq = Jᵀ y.
        let mut a = [[0.0f32; 6]; 6];
        for r in 0..6 {
            for c in 0..6 {
                a[r][c] = (0..ARM_DOF).map(|k| j[r][k] * j[c][k]).sum();
            }
            a[r][r] += lambda * lambda;
        }
        let y = solve_spd6(a, e);
        let mut dq = [0.0; ARM_DOF];
        for (k, d) in dq.iter_mut().enumerate() {
            *d = (0..6).map(|r| j[r][k] * y[r]).sum();
        }

        // Null space: project the rest-pose pull through (I − J⁺J), with J⁺ = Jᵀ A⁻¹.
        let mut pull = [0.0; ARM_DOF];
        for k in 0..ARM_DOF {
            pull[k] = rest_gain * (q_rest[k] - q[k]);
        }
        let mut jp = [0.0f32; 6];
        for (r, v) in jp.iter_mut().enumerate() {
            *v = (0..ARM_DOF).map(|k| j[r][k] * pull[k]).sum();
        }
        let yp = solve_spd6(a, jp);
        for k in 0..ARM_DOF {
            dq[k] += pull[k] - (0..6).map(|r| j[r][k] * yp[r]).sum::<f32>();
        }
        dq
    }
}

/// Solves `a x = b` for a 6×6 symmetric positive definite `a` (Cholesky).
#[allow(clippy::needless_range_loop)] // Index arithmetic reads like the textbook algorithm.
fn solve_spd6(mut a: [[f32; 6]; 6], b: [f32; 6]) -> [f32; 6] {
    for c in 0..6 {
        let mut d = a[c][c];
        for k in 0..c {
            d -= a[c][k] * a[c][k];
        }
        let d = d.max(1e-12).sqrt();
        a[c][c] = d;
        for r in c + 1..6 {
            let mut s = a[r][c];
            for k in 0..c {
                s -= a[r][k] * a[c][k];
            }
            a[r][c] = s / d;
        }
    }
    let mut y = b;
    for r in 0..6 {
        for k in 0..r {
            y[r] -= a[r][k] * y[k];
        }
        y[r] /= a[r][r];
    }
    for r in (0..6).rev() {
        for k in r + 1..6 {
            y[r] -= a[k][r] * y[k];
        }
        y[r] /= a[r][r];
    }
    y
}

/// Arm joint positions (absolute, rad) from an observation's relative joint positions.
pub fn arm_q_from_obs(obs: &[f32], q_default: &[f32; ARM_DOF]) -> [f32; ARM_DOF] {
    let mut q = [0.0; ARM_DOF];
    for i in 0..ARM_DOF {
        q[i] = obs[i] + q_default[i];
    }
    q
}

/// Finger positions (m) from an observation.
pub fn fingers_from_obs(obs: &[f32], finger_default: f32) -> [f32; ROBOT_DOF - ARM_DOF] {
    [obs[ARM_DOF] + finger_default, obs[ARM_DOF + 1] + finger_default]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The kinematics agree with the model's forward kinematics, and the Jacobian with finite
    /// differences.
    #[test]
    fn tcp_and_jacobian_are_consistent() {
        let model = RobotModel::embedded().unwrap();
        let kin = ArmKinematics::new(&model);
        let q = [0.1, -0.5, 0.2, -2.2, 0.1, 1.9, 0.6];
        let s = kin.tcp(&q);

        let mut full = [0.0; ROBOT_DOF];
        full[..ARM_DOF].copy_from_slice(&q);
        let mut qm = vec![0.0; model.joints.len()];
        model.joints_from_robot_order(&full, &mut qm);
        let mut poses = vec![Pose::IDENTITY; model.bodies.len()];
        model.body_poses(Pose::IDENTITY, &qm, &mut poses);
        let tcp = &model.links[model.tcp_link];
        let expected = poses[tcp.body] * tcp.pose_in_body;
        assert!((s.pose.translation - expected.translation).length() < 1e-5);

        let h = 1e-3;
        for k in 0..ARM_DOF {
            let mut qp = q;
            qp[k] += h;
            let sp = kin.tcp(&qp);
            let dv = (sp.pose.translation - s.pose.translation) / h;
            let dw = (sp.pose.rotation * s.pose.rotation.inverse()).to_scaled_axis() / h;
            let col = [dv.x, dv.y, dv.z, dw.x, dw.y, dw.z];
            for (r, c) in col.iter().enumerate() {
                assert!((c - s.jacobian[r][k]).abs() < 5e-3, "J[{r}][{k}] {} vs {c}", s.jacobian[r][k]);
            }
        }
    }

    #[test]
    fn dls_converges_to_a_reachable_pose() {
        let model = RobotModel::embedded().unwrap();
        let kin = ArmKinematics::new(&model);
        let rest = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8];
        let target = kin.tcp(&[0.3, -0.2, -0.1, -2.0, 0.2, 1.9, 1.0]).pose;
        let mut q = rest;
        for _ in 0..100 {
            let s = kin.tcp(&q);
            let dq = kin.dls_step(&s, &q, &target, 0.05, &rest, 0.0);
            for k in 0..ARM_DOF {
                q[k] += dq[k];
            }
        }
        let s = kin.tcp(&q);
        assert!((s.pose.translation - target.translation).length() < 1e-4);
        let err = (target.rotation * s.pose.rotation.inverse()).to_scaled_axis().length();
        assert!(err < 1e-3 || (std::f32::consts::TAU - err) < 1e-3, "orientation error {err}");
    }
}
