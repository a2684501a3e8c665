//! The scripted expert: the demonstration source for BC/ArCHer and the proof that the grasp is
//! physical.
//!
//! It acts from the observation alone (joint positions, cube position, goal) plus a small
//! per-env memory, and outputs the same 8-float action a policy does, so it runs through exactly
//! the path a learned policy takes. Per env it walks through [`Phase`]s:
//!
//! | phase      | TCP target                                  | gripper | next when                       |
//! |------------|---------------------------------------------|---------|---------------------------------|
//! | `Approach` | `hover` above the cube, pointing down       | open    | TCP within 1 cm of the target   |
//! | `Descend`  | the cube centre                             | open    | TCP within 5 mm                 |
//! | `Close`    | (hold)                                      | closed  | `close_steps` have passed       |
//! | `Lift`     | straight up by `lift_height`                | closed  | reached; cube lost → `Approach` |
//! | `Carry`    | the goal (cube held where it is in the hand)| closed  | cube lost → `Approach`          |
//!
//! Motion is resolved-rate: a TCP setpoint moves toward the phase target at bounded speed
//! (slowing down over the last centimetres), the hand orientation slerps to "pointing down,
//! fingers closing along y", and damped-least-squares IK ([`ArmKinematics::dls_step`]) turns the
//! setpoint into a commanded arm configuration `q_cmd`, which becomes the action
//! `(q_cmd − q_default) / action_scale`. `q_cmd` is the expert's memory: it starts at the
//! observed pose and then evolves smoothly, so the actions are smooth. Optional Gaussian noise on
//! the arm actions (per-env RNG) diversifies demonstrations.

use rand_distr::{Distribution, Normal};
use rand_pcg::Pcg64;
use rapier3d::math::{Pose, Rotation, Vector};
use rayon::prelude::*;
use shared::env_config::EnvConfig;
use shared::layout::{ACT_DIM, ARM_DOF, GRIPPER_ACTION, OBS_DIM};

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
    slow_radius: f32,
    turn_rate: f32,
    close_steps: u32,
    lost_distance: f32,
    lambda: f32,
    rest_gain: f32,
    ik_iterations: usize,
    limit_margin: f32,
}

const SCRIPT: Script = Script {
    hover: 0.08,
    lift_height: 0.10,
    speed: 0.4,
    slow_radius: 0.04,
    turn_rate: 2.0,
    close_steps: 15,
    lost_distance: 0.03,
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
            noise: self.noise,
            down: self.down,
        };
        self.envs
            .par_iter_mut()
            .zip(obs.par_chunks(OBS_DIM))
            .zip(out.par_chunks_mut(ACT_DIM))
            .for_each(|((m, o), a)| ctx.act_one(m, o, a));
    }
}

/// The read-only part of the expert, shared by the per-env workers.
struct Context<'a> {
    kin: &'a ArmKinematics,
    q_default: &'a [f32; ARM_DOF],
    action_scale: f32,
    dt: f32,
    lead: f32,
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
            Phase::Descend if (tcp - cube).length() < 0.005 => to(m, Phase::Close),
            Phase::Close if m.timer >= s.close_steps => {
                m.grasp_tcp = tcp;
                to(m, Phase::Lift)
            }
            Phase::Lift | Phase::Carry if (cube - tcp).length() > s.lost_distance => to(m, Phase::Approach),
            Phase::Lift if (tcp - (m.grasp_tcp + Vector::new(0.0, 0.0, s.lift_height))).length() < 0.01 => {
                to(m, Phase::Carry)
            }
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

        // Move the setpoint toward the target at bounded speed, slowing near it.
        let d = target - m.setpoint.translation;
        let dist = d.length();
        let speed = s.speed * (dist / s.slow_radius).min(1.0);
        let step = (speed * self.dt).min(dist);
        if dist > 1e-9 {
            m.setpoint.translation += d * (step / dist);
        }
        let angle = m.setpoint.rotation.angle_between(self.down);
        let t = if angle > 1e-6 { (s.turn_rate * self.dt / angle).min(1.0) } else { 1.0 };
        m.setpoint.rotation = m.setpoint.rotation.slerp(self.down, t);

        // IK on the commanded configuration.
        let (lower, upper) = self.kin.limits();
        for _ in 0..s.ik_iterations {
            let state = self.kin.tcp(&m.q_cmd);
            let dq = self.kin.dls_step(&state, &m.q_cmd, &m.setpoint, s.lambda, self.q_default, s.rest_gain);
            for k in 0..ARM_DOF {
                m.q_cmd[k] = (m.q_cmd[k] + dq[k]).clamp(lower[k] + s.limit_margin, upper[k] - s.limit_margin);
            }
        }

        // The PD lags a moving target by `damping/stiffness · q̇`: lead by that much.
        for k in 0..ARM_DOF {
            let lead = self.lead * (m.q_cmd[k] - m.q_prev[k]) / self.dt;
            let noise = self.noise.map_or(0.0, |n| n.sample(&mut m.rng));
            action[k] = (m.q_cmd[k] + lead - self.q_default[k]) / self.action_scale + noise;
        }
        m.q_prev = m.q_cmd;
        action[GRIPPER_ACTION] = if closed { -1.0 } else { 1.0 };
    }
}
