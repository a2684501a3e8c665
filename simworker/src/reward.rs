//! The lift reward (DESIGN §3, Isaac Lab's `LiftEnvCfg.rewards`), as pure functions of the
//! state so each term can be checked on constructed states.
//!
//! | term          | value                                           | default weight |
//! |---------------|-------------------------------------------------|---------------:|
//! | `reach`       | `1 − tanh(‖cube − tcp‖ / reach_std)`            | 1              |
//! | `lift`        | `1` if cube z > `lift_height`                   | 15             |
//! | `goal`        | `lifted · (1 − tanh(‖goal − cube‖ / goal_std))` | 16             |
//! | `precise`     | `lifted · (1 − tanh(‖goal − cube‖ / precise_std))` | 5           |
//! | `action_rate` | `‖a_t − a_{t−1}‖²`                              | −1e-4 → −0.1   |
//! | `joint_vel`   | `‖q̇‖²` over the 9 robot joints                  | −1e-4 → −0.1   |
//!
//! The two penalty weights switch to their final values once the common step counter reaches
//! `curriculum_steps` ([`RewardWeights::at_step`]). The step reward is
//! `scale · Σ weight · term`.

use rapier3d::math::Vector;
use serde::Serialize;
use shared::env_config::RewardConfig;
use shared::layout::{ACT_DIM, ROBOT_DOF};

/// Unweighted reward terms of one control step. See the module docs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct RewardTerms {
    /// Reaching: `1 − tanh(‖cube − tcp‖ / reach_std)`, in (0, 1].
    pub reach: f32,
    /// Lifted indicator: 1 if the cube centre is above `lift_height`, else 0.
    pub lift: f32,
    /// Coarse goal tracking, in [0, 1), 0 unless lifted.
    pub goal: f32,
    /// Fine goal tracking, in [0, 1), 0 unless lifted.
    pub precise: f32,
    /// `‖a_t − a_{t−1}‖²`.
    pub action_rate: f32,
    /// `‖q̇‖²` (rad²/s², m²/s² for the fingers).
    pub joint_vel: f32,
}

/// Number of reward terms (the width of `BatchBuffers::reward_terms`).
pub const NUM_REWARD_TERMS: usize = shared::layout::REWARD_TERMS.len();

impl RewardTerms {
    /// Computes every term. Positions in the robot base frame (m); `action` is the action
    /// applied at this step and `prev_action` the one before (zeros at an episode's first step).
    pub fn compute(
        cfg: &RewardConfig,
        cube: Vector,
        tcp: Vector,
        goal: Vector,
        action: &[f32; ACT_DIM],
        prev_action: &[f32; ACT_DIM],
        joint_vel: &[f32; ROBOT_DOF],
    ) -> Self {
        let lifted = if cube.z > cfg.lift_height { 1.0 } else { 0.0 };
        let to_goal = (goal - cube).length();
        Self {
            reach: 1.0 - ((cube - tcp).length() / cfg.reach_std).tanh(),
            lift: lifted,
            goal: lifted * (1.0 - (to_goal / cfg.goal_std).tanh()),
            precise: lifted * (1.0 - (to_goal / cfg.precise_std).tanh()),
            action_rate: action.iter().zip(prev_action).map(|(a, b)| (a - b) * (a - b)).sum(),
            joint_vel: joint_vel.iter().map(|v| v * v).sum(),
        }
    }

    /// Each term's share of the step reward, `scale · weight · term`, in
    /// [`to_array`](Self::to_array) order; they add up to [`total`](Self::total).
    pub fn weighted(&self, w: &RewardWeights) -> [f32; NUM_REWARD_TERMS] {
        let ws = [w.reach, w.lift, w.goal, w.precise, w.action_rate, w.joint_vel];
        let t = self.to_array();
        std::array::from_fn(|i| w.scale * ws[i] * t[i])
    }

    /// The step reward: `scale · Σ weight · term`.
    pub fn total(&self, w: &RewardWeights) -> f32 {
        w.scale
            * (w.reach * self.reach
                + w.lift * self.lift
                + w.goal * self.goal
                + w.precise * self.precise
                + w.action_rate * self.action_rate
                + w.joint_vel * self.joint_vel)
    }

    /// The terms in [`RewardTerms`] field order.
    pub fn to_array(&self) -> [f32; NUM_REWARD_TERMS] {
        [self.reach, self.lift, self.goal, self.precise, self.action_rate, self.joint_vel]
    }
}

/// The weights in force at one point of training (after the curriculum).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RewardWeights {
    /// Weight of `reach`.
    pub reach: f32,
    /// Weight of `lift`.
    pub lift: f32,
    /// Weight of `goal`.
    pub goal: f32,
    /// Weight of `precise`.
    pub precise: f32,
    /// Weight of `action_rate` (negative: a penalty).
    pub action_rate: f32,
    /// Weight of `joint_vel` (negative: a penalty).
    pub joint_vel: f32,
    /// Factor on the sum.
    pub scale: f32,
}

impl RewardWeights {
    /// The weights once `common_step_counter` control steps have been played: the penalty
    /// weights take their final values from `curriculum_steps` on.
    pub fn at_step(cfg: &RewardConfig, common_step_counter: u64) -> Self {
        let switched = common_step_counter >= cfg.curriculum_steps;
        Self {
            reach: cfg.reach_weight,
            lift: cfg.lift_weight,
            goal: cfg.goal_weight,
            precise: cfg.precise_weight,
            action_rate: if switched { cfg.action_rate_weight_final } else { cfg.action_rate_weight },
            joint_vel: if switched { cfg.joint_vel_weight_final } else { cfg.joint_vel_weight },
            scale: cfg.scale,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() <= 1e-6 * (1.0 + b.abs())
    }

    /// Each term on a constructed state, against values worked out by hand.
    #[test]
    fn terms_match_hand_computed_values() {
        let cfg = RewardConfig::default();
        // Cube lifted to 0.10 m, TCP 0.05 m above it, goal 0.3 m away (a 3-4-5 triangle ×0.06).
        let cube = Vector::new(0.5, 0.0, 0.10);
        let tcp = Vector::new(0.5, 0.0, 0.15);
        let goal = Vector::new(0.5 + 0.18, 0.24, 0.10);
        let mut action = [0.0; ACT_DIM];
        action[0] = 0.5;
        action[7] = -1.0;
        let prev = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        let qd = [1.0, -2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5, 0.5];
        let t = RewardTerms::compute(&cfg, cube, tcp, goal, &action, &prev, &qd);
        // reach: 1 − tanh(0.05/0.1) = 1 − tanh(0.5) = 1 − 0.46211716 = 0.53788284
        assert!(close(t.reach, 0.537_882_8), "{}", t.reach);
        assert_eq!(t.lift, 1.0);
        // goal distance 0.3: 1 − tanh(1) = 0.23840584; precise: 1 − tanh(6) = 1.2288e-5
        assert!(close(t.goal, 0.238_405_84), "{}", t.goal);
        assert!((t.precise - 1.228_8e-5).abs() < 5e-7, "{}", t.precise);
        // action rate: 0.5² + (−1 − 1)² = 4.25; joint vel: 1 + 4 + 0.25 + 0.25 = 5.5
        assert!(close(t.action_rate, 4.25));
        assert!(close(t.joint_vel, 5.5));

        let w = RewardWeights::at_step(&cfg, 0);
        // Isaac Lab's scale: every term times the control step, 0.02 s.
        assert_eq!(w.scale, 0.02);
        let expected = 0.02 * (0.537_882_8 + 15.0 + 16.0 * 0.238_405_84 + 5.0 * 1.228_8e-5 - 1e-4 * 4.25 - 1e-4 * 5.5);
        assert!((t.total(&w) - expected).abs() < 2e-6, "{} vs {expected}", t.total(&w));
    }

    #[test]
    fn goal_terms_need_a_lifted_cube() {
        let cfg = RewardConfig::default();
        // On the table (z = 0.02 < 0.04) and exactly at the goal: no goal reward.
        let cube = Vector::new(0.5, 0.0, 0.02);
        let z = [0.0; ACT_DIM];
        let t = RewardTerms::compute(&cfg, cube, cube, cube, &z, &z, &[0.0; ROBOT_DOF]);
        assert_eq!((t.lift, t.goal, t.precise), (0.0, 0.0, 0.0));
        assert_eq!(t.reach, 1.0);
        // Just above the threshold, at the goal: both goal terms are 1.
        let cube = Vector::new(0.5, 0.0, 0.0401);
        let t = RewardTerms::compute(&cfg, cube, cube, cube, &z, &z, &[0.0; ROBOT_DOF]);
        assert_eq!((t.lift, t.goal, t.precise), (1.0, 1.0, 1.0));
    }

    #[test]
    fn curriculum_switches_the_penalty_weights_at_the_configured_step() {
        let cfg = RewardConfig::default();
        let before = RewardWeights::at_step(&cfg, cfg.curriculum_steps - 1);
        let after = RewardWeights::at_step(&cfg, cfg.curriculum_steps);
        assert_eq!((before.action_rate, before.joint_vel), (-1e-4, -1e-4));
        assert_eq!((after.action_rate, after.joint_vel), (-0.1, -0.1));
        assert_eq!((before.reach, before.lift, before.goal, before.precise), (after.reach, after.lift, after.goal, after.precise));
        let t = RewardTerms { action_rate: 2.0, joint_vel: 3.0, ..Default::default() };
        assert!(close(t.total(&before), -5e-4 * 0.02));
        assert!(close(t.total(&after), -0.5 * 0.02));
    }
}
