//! The Franka lift task's parameters: the `[env]` table of a run's TOML config.
//!
//! Every number the simulator uses lives here, grouped by concern, each with its unit and its
//! default. The defaults reproduce Isaac Lab's `Isaac-Lift-Cube-Franka-v0` (DESIGN §3); where
//! Isaac Lab leaves a value open (cube mass, friction, solver settings) the doc comment says why
//! this value was chosen. Start from the default and override single fields:
//!
//! ```
//! use shared::env_config::EnvConfig;
//! let cfg: EnvConfig = toml::from_str("[scene]\ncube_mass = 0.2").unwrap();
//! assert_eq!(cfg.scene.cube_mass, 0.2);
//! assert_eq!(cfg.decimation, EnvConfig::default().decimation);
//! ```
//!
//! Unknown keys are rejected (`deny_unknown_fields`), so a typo fails loudly instead of silently
//! running the default. [`EnvConfig::validate`] checks ranges once, before any env is built.

use serde::{Deserialize, Serialize};

/// All parameters of the lift task. See the module docs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    /// Physics step length (s) (default: `0.01`, Isaac Lab's `sim.dt`).
    pub physics_dt: f32,
    /// Physics steps per control step (default: `2`). One control step = `physics_dt · decimation`
    /// = 0.02 s, i.e. 50 Hz.
    pub decimation: u32,
    /// Episode length (s) (default: `5.0`, i.e. 250 control steps). Reaching it truncates the
    /// episode (a time-out: the value is bootstrapped), it never terminates it.
    pub episode_length_s: f32,
    /// Success threshold (m) (default: `0.04`): an episode succeeds when, at its last control
    /// step, the cube centre is within this distance of the goal and the cube was not dropped.
    pub success_threshold: f32,
    /// Control steps the cube must stay above `reward.lift_height` without a break for the
    /// episode to count as *lifted* (default: `50`, 1 s at 50 Hz). The lift reward pays from
    /// the first step above the height, but a cube flicked or tossed up falls back within
    /// ~0.3 s (a 10 cm toss is in the air for 14 control steps); a lift is a cube that is held
    /// up. An episode whose cube rose above the height at any step is counted apart, as
    /// *raised*.
    pub lift_hold_steps: u32,
    /// Drop threshold (m) (default: `-0.05`): the episode terminates (failure) once the cube
    /// centre is below this height, i.e. it fell off the table.
    pub drop_height: f32,
    /// Robot control (actions → joint targets → PD drives).
    pub control: ControlConfig,
    /// Scene geometry, materials and randomisation.
    pub scene: SceneConfig,
    /// Reward terms, weights and curriculum.
    pub reward: RewardConfig,
    /// Physics solver settings.
    pub solver: SolverConfig,
}

/// How an 8-float action drives the robot (Isaac Lab's `JointPositionAction` for the arm and
/// `BinaryJointPositionAction` for the gripper).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ControlConfig {
    /// Default arm joint positions (rad) (default: Isaac Lab's Franka
    /// `[0, -0.569, 0, -2.810, 0, 3.037, 0.741]`). The episode starts here and the observation
    /// reports positions relative to it.
    pub default_joint_pos: [f32; 7],
    /// Default (open) finger position (m, each finger) (default: `0.04`).
    pub default_finger_pos: f32,
    /// Arm action scale (rad per action unit) (default: `0.5`): joint target =
    /// `default_joint_pos + action_scale · a`.
    pub action_scale: f32,
    /// Actions are clamped to `[-action_clip, action_clip]` before use (default: `10.0`).
    /// Isaac Lab does not clip; at 10 the arm target is already 5 rad past the default, beyond
    /// every joint limit, so the clamp only matters for absurd actions (it keeps the action-rate
    /// penalty finite). Non-finite actions are not clamped: they reset the env (see the simworker
    /// docs).
    pub action_clip: f32,
    /// Finger target when the gripper action is `>= 0` (m) (default: `0.04`, open).
    pub gripper_open: f32,
    /// Finger target when the gripper action is `< 0` (m) (default: `0.0`, closed).
    pub gripper_closed: f32,
    /// Arm PD stiffness (N·m/rad) (default: `80`, Isaac Lab's `FRANKA_PANDA_CFG`).
    pub arm_stiffness: f32,
    /// Arm PD damping (N·m·s/rad) (default: `4`).
    pub arm_damping: f32,
    /// Finger PD stiffness (N/m) (default: `2000`).
    pub finger_stiffness: f32,
    /// Finger PD damping (N·s/m) (default: `100`).
    pub finger_damping: f32,
    /// Reflected rotor inertia added to each arm joint (kg·m²) (default: `0.1`, MuJoCo
    /// Menagerie's Panda). The Franka's motors turn through ~1:100 gears, so each joint carries
    /// a rotor inertia the link masses do not show. It also keeps the joint-space inertia well
    /// conditioned near the joint-1/joint-3 alignment, where without it a joint slamming into its
    /// limit flung its neighbour to 9 rad/s.
    pub arm_armature: f32,
    /// Reflected inertia added to each finger joint (kg) (default: `0.1`, Menagerie's value).
    pub finger_armature: f32,
    /// Compensate the robot's own weight (default: `true`). The real Franka's controller adds
    /// model-based gravity torques; in simulation the model is exact, so compensation is ideal
    /// (the links feel no gravity; the cube and any contact still load the arm). With `false`
    /// the arm sags under plain PD like Isaac Lab's.
    pub gravity_compensation: bool,
}

/// Table, cube, goal and their randomisation. Positions are in the robot base frame (the env
/// origin; z up; the table top is at z = 0).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SceneConfig {
    /// Gravity magnitude (m/s², along −z) (default: `9.81`).
    pub gravity: f32,
    /// Cube edge length (m) (default: `0.04`).
    pub cube_size: f32,
    /// Cube mass (kg) (default: `0.1`). Isaac Lab sets none; 0.1 kg is a wooden 4 cm cube
    /// (~1.6 g/cm³) and within DESIGN's 0.05–0.2 kg.
    pub cube_mass: f32,
    /// Friction coefficient of the cube (default: `1.0`). Contacts use the mean of both
    /// sides' coefficients.
    pub cube_friction: f32,
    /// Friction coefficient of the finger pads (default: `1.0`, rubber-like pads).
    pub pad_friction: f32,
    /// Friction coefficient of the table and the hand (default: `0.5`).
    pub table_friction: f32,
    /// Table top centre (x, y) (m) (default: `[0.45, 0.0]`).
    pub table_center: [f32; 2],
    /// Table top half extents (x, y) (m) (default: `[0.5, 0.6]`): x from −0.05 to 0.95, y ±0.6.
    /// A cube pushed over the edge falls and ends the episode.
    pub table_half_extents: [f32; 2],
    /// Cube spawn centre (m) (default: `[0.5, 0.0, 0.055]`, Isaac Lab's; the cube drops 3.5 cm
    /// onto the table at the start of each episode).
    pub cube_spawn: [f32; 3],
    /// Uniform spawn offset range along x (m) (default: `[-0.1, 0.1]`).
    pub cube_offset_x: [f32; 2],
    /// Uniform spawn offset range along y (m) (default: `[-0.25, 0.25]`).
    pub cube_offset_y: [f32; 2],
    /// Goal x range (m) (default: `[0.4, 0.6]`); one goal per episode, orientation identity.
    pub goal_x: [f32; 2],
    /// Goal y range (m) (default: `[-0.25, 0.25]`).
    pub goal_y: [f32; 2],
    /// Goal z range (m) (default: `[0.25, 0.5]`).
    pub goal_z: [f32; 2],
    /// Let the cube sleep when it has rested for a while (default: `true`; PhysX in Isaac Lab
    /// sleeps resting bodies too). A sleeping cube costs nothing until something touches it,
    /// which wakes it: −6 % instructions per physics step under a random policy, no change in
    /// the expert's success.
    pub cube_can_sleep: bool,
    /// URDF links that get colliders (default: the hand and both fingers). The other links
    /// keep their shapes in the scene snapshot but are not simulated for contact: in this task
    /// only the gripper touches the cube or the table, and every collider costs broad- and
    /// narrow-phase time. Each name must be a link of the URDF.
    pub colliding_links: Vec<String>,
}

/// Reward terms (DESIGN §3). The per-control-step reward is
/// `scale · Σ weight_i · term_i`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    /// Weight of `reach = 1 − tanh(‖cube − tcp‖ / reach_std)` (default: `1`).
    pub reach_weight: f32,
    /// Length scale of the reach term (m) (default: `0.1`).
    pub reach_std: f32,
    /// Weight of `lift = [cube z > lift_height]` (default: `15`).
    pub lift_weight: f32,
    /// Height the cube centre must exceed to count as lifted (m) (default: `0.04`).
    pub lift_height: f32,
    /// Weight of `goal = lifted · (1 − tanh(‖goal − cube‖ / goal_std))` (default: `16`).
    pub goal_weight: f32,
    /// Length scale of the goal term (m) (default: `0.3`).
    pub goal_std: f32,
    /// Weight of `precise = lifted · (1 − tanh(‖goal − cube‖ / precise_std))` (default: `5`).
    pub precise_weight: f32,
    /// Length scale of the precise term (m) (default: `0.05`).
    pub precise_std: f32,
    /// Weight of `action_rate = ‖a_t − a_{t−1}‖²` before the curriculum switch (default: `-1e-4`).
    pub action_rate_weight: f32,
    /// Weight of `joint_vel = ‖q̇‖²` (all 9 robot joints) before the switch (default: `-1e-4`).
    pub joint_vel_weight: f32,
    /// Control steps (per env, Isaac Lab's `common_step_counter`) after which the penalty
    /// weights switch (default: `160000`). Isaac Lab switches at 10,000 with its 4,096 envs,
    /// i.e. after 41 M env steps; at our default 256 envs the same sample count is 160,000
    /// steps per env. With the literal 10,000 the switch came after 2.6 M env steps, while the
    /// policy was still exploring, and collapsed every run to reach-and-hover (README,
    /// "Learning"); set `10000` for Isaac's step count.
    pub curriculum_steps: u64,
    /// Action-rate weight after the switch (default: `-0.1`).
    pub action_rate_weight_final: f32,
    /// Joint-velocity weight after the switch (default: `-0.1`).
    pub joint_vel_weight_final: f32,
    /// Factor on the summed reward (default: `0.02`, Isaac Lab's: its reward manager multiplies
    /// every term by the control step, 0.02 s). PPO's value clip (ε = 0.2 per update) and the
    /// global gradient clip are rsl_rl's, tuned for these magnitudes: a held, goal-tracking
    /// cube earns ≈ 0.7 per step and values reach ≈ 35. At `1.0` (raw terms) values reach
    /// ≈ 1,800, which a V head starting near 0 follows slowly at PPO's rates: from scratch, over
    /// the first 100 iterations of the default config, the critic explained a median 8 % of the
    /// return variance in iterations 1–20 and 83 % (21–99 %) in 21–100 at scale 1, against
    /// 60 % and 97 % (93–99 %) at 0.02 (docs/results/ppo.md).
    pub scale: f32,
}

/// rapier3d solver settings. The defaults were chosen for a stable friction grasp first, then
/// for speed; `simworker/README.md` has the measurements behind each.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SolverConfig {
    /// Solver substeps per physics step (rapier's `num_solver_iterations`) (default: `1`;
    /// rapier's is 4). rapier rebuilds the robot's mass matrix every substep, which is most of
    /// the step's cost (4 substeps: 768k instructions per physics step, 1: 225k); one substep
    /// with 2 PGS iterations holds the grasp as well as 4 substeps in the expert's success rate.
    pub iterations: u32,
    /// PGS iterations inside each substep (default: `2`).
    pub pgs_iterations: u32,
    /// Stabilization (unbiased relaxation) iterations per substep (default: `1`). It costs
    /// under 1 % of a step; with 0 the expert lost the cube in 2 of 256 episodes (0 with 1).
    pub stabilization_iterations: u32,
    /// Natural frequency of contact constraints (Hz) (default: `100`; rapier's is 30).
    /// Contact stiffness scales with the effective mass, and a finger pad weighs 15 g: at 30 Hz
    /// the 40 N squeeze pushed the pads 1 cm into the cube; at 100 Hz it is ~0.6 mm.
    /// Contacts with the table (a fixed body) use twice this frequency, as rapier does.
    pub contact_natural_frequency: f32,
    /// Damping ratio of contact constraints (default: `10`, rapier's).
    pub contact_damping_ratio: f32,
    /// Let rapier reuse a contact pair's points while the pair has moved less than 5 cm
    /// (default: `false`). Reused points go stale in a grasp: with it on, the held cube pivoted
    /// up to 40–70° in the hand; with it off, under 8°.
    pub contact_recycling: bool,
    /// Integrate the robot's velocity-dependent forces (Coriolis, centrifugal, gyroscopic)
    /// semi-implicitly, rapier's way (default: `false`). `true`: every physics step builds and
    /// factors a second 9 × 9 matrix with their linearisation for the free-motion solve (30 % of
    /// a physics step's instructions). `false` applies them explicitly at the current velocities
    /// with the mass matrix the constraints use, as MuJoCo's `implicitfast` does (its peer in
    /// `bench/peers/mujoco_lift.py`); damping, armature and the PD springs stay implicit either
    /// way. The learning results before 2026-12-24 were made with `true`.
    pub implicit_coriolis: bool,
}

impl EnvConfig {
    /// Control step length (s): `physics_dt · decimation`.
    pub fn control_dt(&self) -> f32 {
        self.physics_dt * self.decimation as f32
    }

    /// Control steps per episode (rounded to the nearest step; 250 by default).
    pub fn max_episode_steps(&self) -> u32 {
        (self.episode_length_s / self.control_dt()).round() as u32
    }

    /// Checks every range once, before any env is built.
    pub fn validate(&self) -> Result<(), EnvConfigError> {
        let bad = |field: &'static str, value: String, expected: &'static str| Err(EnvConfigError { field, value, expected });
        let positive = |field: &'static str, v: f32| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                bad(field, v.to_string(), "a finite number > 0")
            }
        };
        let non_negative = |field: &'static str, v: f32| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                bad(field, v.to_string(), "a finite number >= 0")
            }
        };
        let finite = |field: &'static str, v: f32| {
            if v.is_finite() {
                Ok(())
            } else {
                bad(field, v.to_string(), "a finite number")
            }
        };
        let range = |field: &'static str, r: [f32; 2]| {
            if r[0].is_finite() && r[1].is_finite() && r[0] <= r[1] {
                Ok(())
            } else {
                bad(field, format!("{r:?}"), "[low, high] with low <= high, both finite")
            }
        };
        positive("physics_dt", self.physics_dt)?;
        if self.decimation == 0 {
            return bad("decimation", "0".into(), "an integer >= 1");
        }
        positive("episode_length_s", self.episode_length_s)?;
        if self.max_episode_steps() == 0 {
            return bad("episode_length_s", self.episode_length_s.to_string(), "at least one control step");
        }
        positive("success_threshold", self.success_threshold)?;
        if self.lift_hold_steps == 0 {
            return bad("lift_hold_steps", "0".into(), "at least 1 control step");
        }
        finite("drop_height", self.drop_height)?;

        let c = &self.control;
        for (i, q) in c.default_joint_pos.iter().enumerate() {
            if !q.is_finite() {
                return bad("control.default_joint_pos", format!("{q} (joint {})", i + 1), "finite angles");
            }
        }
        non_negative("control.default_finger_pos", c.default_finger_pos)?;
        finite("control.action_scale", c.action_scale)?;
        positive("control.action_clip", c.action_clip)?;
        non_negative("control.gripper_open", c.gripper_open)?;
        non_negative("control.gripper_closed", c.gripper_closed)?;
        positive("control.arm_stiffness", c.arm_stiffness)?;
        non_negative("control.arm_damping", c.arm_damping)?;
        positive("control.finger_stiffness", c.finger_stiffness)?;
        non_negative("control.finger_damping", c.finger_damping)?;
        non_negative("control.arm_armature", c.arm_armature)?;
        non_negative("control.finger_armature", c.finger_armature)?;

        let s = &self.scene;
        non_negative("scene.gravity", s.gravity)?;
        positive("scene.cube_size", s.cube_size)?;
        positive("scene.cube_mass", s.cube_mass)?;
        non_negative("scene.cube_friction", s.cube_friction)?;
        non_negative("scene.pad_friction", s.pad_friction)?;
        non_negative("scene.table_friction", s.table_friction)?;
        finite("scene.table_center", s.table_center[0])?;
        finite("scene.table_center", s.table_center[1])?;
        positive("scene.table_half_extents", s.table_half_extents[0])?;
        positive("scene.table_half_extents", s.table_half_extents[1])?;
        for v in s.cube_spawn {
            finite("scene.cube_spawn", v)?;
        }
        range("scene.cube_offset_x", s.cube_offset_x)?;
        range("scene.cube_offset_y", s.cube_offset_y)?;
        range("scene.goal_x", s.goal_x)?;
        range("scene.goal_y", s.goal_y)?;
        range("scene.goal_z", s.goal_z)?;

        let r = &self.reward;
        for (field, v) in [
            ("reward.reach_weight", r.reach_weight),
            ("reward.lift_weight", r.lift_weight),
            ("reward.lift_height", r.lift_height),
            ("reward.goal_weight", r.goal_weight),
            ("reward.precise_weight", r.precise_weight),
            ("reward.action_rate_weight", r.action_rate_weight),
            ("reward.joint_vel_weight", r.joint_vel_weight),
            ("reward.action_rate_weight_final", r.action_rate_weight_final),
            ("reward.joint_vel_weight_final", r.joint_vel_weight_final),
            ("reward.scale", r.scale),
        ] {
            finite(field, v)?;
        }
        positive("reward.reach_std", r.reach_std)?;
        positive("reward.goal_std", r.goal_std)?;
        positive("reward.precise_std", r.precise_std)?;

        let v = &self.solver;
        if v.iterations == 0 {
            return bad("solver.iterations", "0".into(), "an integer >= 1");
        }
        if v.pgs_iterations == 0 {
            return bad("solver.pgs_iterations", "0".into(), "an integer >= 1");
        }
        positive("solver.contact_natural_frequency", v.contact_natural_frequency)?;
        non_negative("solver.contact_damping_ratio", v.contact_damping_ratio)?;
        Ok(())
    }
}

/// A parameter of [`EnvConfig`] outside its valid range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("env config error: `{field}` = {value}, expected {expected}")]
pub struct EnvConfigError {
    /// Dotted path of the field inside `[env]`.
    pub field: &'static str,
    /// The offending value.
    pub value: String,
    /// What would have been accepted.
    pub expected: &'static str,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            physics_dt: 0.01,
            decimation: 2,
            episode_length_s: 5.0,
            success_threshold: 0.04,
            lift_hold_steps: 50,
            drop_height: -0.05,
            control: ControlConfig::default(),
            scene: SceneConfig::default(),
            reward: RewardConfig::default(),
            solver: SolverConfig::default(),
        }
    }
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self {
            default_joint_pos: [0.0, -0.569, 0.0, -2.810, 0.0, 3.037, 0.741],
            default_finger_pos: 0.04,
            action_scale: 0.5,
            action_clip: 10.0,
            gripper_open: 0.04,
            gripper_closed: 0.0,
            arm_stiffness: 80.0,
            arm_damping: 4.0,
            finger_stiffness: 2000.0,
            finger_damping: 100.0,
            arm_armature: 0.1,
            finger_armature: 0.1,
            gravity_compensation: true,
        }
    }
}

impl Default for SceneConfig {
    fn default() -> Self {
        Self {
            gravity: 9.81,
            cube_size: 0.04,
            cube_mass: 0.1,
            cube_friction: 1.0,
            pad_friction: 1.0,
            table_friction: 0.5,
            table_center: [0.45, 0.0],
            table_half_extents: [0.5, 0.6],
            cube_spawn: [0.5, 0.0, 0.055],
            cube_offset_x: [-0.1, 0.1],
            cube_offset_y: [-0.25, 0.25],
            goal_x: [0.4, 0.6],
            goal_y: [-0.25, 0.25],
            goal_z: [0.25, 0.5],
            cube_can_sleep: true,
            colliding_links: vec!["panda_hand".to_owned(), "panda_leftfinger".to_owned(), "panda_rightfinger".to_owned()],
        }
    }
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            reach_weight: 1.0,
            reach_std: 0.1,
            lift_weight: 15.0,
            lift_height: 0.04,
            goal_weight: 16.0,
            goal_std: 0.3,
            precise_weight: 5.0,
            precise_std: 0.05,
            action_rate_weight: -1e-4,
            joint_vel_weight: -1e-4,
            curriculum_steps: 160_000,
            action_rate_weight_final: -0.1,
            joint_vel_weight_final: -0.1,
            scale: 0.02,
        }
    }
}

impl Default for SolverConfig {
    fn default() -> Self {
        Self {
            iterations: 1,
            pgs_iterations: 2,
            stabilization_iterations: 1,
            contact_natural_frequency: 100.0,
            contact_damping_ratio: 10.0,
            contact_recycling: false,
            implicit_coriolis: false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pins every default to the value its doc comment states (and Isaac Lab's where it has one).
    #[test]
    fn defaults_match_the_docs() {
        let c = EnvConfig::default();
        assert_eq!(c.physics_dt, 0.01);
        assert_eq!(c.decimation, 2);
        assert_eq!(c.episode_length_s, 5.0);
        assert_eq!(c.max_episode_steps(), 250);
        assert!((c.control_dt() - 0.02).abs() < 1e-7);
        assert_eq!(c.success_threshold, 0.04);
        assert_eq!(c.lift_hold_steps, 50);
        assert_eq!(c.drop_height, -0.05);

        let k = &c.control;
        assert_eq!(k.default_joint_pos, [0.0, -0.569, 0.0, -2.810, 0.0, 3.037, 0.741]);
        assert_eq!(k.default_finger_pos, 0.04);
        assert_eq!(k.action_scale, 0.5);
        assert_eq!(k.action_clip, 10.0);
        assert_eq!((k.gripper_open, k.gripper_closed), (0.04, 0.0));
        assert_eq!((k.arm_stiffness, k.arm_damping), (80.0, 4.0));
        assert_eq!((k.finger_stiffness, k.finger_damping), (2000.0, 100.0));
        assert_eq!((k.arm_armature, k.finger_armature), (0.1, 0.1));
        assert!(k.gravity_compensation);

        let s = &c.scene;
        assert_eq!(s.gravity, 9.81);
        assert_eq!((s.cube_size, s.cube_mass), (0.04, 0.1));
        assert_eq!((s.cube_friction, s.pad_friction, s.table_friction), (1.0, 1.0, 0.5));
        assert_eq!((s.table_center, s.table_half_extents), ([0.45, 0.0], [0.5, 0.6]));
        assert_eq!(s.cube_spawn, [0.5, 0.0, 0.055]);
        assert_eq!((s.cube_offset_x, s.cube_offset_y), ([-0.1, 0.1], [-0.25, 0.25]));
        assert_eq!((s.goal_x, s.goal_y, s.goal_z), ([0.4, 0.6], [-0.25, 0.25], [0.25, 0.5]));
        assert!(s.cube_can_sleep);
        assert_eq!(s.colliding_links, ["panda_hand", "panda_leftfinger", "panda_rightfinger"]);

        let r = &c.reward;
        assert_eq!((r.reach_weight, r.reach_std), (1.0, 0.1));
        assert_eq!((r.lift_weight, r.lift_height), (15.0, 0.04));
        assert_eq!((r.goal_weight, r.goal_std), (16.0, 0.3));
        assert_eq!((r.precise_weight, r.precise_std), (5.0, 0.05));
        assert_eq!((r.action_rate_weight, r.joint_vel_weight), (-1e-4, -1e-4));
        assert_eq!(r.curriculum_steps, 160_000);
        assert_eq!((r.action_rate_weight_final, r.joint_vel_weight_final), (-0.1, -0.1));
        assert_eq!(r.scale, 0.02);

        let v = &c.solver;
        assert_eq!((v.iterations, v.pgs_iterations, v.stabilization_iterations), (1, 2, 1));
        assert_eq!((v.contact_natural_frequency, v.contact_damping_ratio), (100.0, 10.0));
        assert!(!v.contact_recycling);
        assert!(!v.implicit_coriolis);

        c.validate().expect("the defaults are valid");
    }

    #[test]
    fn toml_overrides_one_field_and_rejects_typos() {
        let c: EnvConfig = toml::from_str("decimation = 4\n[reward]\nlift_weight = 3.0\n").unwrap();
        assert_eq!(c.decimation, 4);
        assert_eq!(c.reward.lift_weight, 3.0);
        assert_eq!(c.reward.goal_weight, 16.0);
        let err = toml::from_str::<EnvConfig>("[scene]\ncube_mas = 0.2\n").unwrap_err();
        assert!(err.to_string().contains("cube_mas"), "{err}");
    }

    #[test]
    fn round_trips_through_toml() {
        let c = EnvConfig::default();
        let text = toml::to_string(&c).unwrap();
        assert_eq!(toml::from_str::<EnvConfig>(&text).unwrap(), c);
    }

    #[test]
    fn validate_names_the_bad_field() {
        let mut c = EnvConfig::default();
        c.scene.goal_z = [0.5, 0.25];
        let err = c.validate().unwrap_err();
        assert_eq!(err.field, "scene.goal_z");
        assert!(err.to_string().contains("[0.5, 0.25]"), "{err}");

        let c = EnvConfig { physics_dt: f32::NAN, ..EnvConfig::default() };
        assert_eq!(c.validate().unwrap_err().field, "physics_dt");

        let c = EnvConfig { decimation: 0, ..EnvConfig::default() };
        assert_eq!(c.validate().unwrap_err().field, "decimation");
    }
}
