//! The observation and action layouts of the Franka lift task (DESIGN §3).
//!
//! Observation, 36 `f32`, in this order (each group is one model token, see [`OBS_GROUPS`]):
//!
//! | offset | len | group        | meaning                                                  |
//! |-------:|----:|--------------|----------------------------------------------------------|
//! |      0 |   9 | `joint_pos`  | joint positions minus the default pose (7 arm + 2 finger) |
//! |      9 |   9 | `joint_vel`  | joint velocities (rad/s, m/s)                             |
//! |     18 |   3 | `cube_pos`   | cube centre in the robot base frame (m)                   |
//! |     21 |   7 | `goal`       | goal pose in the robot base frame: xyz + quaternion wxyz  |
//! |     28 |   8 | `last_action`| the action applied at the previous control step           |
//!
//! Action, 8 `f32`: 7 arm values `a` (joint target = `q_default + 0.5 · a`) and 1 gripper value
//! (`a < 0` closes, `a ≥ 0` opens).

/// Floats per observation.
pub const OBS_DIM: usize = 36;
/// Floats per action (one control step).
pub const ACT_DIM: usize = 8;
/// Actuated arm joints.
pub const ARM_DOF: usize = 7;
/// Finger joints (they move together).
pub const FINGER_DOF: usize = 2;
/// All robot joints reported in the observation.
pub const ROBOT_DOF: usize = ARM_DOF + FINGER_DOF;

/// One observation group: a contiguous slice of the observation that becomes one model token.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ObsGroup {
    /// Stable name (used in checkpoints and error messages).
    pub name: &'static str,
    /// First float of the group in the observation.
    pub offset: usize,
    /// Number of floats.
    pub len: usize,
}

/// The five observation groups, in token order.
pub const OBS_GROUPS: [ObsGroup; 5] = [
    ObsGroup { name: "joint_pos", offset: 0, len: ROBOT_DOF },
    ObsGroup { name: "joint_vel", offset: 9, len: ROBOT_DOF },
    ObsGroup { name: "cube_pos", offset: 18, len: 3 },
    ObsGroup { name: "goal", offset: 21, len: 7 },
    ObsGroup { name: "last_action", offset: 28, len: ACT_DIM },
];

/// The reward terms, in the order every per-term array uses (`simworker::reward::RewardTerms`,
/// the step header's `reward_terms`, the metrics' `reward/<name>` columns).
pub const REWARD_TERMS: [&str; 6] = ["reach", "lift", "goal", "precise", "action_rate", "joint_vel"];

/// Index of the gripper value inside an action.
pub const GRIPPER_ACTION: usize = 7;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn groups_tile_the_observation() {
        let mut next = 0;
        for g in OBS_GROUPS {
            assert_eq!(g.offset, next, "group {} does not start where the previous ended", g.name);
            next += g.len;
        }
        assert_eq!(next, OBS_DIM);
    }
}
