//! Judging generated demonstration segments with the env's own rules: are they states the env
//! can be in, and what reward, termination and success would it give them?
//!
//! A generator ([`learner::augment`](../../learner/augment/index.html), seed 2) produces
//! observations and actions only. [`SegmentJudge::judge`] runs the validity filters and
//! recomputes each step's reward with [`RewardTerms::compute`] — the tool-centre point by the
//! arm's forward kinematics ([`ArmKinematics`]) from the observed joint positions, the cube,
//! goal and joint velocities from the observation after the step, the action clamped as the env
//! clamps it, and the previous action from the observation's `last_action` — and ends the
//! segment where the env would terminate it (cube below `drop_height`).
//!
//! Filters, in the order they are applied (the first that fails names the rejection):
//!
//! 1. **finite**: every value.
//! 2. **joint limits**: arm and finger joints within the URDF's limits (± `margin`).
//! 3. **cube above the table**: over the table's area, the cube's centre no lower than the
//!    lowest the real demonstrations show there, minus `margin` (rapier's soft contact lets a
//!    cube pressed by the fingers sink a few mm — up to 11 mm with the noisy expert — but not
//!    through the table).
//! 4. **actions in range**: each arm action within the range the real demonstrations span,
//!    widened by `margin` of that range on each side.
//!
//! Grippers are snapped before this (the segment decoder's job).

use rapier3d::math::Vector;
use shared::env_config::EnvConfig;
use shared::layout::{ACT_DIM, ARM_DOF, OBS_DIM, ROBOT_DOF};

use crate::kinematics::{arm_q_from_obs, ArmKinematics};
use crate::reward::{RewardTerms, RewardWeights};
use crate::robot::RobotModel;

/// Why a segment was rejected.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Reject {
    /// A NaN or infinity.
    NonFinite,
    /// A joint beyond its limits.
    JointLimits,
    /// The cube inside the table.
    CubeBelowTable,
    /// An action outside the demonstrations' range.
    ActionRange,
}

impl Reject {
    /// All, in filter order.
    pub const ALL: [Reject; 4] = [Reject::NonFinite, Reject::JointLimits, Reject::CubeBelowTable, Reject::ActionRange];

    /// Stable name (reports, metadata).
    pub fn name(self) -> &'static str {
        match self {
            Reject::NonFinite => "finite",
            Reject::JointLimits => "joint_limits",
            Reject::CubeBelowTable => "cube_above_table",
            Reject::ActionRange => "action_range",
        }
    }
}

/// A segment that passed: how many of its steps stand (all of them, or up to the step that
/// terminated the episode) and whether that step terminated it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Judged {
    /// Steps kept.
    pub len: usize,
    /// The last kept step dropped the cube (no bootstrap).
    pub terminated: bool,
}

/// The env's view of generated segments.
#[derive(Clone, Debug)]
pub struct SegmentJudge {
    cfg: EnvConfig,
    kin: ArmKinematics,
    weights: RewardWeights,
    q_default: [f32; ROBOT_DOF],
    finger_limits: [(f32, f32); ROBOT_DOF - ARM_DOF],
    action_lo: [f32; ACT_DIM],
    action_hi: [f32; ACT_DIM],
    cube_floor: f32,
    margin: f32,
}

/// What the filters learn from the real demonstrations: each action dimension's range and the
/// lowest cube centre over the table.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RealBounds {
    /// Per action dimension, the lowest value.
    pub action_lo: [f32; ACT_DIM],
    /// Per action dimension, the highest value.
    pub action_hi: [f32; ACT_DIM],
    /// The lowest cube centre height over the table.
    pub cube_floor: f32,
}

impl RealBounds {
    /// The bounds of real observations `[n, 36]` and actions `[m, 8]` in `cfg`'s scene.
    pub fn of(cfg: &EnvConfig, obs: &[f32], actions: &[f32]) -> Self {
        let (mut lo, mut hi) = ([f32::INFINITY; ACT_DIM], [f32::NEG_INFINITY; ACT_DIM]);
        for a in actions.chunks_exact(ACT_DIM) {
            for j in 0..ACT_DIM {
                lo[j] = lo[j].min(a[j]);
                hi[j] = hi[j].max(a[j]);
            }
        }
        let floor = obs.chunks_exact(OBS_DIM).filter(|o| over_table(cfg, o)).map(|o| o[20]).fold(0.5 * cfg.scene.cube_size, f32::min);
        Self { action_lo: lo, action_hi: hi, cube_floor: floor }
    }
}

fn over_table(cfg: &EnvConfig, o: &[f32]) -> bool {
    let s = &cfg.scene;
    (o[18] - s.table_center[0]).abs() <= s.table_half_extents[0] && (o[19] - s.table_center[1]).abs() <= s.table_half_extents[1]
}

impl SegmentJudge {
    /// A judge for `cfg`'s env, with the reward weights before or after the curriculum switch,
    /// the bounds seen in the real demonstrations and the filters' `margin` (rad and m for
    /// states; a fraction of the range for actions).
    pub fn new(cfg: &EnvConfig, model: &RobotModel, curriculum_switched: bool, real: RealBounds, margin: f32) -> Self {
        let step = if curriculum_switched { u64::MAX } else { 0 };
        let mut q_default = [cfg.control.default_finger_pos; ROBOT_DOF];
        q_default[..ARM_DOF].copy_from_slice(&cfg.control.default_joint_pos);
        let finger_limits = model.finger_joints.map(|j| (model.joints[j].lower, model.joints[j].upper));
        Self {
            cfg: cfg.clone(),
            kin: ArmKinematics::new(model),
            weights: RewardWeights::at_step(&cfg.reward, step),
            q_default,
            finger_limits,
            action_lo: real.action_lo,
            action_hi: real.action_hi,
            cube_floor: real.cube_floor,
            margin,
        }
    }

    /// The reward of the step from observation `o` by action `a` to observation `next`.
    pub fn reward(&self, o: &[f32], a: &[f32], next: &[f32]) -> f32 {
        let clip = self.cfg.control.action_clip;
        let mut act = [0.0f32; ACT_DIM];
        for (d, s) in act.iter_mut().zip(a) {
            *d = s.clamp(-clip, clip);
        }
        let mut prev = [0.0f32; ACT_DIM];
        prev.copy_from_slice(&o[28..36]);
        let mut qd = [0.0f32; ROBOT_DOF];
        qd.copy_from_slice(&next[9..18]);
        let mut q_arm = [0.0f32; ARM_DOF];
        q_arm.copy_from_slice(&self.q_default[..ARM_DOF]);
        let tcp = self.kin.tcp(&arm_q_from_obs(next, &q_arm)).pose.translation;
        let cube = Vector::new(next[18], next[19], next[20]);
        let goal = Vector::new(next[21], next[22], next[23]);
        RewardTerms::compute(&self.cfg.reward, cube, tcp, goal, &act, &prev, &qd).total(&self.weights)
    }

    fn check_state(&self, o: &[f32]) -> Result<(), Reject> {
        let (lo, hi) = self.kin.limits();
        let m = self.margin;
        for i in 0..ARM_DOF {
            let q = o[i] + self.q_default[i];
            if q < lo[i] - m || q > hi[i] + m {
                return Err(Reject::JointLimits);
            }
        }
        for (i, &(flo, fhi)) in (ARM_DOF..ROBOT_DOF).zip(&self.finger_limits) {
            let f = o[i] + self.q_default[i];
            if f < flo - m || f > fhi + m {
                return Err(Reject::JointLimits);
            }
        }
        if over_table(&self.cfg, o) && o[20] < self.cube_floor - m {
            return Err(Reject::CubeBelowTable);
        }
        Ok(())
    }

    /// Judges one segment of `H + 1` observations `[H + 1, 36]` and `H` actions `[H, 8]` and
    /// writes the H rewards. The segment ends early at the first step whose next observation
    /// has the cube below `drop_height` (terminated); the rewards after it are left as they are.
    pub fn judge(&self, obs: &[f32], actions: &[f32], rewards: &mut [f32]) -> Result<Judged, Reject> {
        let h = actions.len() / ACT_DIM;
        if !(obs.iter().all(|v| v.is_finite()) && actions.iter().all(|v| v.is_finite())) {
            return Err(Reject::NonFinite);
        }
        for o in obs.chunks_exact(OBS_DIM) {
            self.check_state(o)?;
        }
        for a in actions.chunks_exact(ACT_DIM) {
            for ((&v, &lo), &hi) in a[..ARM_DOF].iter().zip(&self.action_lo).zip(&self.action_hi) {
                let w = self.margin * (hi - lo);
                if v < lo - w || v > hi + w {
                    return Err(Reject::ActionRange);
                }
            }
        }
        for t in 0..h {
            let (o, next) = (&obs[t * OBS_DIM..(t + 1) * OBS_DIM], &obs[(t + 1) * OBS_DIM..(t + 2) * OBS_DIM]);
            rewards[t] = self.reward(o, &actions[t * ACT_DIM..(t + 1) * ACT_DIM], next);
            if next[20] < self.cfg.drop_height {
                return Ok(Judged { len: t + 1, terminated: true });
            }
        }
        Ok(Judged { len: h, terminated: false })
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::env::LiftEnv as Env;
    use crate::expert::Expert;

    /// Recomputed from the observations alone, the rewards of an expert episode are the ones
    /// the env paid (the TCP from forward kinematics instead of the simulated hand body), and
    /// the real states pass every filter.
    #[test]
    fn rewards_recomputed_from_observations_match_the_env() {
        let cfg = EnvConfig::default();
        let model = Arc::new(RobotModel::embedded().unwrap());
        let mut env = Env::new(Arc::new(cfg.clone()), model.clone(), 7, 0).unwrap();
        let mut expert = Expert::new(&cfg, &model, 1, 3, 0.1);
        let weights = RewardWeights::at_step(&cfg.reward, 0);
        let steps = 200;
        let mut obs = vec![0.0f32; (steps + 1) * OBS_DIM];
        let mut actions = vec![0.0f32; steps * ACT_DIM];
        let mut paid = vec![0.0f32; steps];
        env.observe(&mut obs[..OBS_DIM]);
        for t in 0..steps {
            let mut a = [0.0f32; ACT_DIM];
            expert.act(&obs[t * OBS_DIM..(t + 1) * OBS_DIM], &mut a);
            let r = env.step(&a, &weights);
            assert!(r.end.is_none(), "the episode runs 250 steps");
            paid[t] = r.reward;
            actions[t * ACT_DIM..(t + 1) * ACT_DIM].copy_from_slice(&a);
            env.observe(&mut obs[(t + 1) * OBS_DIM..(t + 2) * OBS_DIM]);
        }
        let bounds = RealBounds::of(&cfg, &obs, &actions);
        assert!(
            bounds.cube_floor > 0.5 * cfg.scene.cube_size - 0.012,
            "the cube sinks {} m into the table",
            0.5 * cfg.scene.cube_size - bounds.cube_floor
        );
        let judge = SegmentJudge::new(&cfg, &model, false, bounds, 0.0);
        let mut rewards = vec![0.0f32; steps];
        assert_eq!(judge.judge(&obs, &actions, &mut rewards), Ok(Judged { len: steps, terminated: false }));
        let worst = rewards.iter().zip(&paid).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        let total: f32 = paid.iter().sum();
        assert!(total > 10.0, "the expert earned something: {total}");
        assert!(worst < 1e-3 * paid.iter().fold(0.0f32, |m, r| m.max(r.abs())), "max |recomputed − paid| = {worst}");
    }

    #[test]
    fn each_filter_rejects_what_it_names() {
        let cfg = EnvConfig::default();
        let model = RobotModel::embedded().unwrap();
        let env = Env::new(Arc::new(cfg.clone()), Arc::new(model.clone()), 1, 0).unwrap();
        let mut o = vec![0.0f32; 2 * OBS_DIM];
        env.observe(&mut o[..OBS_DIM]);
        env.observe(&mut o[OBS_DIM..]);
        let a = [0.1f32, -0.1, 0.0, 0.2, 0.0, 0.0, 0.0, 1.0];
        let bounds = RealBounds { action_lo: [-1.0; ACT_DIM], action_hi: [1.0; ACT_DIM], cube_floor: 0.015 };
        let judge = SegmentJudge::new(&cfg, &model, false, bounds, 0.01);
        let mut r = [0.0f32; 1];
        assert!(judge.judge(&o, &a, &mut r).is_ok());
        let bad = |f: &dyn Fn(&mut [f32], &mut [f32; ACT_DIM])| {
            let (mut o, mut a) = (o.clone(), a);
            f(&mut o, &mut a);
            judge.judge(&o, &a, &mut [0.0]).unwrap_err()
        };
        assert_eq!(bad(&|o, _| o[40] = f32::NAN), Reject::NonFinite);
        assert_eq!(bad(&|o, _| o[OBS_DIM + 3] = 3.0), Reject::JointLimits); // joint 4 far past its limit
        assert_eq!(bad(&|o, _| o[OBS_DIM + 20] = 0.0), Reject::CubeBelowTable); // centre at the table top
        assert!(
            judge
                .judge(
                    &{
                        let mut o = o.clone();
                        o[OBS_DIM + 20] = 0.006;
                        o
                    },
                    &a,
                    &mut r
                )
                .is_ok(),
            "within the margin of the floor"
        );
        assert_eq!(bad(&|_, a| a[2] = 1.5), Reject::ActionRange);
        // Past the drop height off the table: kept, and terminated there.
        let (mut o2, a2) = (o.clone(), a);
        o2[OBS_DIM + 18] = 5.0; // far off the table
        o2[OBS_DIM + 20] = cfg.drop_height - 0.1;
        assert_eq!(judge.judge(&o2, &a2, &mut [0.0]), Ok(Judged { len: 1, terminated: true }));
    }
}
