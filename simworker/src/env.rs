//! One lift environment: its physics [`World`], its RNG, and the task around it.
//!
//! A control step ([`LiftEnv::step`]) runs these stages, each timed into [`StageTimes`]:
//!
//! 1. **apply action** — clamp the 8 floats to `±action_clip`, arm targets
//!    `q_default + action_scale · a`, finger targets open/closed by the sign of `a[7]`, written
//!    into the PD drives. A non-finite action is never applied: the episode ends (truncated,
//!    flagged [`EpisodeEnd::bad_action`]) and the env resets.
//! 2. **physics** — `decimation` rapier steps of `physics_dt` with those targets.
//! 3. **observe** — joint positions and velocities, cube and TCP positions into the env's state.
//!    A non-finite physics state (it should never happen) rebuilds the world, ends the episode
//!    (truncated, flagged [`EpisodeEnd::bad_state`]) and resets.
//! 4. **reward** — the [`RewardTerms`] and their weighted sum.
//! 5. **done** — terminated if the cube fell below `drop_height` (failure, no bootstrap),
//!    truncated at `max_episode_steps` (time-out, bootstrap); success is judged at the time-out.
//! 6. **reset** (auto, when done) — robot to its default pose at rest, cube at a random spawn,
//!    a new goal; the next observation is the new episode's first.
//!
//! Determinism: everything an env does depends only on its config, robot, seed, env index and
//! the actions it is given. Its RNG is a PCG64 stream selected by the env index.

use std::sync::Arc;
use std::time::Instant;

use rand::Rng;
use rand_pcg::Pcg64;
use rapier3d::math::{Pose, Vector};
use serde::Serialize;
use shared::env_config::EnvConfig;
use shared::layout::{ACT_DIM, ARM_DOF, GRIPPER_ACTION, OBS_DIM, ROBOT_DOF};

use crate::error::EnvError;
use crate::reward::{RewardTerms, RewardWeights};
use crate::robot::RobotModel;
use crate::snapshot::SceneSnapshot;
use crate::world::World;

/// RNG stream domain of the envs (the expert uses another, so they never share draws).
pub(crate) const ENV_STREAM: u128 = 0xe5_u128 << 64;

/// Time spent in each stage of the control step (ns, accumulated since creation or the last
/// [`StageTimes::take`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct StageTimes {
    /// Action sanitising and drive targets.
    pub apply_action_ns: u64,
    /// rapier steps.
    pub physics_ns: u64,
    /// Reading the state, building the observation.
    pub observe_ns: u64,
    /// Reward terms and termination checks.
    pub reward_ns: u64,
    /// Episode resets.
    pub reset_ns: u64,
}

impl StageTimes {
    /// Adds another set of times.
    pub fn add(&mut self, o: &StageTimes) {
        self.apply_action_ns += o.apply_action_ns;
        self.physics_ns += o.physics_ns;
        self.observe_ns += o.observe_ns;
        self.reward_ns += o.reward_ns;
        self.reset_ns += o.reset_ns;
    }

    /// Sum of all stages (ns).
    pub fn total_ns(&self) -> u64 {
        self.apply_action_ns + self.physics_ns + self.observe_ns + self.reward_ns + self.reset_ns
    }

    /// Returns the times and zeroes them.
    pub fn take(&mut self) -> StageTimes {
        std::mem::take(self)
    }
}

/// How an episode ended.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EpisodeEnd {
    /// Ended by failure (the cube fell): no bootstrapping.
    pub terminated: bool,
    /// Ended by time-out (or by a bad action/state, see below): bootstrap the value.
    pub truncated: bool,
    /// Undiscounted sum of the episode's rewards.
    pub ep_return: f32,
    /// Control steps played.
    pub ep_length: u32,
    /// Time-out with the cube within `success_threshold` of the goal.
    pub success: bool,
    /// The cube was held up: above `lift_height` for at least `lift_hold_steps` consecutive
    /// control steps, after having rested below it (the spawn drop does not count).
    pub lifted: bool,
    /// The cube rose above `lift_height` at some step after having rested below it (a toss
    /// counts; see `lifted` for a held lift).
    pub raised: bool,
    /// Ended because an action was NaN or infinite (that action was not applied).
    pub bad_action: bool,
    /// Ended because the physics state became non-finite (the world was rebuilt).
    pub bad_state: bool,
}

/// Whether an episode's cube was *raised* (above `lift_height` at some step) and *lifted*
/// (held above it for `lift_hold_steps` control steps in a row). The cube spawns above the
/// height and falls: steps count only once it has been below it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LiftTracker {
    /// The cube has been below the lift height this episode.
    settled: bool,
    /// Consecutive steps above it, after settling.
    up_steps: u32,
    /// Above the height at some step after settling.
    pub raised: bool,
    /// Held above it for `hold` steps in a row.
    pub lifted: bool,
}

impl LiftTracker {
    /// One control step: `above` = the cube centre is above the lift height.
    pub fn observe(&mut self, above: bool, hold: u32) {
        let up = self.settled && above;
        self.up_steps = if up { self.up_steps + 1 } else { 0 };
        self.raised |= up;
        self.lifted |= self.up_steps >= hold;
        self.settled |= !above;
    }
}

/// What one control step produced.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepResult {
    /// The step reward.
    pub reward: f32,
    /// Its unweighted terms.
    pub terms: RewardTerms,
    /// Set if the episode ended at this step (the env has already reset).
    pub end: Option<EpisodeEnd>,
}

/// The state the observation and the reward are computed from, refreshed after every step and
/// reset.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Measured {
    /// Robot joint positions, observation order (7 arm, 2 fingers).
    q: [f32; ROBOT_DOF],
    /// Robot joint velocities, observation order.
    qd: [f32; ROBOT_DOF],
    /// Cube centre (base frame).
    cube: Vector,
    /// TCP (base frame).
    tcp: Vector,
}

/// One lift env. See the module docs.
pub struct LiftEnv {
    cfg: Arc<EnvConfig>,
    model: Arc<RobotModel>,
    world: World,
    rng: Pcg64,
    /// `joints` index of each robot joint in observation order.
    robot_joints: [usize; ROBOT_DOF],
    /// Default robot pose, observation order.
    q_default: [f32; ROBOT_DOF],
    /// Default robot pose, `RobotModel::joints` order (for resets).
    q_default_model: Vec<f32>,
    max_steps: u32,
    // Episode state.
    goal: Vector,
    last_action: [f32; ACT_DIM],
    measured: Measured,
    step_in_episode: u32,
    ep_return: f32,
    /// Raised / held-lift bookkeeping of the episode.
    ep_lift: LiftTracker,
    last_terms: RewardTerms,
    /// The last observation of the episode that ended last (see [`final_observation`]).
    ///
    /// [`final_observation`]: Self::final_observation
    final_obs: [f32; OBS_DIM],
    times: StageTimes,
}

impl LiftEnv {
    /// Builds env `index` of a batch seeded with `seed`, already reset into its first episode.
    pub fn new(cfg: Arc<EnvConfig>, model: Arc<RobotModel>, seed: u64, index: usize) -> Result<Self, EnvError> {
        cfg.validate()?;
        let world = World::new(&cfg, &model)?;
        let mut robot_joints = [0; ROBOT_DOF];
        for (slot, &j) in robot_joints.iter_mut().zip(model.arm_joints.iter().chain(model.finger_joints.iter())) {
            *slot = j;
        }
        let mut q_default = [cfg.control.default_finger_pos; ROBOT_DOF];
        q_default[..ARM_DOF].copy_from_slice(&cfg.control.default_joint_pos);
        for (i, &j) in robot_joints.iter().enumerate() {
            let joint = &model.joints[j];
            if !(joint.lower..=joint.upper).contains(&q_default[i]) {
                return Err(EnvError::ConfigVsRobot {
                    field: if i < ARM_DOF { "control.default_joint_pos" } else { "control.default_finger_pos" },
                    message: format!("{} = {} is outside the joint's limits [{}, {}]", joint.name, q_default[i], joint.lower, joint.upper),
                });
            }
        }
        let mut q_default_model = vec![0.0; model.joints.len()];
        model.joints_from_robot_order(&q_default, &mut q_default_model);
        let mut env = Self {
            rng: Pcg64::new(seed as u128, ENV_STREAM | index as u128),
            max_steps: cfg.max_episode_steps(),
            cfg,
            model,
            world,
            robot_joints,
            q_default,
            q_default_model,
            goal: Vector::ZERO,
            last_action: [0.0; ACT_DIM],
            measured: Measured::default(),
            step_in_episode: 0,
            ep_return: 0.0,
            ep_lift: LiftTracker::default(),
            last_terms: RewardTerms::default(),
            final_obs: [0.0; OBS_DIM],
            times: StageTimes::default(),
        };
        env.reset();
        Ok(env)
    }

    /// Plays one control step with `action` (see the module docs); auto-resets when the
    /// episode ends.
    pub fn step(&mut self, action: &[f32; ACT_DIM], weights: &RewardWeights) -> StepResult {
        // 1. apply action
        let t0 = Instant::now();
        if action.iter().any(|a| !a.is_finite()) {
            self.times.apply_action_ns += t0.elapsed().as_nanos() as u64;
            return self.abort(true, false);
        }
        let clip = self.cfg.control.action_clip;
        let mut a = [0.0; ACT_DIM];
        for (dst, src) in a.iter_mut().zip(action) {
            *dst = src.clamp(-clip, clip);
        }
        self.apply_action(&a);
        let t1 = Instant::now();

        // 2. physics
        for _ in 0..self.cfg.decimation {
            self.world.step();
        }
        let t2 = Instant::now();

        // 3. observe
        let finite = self.measure();
        let t3 = Instant::now();
        self.times.apply_action_ns += (t1 - t0).as_nanos() as u64;
        self.times.physics_ns += (t2 - t1).as_nanos() as u64;
        self.times.observe_ns += (t3 - t2).as_nanos() as u64;
        if !finite {
            return self.abort(false, true);
        }

        // 4. reward, 5. done
        let m = &self.measured;
        let terms = RewardTerms::compute(&self.cfg.reward, m.cube, m.tcp, self.goal, &a, &self.last_action, &m.qd);
        let reward = terms.total(weights);
        self.last_action = a;
        self.last_terms = terms;
        self.step_in_episode += 1;
        self.ep_return += reward;
        self.ep_lift.observe(terms.lift > 0.0, self.cfg.lift_hold_steps);
        let terminated = m.cube.z < self.cfg.drop_height;
        let truncated = !terminated && self.step_in_episode >= self.max_steps;
        let end = (terminated || truncated).then(|| EpisodeEnd {
            terminated,
            truncated,
            ep_return: self.ep_return,
            ep_length: self.step_in_episode,
            success: truncated && (m.cube - self.goal).length() < self.cfg.success_threshold,
            lifted: self.ep_lift.lifted,
            raised: self.ep_lift.raised,
            bad_action: false,
            bad_state: false,
        });
        self.times.reward_ns += t3.elapsed().as_nanos() as u64;

        // 6. reset
        if end.is_some() {
            let mut last = [0.0; OBS_DIM];
            self.observe(&mut last);
            self.final_obs = last;
            self.reset();
        }
        StepResult { reward, terms, end }
    }

    /// The last observation of the episode that ended last — what [`observe`](Self::observe)
    /// would have written after the ending step had the env not reset (gymnasium's
    /// `final_obs`). For an episode cut short by a non-finite action or state it is the next
    /// episode's first observation instead. Zeros before any episode ended.
    pub fn final_observation(&self) -> &[f32; OBS_DIM] {
        &self.final_obs
    }

    /// Writes the current observation (36 floats, [`shared::layout`] order).
    ///
    /// Returns the bytes it copied unchanged from the env's state (joint velocities, cube,
    /// goal, orientation, last action: 27 floats); the 9 joint positions are computed
    /// (relative to the default pose).
    pub fn observe(&self, out: &mut [f32]) -> usize {
        assert_eq!(out.len(), OBS_DIM, "an observation is {OBS_DIM} floats");
        let m = &self.measured;
        for i in 0..ROBOT_DOF {
            out[i] = m.q[i] - self.q_default[i];
            out[ROBOT_DOF + i] = m.qd[i];
        }
        out[18..21].copy_from_slice(&m.cube.to_array());
        out[21..24].copy_from_slice(&self.goal.to_array());
        out[24..28].copy_from_slice(&[1.0, 0.0, 0.0, 0.0]);
        out[28..36].copy_from_slice(&self.last_action);
        4 * (ROBOT_DOF + 3 + 3 + 4 + ACT_DIM)
    }

    /// Unweighted reward terms of the last control step (zeros right after a reset).
    pub fn reward_terms(&self) -> RewardTerms {
        self.last_terms
    }

    /// Stage times accumulated so far; see [`StageTimes::take`].
    pub fn times_mut(&mut self) -> &mut StageTimes {
        &mut self.times
    }

    /// Control steps played in the current episode.
    pub fn step_in_episode(&self) -> u32 {
        self.step_in_episode
    }

    /// Moves the current episode's clock to step `n` (clamped below the time-out), so that it
    /// times out sooner: rsl_rl's `init_at_random_ep_len`, which spreads the envs' episode
    /// ends instead of having every env time out at the same step.
    pub fn set_step_in_episode(&mut self, n: u32) {
        self.step_in_episode = n.min(self.max_steps.saturating_sub(1));
    }

    /// The current goal (base frame, m).
    pub fn goal(&self) -> Vector {
        self.goal
    }

    /// Cube centre (base frame, m) as of the last observation.
    pub fn cube_position(&self) -> Vector {
        self.measured.cube
    }

    /// The cube's full pose, straight from the physics.
    pub fn cube_pose(&self) -> Pose {
        self.world.cube_pose()
    }

    /// Whether the physics has put the cube to sleep (see `scene.cube_can_sleep`).
    pub fn cube_is_sleeping(&self) -> bool {
        self.world.cube_is_sleeping()
    }

    /// TCP position (base frame, m) as of the last observation.
    pub fn tcp_position(&self) -> Vector {
        self.measured.tcp
    }

    /// Robot joint positions, observation order (absolute, rad and m).
    pub fn joint_positions(&self) -> [f32; ROBOT_DOF] {
        self.measured.q
    }

    /// Robot joint velocities, observation order.
    pub fn joint_velocities(&self) -> [f32; ROBOT_DOF] {
        self.measured.qd
    }

    /// The robot description this env simulates.
    pub fn model(&self) -> &RobotModel {
        &self.model
    }

    /// The config this env runs.
    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    /// Every body's pose, the shapes and the goal, for visualisation.
    pub fn snapshot(&self) -> SceneSnapshot {
        let poses: Vec<Pose> = (0..self.model.bodies.len()).map(|b| self.world.body_pose(b)).collect();
        SceneSnapshot::new(&self.cfg, &self.model, &poses, self.world.cube_pose(), self.goal)
    }

    /// Places the cube (for tests and tools) at `pose`, at rest, and refreshes the measured state.
    pub fn place_cube(&mut self, pose: Pose) {
        self.world.set_cube(pose);
        self.measure();
    }

    /// Starts a new episode: default pose at rest, random cube spawn, new goal.
    pub fn reset(&mut self) {
        let t0 = Instant::now();
        let s = &self.cfg.scene;
        let [sx, sy, sz] = s.cube_spawn;
        let cube = Vector::new(sx + uniform(&mut self.rng, s.cube_offset_x), sy + uniform(&mut self.rng, s.cube_offset_y), sz);
        self.goal = Vector::new(uniform(&mut self.rng, s.goal_x), uniform(&mut self.rng, s.goal_y), uniform(&mut self.rng, s.goal_z));
        self.world.set_robot_state(&self.q_default_model);
        self.world.set_cube(Pose::from_translation(cube));
        let open = [0.0; ACT_DIM];
        self.apply_action(&open);
        self.last_action = [0.0; ACT_DIM];
        self.last_terms = RewardTerms::default();
        self.step_in_episode = 0;
        self.ep_return = 0.0;
        self.ep_lift = LiftTracker::default();
        self.measure();
        self.times.reset_ns += t0.elapsed().as_nanos() as u64;
    }

    /// Ends the episode early (bad action or bad state), resets, and reports it as truncated.
    fn abort(&mut self, bad_action: bool, bad_state: bool) -> StepResult {
        if bad_state {
            // The world may hold quarantined (disabled) bodies: rebuild it from scratch. It was
            // built from the same inputs before, so this cannot fail.
            self.world = World::new(&self.cfg, &self.model).expect("rebuilding a world that was built before");
        }
        let end = EpisodeEnd {
            terminated: false,
            truncated: true,
            ep_return: self.ep_return,
            ep_length: self.step_in_episode,
            success: false,
            lifted: self.ep_lift.lifted,
            raised: self.ep_lift.raised,
            bad_action,
            bad_state,
        };
        self.reset();
        // The state that ended it is not a number: the new episode's first observation stands in.
        let mut first = [0.0; OBS_DIM];
        self.observe(&mut first);
        self.final_obs = first;
        StepResult { reward: 0.0, terms: RewardTerms::default(), end: Some(end) }
    }

    /// Writes PD targets from a clamped action.
    fn apply_action(&mut self, a: &[f32; ACT_DIM]) {
        let c = &self.cfg.control;
        for ((&joint, q0), a) in self.robot_joints.iter().zip(&self.q_default).zip(a).take(ARM_DOF) {
            self.world.set_target(joint, q0 + c.action_scale * a);
        }
        let finger = if a[GRIPPER_ACTION] < 0.0 { c.gripper_closed } else { c.gripper_open };
        for &joint in &self.robot_joints[ARM_DOF..] {
            self.world.set_target(joint, finger);
        }
    }

    /// Refreshes [`Measured`] from the physics; `false` if anything is non-finite.
    fn measure(&mut self) -> bool {
        let m = &mut self.measured;
        for (i, &j) in self.robot_joints.iter().enumerate() {
            (m.q[i], m.qd[i]) = self.world.joint_state(j);
        }
        m.cube = self.world.cube_pose().translation;
        let tcp = &self.model.links[self.model.tcp_link];
        m.tcp = (self.world.body_pose(tcp.body) * tcp.pose_in_body).translation;
        m.q.iter().chain(&m.qd).all(|v| v.is_finite()) && m.cube.is_finite() && m.tcp.is_finite()
    }
}

/// A uniform draw in `[r[0], r[1])`.
fn uniform(rng: &mut Pcg64, r: [f32; 2]) -> f32 {
    r[0] + (r[1] - r[0]) * rng.random::<f32>()
}

#[cfg(test)]
mod lift_tests {
    use super::LiftTracker;

    fn play(heights_above: &[bool], hold: u32) -> LiftTracker {
        let mut t = LiftTracker::default();
        for &a in heights_above {
            t.observe(a, hold);
        }
        t
    }

    /// Constructed episodes: the spawn drop, a toss, a held cube, a held cube that is dropped
    /// and an interrupted hold.
    #[test]
    fn a_toss_is_raised_not_lifted_and_a_held_cube_is_lifted() {
        let hold = 50;
        let spawn = [true; 3]; // the cube spawns above the height and falls
        let rest = [false; 40];
        let seq = |parts: &[&[bool]]| parts.concat();
        // Only the spawn drop: neither.
        assert_eq!(play(&seq(&[&spawn, &rest]), hold), LiftTracker { settled: true, up_steps: 0, raised: false, lifted: false });
        // A toss: 14 steps in the air, then back on the table.
        let t = play(&seq(&[&spawn, &rest, &[true; 14], &rest]), hold);
        assert!(t.raised && !t.lifted, "{t:?}");
        // Held for exactly `hold` steps: lifted; one fewer: not.
        assert!(play(&seq(&[&spawn, &rest, &[true; 50]]), hold).lifted);
        assert!(!play(&seq(&[&spawn, &rest, &[true; 49]]), hold).lifted);
        // Two holds of 30 with a drop between do not add up.
        let t = play(&seq(&[&spawn, &rest, &[true; 30], &[false], &[true; 30]]), hold);
        assert!(t.raised && !t.lifted, "{t:?}");
        // Held, then dropped: the lift happened.
        assert!(play(&seq(&[&spawn, &rest, &[true; 80], &rest]), hold).lifted);
        // A cube that never came down from its spawn height (held from the start) is not
        // counted: nothing lifted it.
        assert!(!play(&[true; 100], hold).raised);
    }
}
