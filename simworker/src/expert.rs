//! The scripted expert: the demonstration source for BC/ArCHer and the proof that the grasp is
//! physical.
//!
//! It acts from the observation alone (joint positions and velocities, cube position, goal)
//! plus a small per-env memory, and outputs the same 8-float action a policy does, so it runs
//! through exactly the path a learned policy takes. Per env it walks through [`Phase`]s:
//!
//! | phase      | TCP target                                  | gripper | next when                       |
//! |------------|---------------------------------------------|---------|---------------------------------|
//! | `Approach` | `hover` above the cube, pointing down       | open    | TCP within 1 cm of the target   |
//! | `Descend`  | the cube centre                             | open    | TCP within 8 mm                 |
//! | `Close`    | (hold)                                      | closed  | `close_steps` have passed       |
//! | `Lift`     | straight up by `lift_height`                | closed  | within 2 cm; cube lost → `Approach` |
//! | `Carry`    | the goal (cube held where it is in the hand)| closed  | cube lost → `Approach`          |
//!
//! Motion is resolved-rate: a TCP setpoint moves toward the phase target on a trapezoidal
//! speed profile (0.5 m/s, 2.5 m/s²), the hand orientation turns the same way to "pointing down,
//! fingers closing along y", and damped-least-squares IK ([`ArmKinematics::dls_step`]) turns the
//! setpoint into a commanded arm configuration `q_cmd`, which becomes the action
//! `(q_cmd + lead − damping − q_default) / action_scale` (a velocity lead for the PD's lag, and
//! extra damping from the observed joint velocities: the arm's own PD is underdamped). `q_cmd` is the expert's memory: it starts at the
//! observed pose and then evolves smoothly, so the actions are smooth. Optional Gaussian noise on
//! the arm actions (per-env RNG) diversifies demonstrations.

use rand_distr::{Distribution, Normal};
use rand_pcg::Pcg64;
use rapier3d::math::{Pose, Rotation, Vector};
use rayon::prelude::*;
use shared::env_config::EnvConfig;
use shared::layout::{ACT_DIM, ARM_DOF, FINGER_DOF, GRIPPER_ACTION, OBS_DIM};

use crate::kinematics::{arm_q_from_obs, ArmKinematics};
use crate::robot::RobotModel;

/// RNG stream domain of the expert's noise (distinct from the envs').
const EXPERT_STREAM: u128 = 0xe7_u128 << 64;

/// Where an env's episode is in the expert's script. See the module docs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// Moving above the cube with the gripper open.
    Approach,
    /// Lowering the TCP onto the cube centre.
    Descend,
    /// Closing the fingers.
    Close,
    /// Raising the cube off the table.
    Lift,
    /// Carrying the cube to the goal and holding it there.
    Carry,
}

/// Tunables of the script (m, m/s, rad/s, control steps).
#[derive(Clone, Copy, Debug)]
struct Script {
    hover: f32,
    lift_height: f32,
    speed: f32,
    accel: f32,
    turn_rate: f32,
    turn_accel: f32,
    close_steps: u32,
    lost_distance: f32,
    extra_damping: f32,
    lambda: f32,
    rest_gain: f32,
    ik_iterations: usize,
    limit_margin: f32,
}

const SCRIPT: Script = Script {
    hover: 0.06,
    lift_height: 0.08,
    speed: 0.5,
    accel: 2.5,
    turn_rate: 2.0,
    turn_accel: 10.0,
    close_steps: 15,
    lost_distance: 0.03,
    extra_damping: 6.0,
    lambda: 0.02,
    rest_gain: 0.02,
    ik_iterations: 2,
    limit_margin: 0.05,
};

/// Per-env memory.
#[derive(Clone, Debug)]
struct Memory {
    phase: Phase,
    /// Control steps spent in the current phase.
    timer: u32,
    /// Whether `q_cmd`/the setpoint have been initialised from an observation this episode.
    started: bool,
    q_cmd: [f32; ARM_DOF],
    /// `q_cmd` of the previous step, for the velocity lead.
    q_prev: [f32; ARM_DOF],
    setpoint: Pose,
    /// Setpoint linear velocity (m/s) and turn rate (rad/s), acceleration-limited.
    setpoint_vel: Vector,
    turn: f32,
    /// Where the lift started (the TCP position at the grasp).
    grasp_tcp: Vector,
    rng: Pcg64,
}

/// The scripted expert for a batch of envs. See the module docs.
pub struct Expert {
    kin: ArmKinematics,
    q_default: [f32; ARM_DOF],
    action_scale: f32,
    control_dt: f32,
    lead: f32,
    extra_damping_gain: f32,
    noise: Option<Normal<f32>>,
    down: Rotation,
    envs: Vec<Memory>,
}

impl Expert {
    /// An expert for `num_envs` envs of `model` under `cfg`; `noise_std` (action units, 0 for
    /// none) perturbs the arm actions with per-env streams seeded from `seed`.
    pub fn new(cfg: &EnvConfig, model: &RobotModel, num_envs: usize, seed: u64, noise_std: f32) -> Self {
        let envs = (0..num_envs)
            .map(|i| Memory {
                phase: Phase::Approach,
                timer: 0,
                started: false,
                q_cmd: [0.0; ARM_DOF],
                q_prev: [0.0; ARM_DOF],
                setpoint: Pose::IDENTITY,
                setpoint_vel: Vector::ZERO,
                turn: 0.0,
                grasp_tcp: Vector::ZERO,
                rng: Pcg64::new(seed as u128, EXPERT_STREAM | i as u128),
            })
            .collect();
        Self {
            kin: ArmKinematics::new(model),
            q_default: cfg.control.default_joint_pos,
            action_scale: cfg.control.action_scale,
            control_dt: cfg.control_dt(),
            lead: cfg.control.arm_damping / cfg.control.arm_stiffness,
            extra_damping_gain: SCRIPT.extra_damping / cfg.control.arm_stiffness,
            noise: (noise_std > 0.0).then(|| Normal::new(0.0, noise_std).expect("a finite std > 0")),
            // Hand z down, hand x along the base x, fingers closing along y.
            down: Rotation::from_rotation_x(std::f32::consts::PI),
            envs,
        }
    }

    /// Number of envs.
    pub fn num_envs(&self) -> usize {
        self.envs.len()
    }

    /// Tells the expert that env `env`'s episode ended (the env reset itself); its memory
    /// restarts from the next observation.
    pub fn episode_ended(&mut self, env: usize) {
        let m = &mut self.envs[env];
        m.phase = Phase::Approach;
        m.timer = 0;
        m.started = false;
    }

    /// The phase env `env` is in.
    pub fn phase(&self, env: usize) -> Phase {
        self.envs[env].phase
    }

    /// Actions (`N×8`) for observations (`N×36`), envs in parallel.
    pub fn act(&mut self, obs: &[f32], out: &mut [f32]) {
        let n = self.envs.len();
        assert_eq!(obs.len(), n * OBS_DIM, "obs must be num_envs × {OBS_DIM}");
        assert_eq!(out.len(), n * ACT_DIM, "out must be num_envs × {ACT_DIM}");
        let ctx = Context {
            kin: &self.kin,
            q_default: &self.q_default,
            action_scale: self.action_scale,
            dt: self.control_dt,
            lead: self.lead,
            extra_damping_gain: self.extra_damping_gain,
            noise: self.noise,
            down: self.down,
        };
        self.envs.par_iter_mut().zip(obs.par_chunks(OBS_DIM)).zip(out.par_chunks_mut(ACT_DIM)).for_each(|((m, o), a)| ctx.act_one(m, o, a));
    }
}

/// The read-only part of the expert, shared by the per-env workers.
struct Context<'a> {
    kin: &'a ArmKinematics,
    q_default: &'a [f32; ARM_DOF],
    action_scale: f32,
    dt: f32,
    lead: f32,
    extra_damping_gain: f32,
    noise: Option<Normal<f32>>,
    down: Rotation,
}

impl Context<'_> {
    fn act_one(&self, m: &mut Memory, obs: &[f32], action: &mut [f32]) {
        let q = arm_q_from_obs(obs, self.q_default);
        let cube = Vector::new(obs[18], obs[19], obs[20]);
        let goal = Vector::new(obs[21], obs[22], obs[23]);
        let tcp = self.kin.tcp(&q).pose.translation;
        if !m.started {
            m.started = true;
            m.q_cmd = q;
            m.q_prev = q;
            m.setpoint = self.kin.tcp(&q).pose;
            m.setpoint_vel = Vector::ZERO;
            m.turn = 0.0;
        }

        // Phase transitions, then the phase's target.
        let s = &SCRIPT;
        m.timer += 1;
        let to = |m: &mut Memory, p: Phase| {
            m.phase = p;
            m.timer = 0;
        };
        let hover = cube + Vector::new(0.0, 0.0, s.hover);
        match m.phase {
            Phase::Approach if (tcp - hover).length() < 0.01 => to(m, Phase::Descend),
            Phase::Descend if (tcp - cube).length() < 0.008 => to(m, Phase::Close),
            Phase::Close if m.timer >= s.close_steps => {
                m.grasp_tcp = tcp;
                to(m, Phase::Lift)
            }
            Phase::Lift | Phase::Carry if (cube - tcp).length() > s.lost_distance => to(m, Phase::Approach),
            Phase::Lift if (tcp - (m.grasp_tcp + Vector::new(0.0, 0.0, s.lift_height))).length() < 0.02 => to(m, Phase::Carry),
            _ => {}
        }
        let (target, closed) = match m.phase {
            Phase::Approach => (hover, false),
            Phase::Descend => (cube, false),
            Phase::Close => (m.setpoint.translation, true),
            Phase::Lift => (m.grasp_tcp + Vector::new(0.0, 0.0, s.lift_height), true),
            // Put the cube (not the TCP) on the goal: keep the cube's offset in the hand.
            Phase::Carry => (goal + (tcp - cube), true),
        };

        // Move the setpoint toward the target on a trapezoidal speed profile: accelerate at
        // `accel` up to `speed`, brake so as to stop on the target.
        let dt = self.dt;
        let d = target - m.setpoint.translation;
        let dist = d.length();
        let v_want = if dist > 1e-9 { d * (s.speed.min((2.0 * s.accel * dist).sqrt()).min(dist / dt) / dist) } else { Vector::ZERO };
        m.setpoint_vel += (v_want - m.setpoint_vel).clamp_length_max(s.accel * dt);
        m.setpoint.translation += m.setpoint_vel * dt;
        // The same profile for the hand orientation, toward "pointing down".
        let angle = m.setpoint.rotation.angle_between(self.down);
        let rate_want = s.turn_rate.min((2.0 * s.turn_accel * angle).sqrt()).min(angle / dt);
        m.turn += (rate_want - m.turn).clamp(-s.turn_accel * dt, s.turn_accel * dt);
        if angle > 1e-6 {
            m.setpoint.rotation = m.setpoint.rotation.slerp(self.down, (m.turn * dt / angle).min(1.0));
        }

        // IK on the commanded configuration.
        let (lower, upper) = self.kin.limits();
        for _ in 0..s.ik_iterations {
            let state = self.kin.tcp(&m.q_cmd);
            let dq = self.kin.dls_step(&state, &m.q_cmd, &m.setpoint, s.lambda, self.q_default, s.rest_gain);
            for k in 0..ARM_DOF {
                m.q_cmd[k] = (m.q_cmd[k] + dq[k]).clamp(lower[k] + s.limit_margin, upper[k] - s.limit_margin);
            }
        }

        // The PD lags a moving target by `damping/stiffness · q̇_cmd`: lead by that much. And
        // the arm's own PD (stiffness 80, damping 4) is underdamped (ζ ≈ 0.2 at the shoulder):
        // it would ring ±4 cm for a second after each move, so the target also backs off by
        // `extra_damping/stiffness · q̇` (measured): effective damping 4 + 6.
        for k in 0..ARM_DOF {
            let lead = self.lead * (m.q_cmd[k] - m.q_prev[k]) / self.dt;
            let damp = self.extra_damping_gain * obs[ARM_DOF + FINGER_DOF + k];
            let noise = self.noise.map_or(0.0, |n| n.sample(&mut m.rng));
            action[k] = (m.q_cmd[k] + lead - damp - self.q_default[k]) / self.action_scale + noise;
        }
        m.q_prev = m.q_cmd;
        action[GRIPPER_ACTION] = if closed { -1.0 } else { 1.0 };
    }
}
