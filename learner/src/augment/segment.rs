//! What a generated sample is: an H-step segment of a demonstration, as one flat vector.
//!
//! A segment holds H + 1 observations `o_0 … o_H` and the H actions `a_0 … a_{H−1}` between
//! them (the last observation is the one the segment's chunks bootstrap from). Of an
//! observation ([`shared::layout`]) only the *state* is generated per step — joint positions,
//! joint velocities, cube position (21 floats); the rest is derivable and left out: the goal
//! pose (7) is constant within an episode and appears once, and `last_action` (8) is the
//! previous step's action, so only the one before `a_0` appears. The vector is
//!
//! `[goal (7) | last action before a_0 (8) | state_0 … state_H (21 each) | a_0 … a_{H−1} (8 each)]`
//!
//! — `7 + 8 + 21(H + 1) + 8H` floats (268 for H = 8). Rewards, termination and success are not
//! generated: the env's reward code recomputes them from the decoded observations.
//!
//! Segments are cut from demonstrations with `s + H ≤ length`; the last one may end at the
//! demonstration's end only if it was cut (its stored next observation is the episode's own).
//! GTA (Lee et al. 2024) generates sub-trajectories like this; SynthER (Lu et al. 2023)
//! single transitions (H = 1).

use serde::{Deserialize, Serialize};
use shared::dataset::{Demos, Ending};
use shared::layout::{ACT_DIM, GRIPPER_ACTION, OBS_DIM, OBS_GROUPS};

/// Metadata key under which a generator's checkpoint carries its [`SegmentSpec`].
pub const KEY_SEGMENT: &str = "liftrl.segment";

/// Floats of the per-step state (joint positions, joint velocities, cube position).
pub const STATE_DIM: usize = 21;
/// Floats of the goal pose.
pub const GOAL_DIM: usize = 7;
const GOAL_OFFSET: usize = OBS_GROUPS[3].offset;
const LAST_ACTION_OFFSET: usize = OBS_GROUPS[4].offset;

/// The segment layout: its length H and the representation's version.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SegmentSpec {
    /// Control steps per segment (H ≥ 1).
    pub horizon: usize,
    /// Representation version (1: the layout above).
    pub version: u32,
}

impl SegmentSpec {
    /// H-step segments in the current representation.
    pub fn new(horizon: usize) -> Self {
        Self { horizon, version: 1 }
    }

    /// Refuses what this build cannot decode.
    pub fn validate(&self) -> Result<(), String> {
        if self.version != 1 {
            return Err(format!("segment representation version {}, this build knows version 1", self.version));
        }
        if !(1..=256).contains(&self.horizon) {
            return Err(format!("segment horizon {} (expected 1..=256)", self.horizon));
        }
        Ok(())
    }

    /// Floats per segment vector.
    pub fn dim(&self) -> usize {
        GOAL_DIM + ACT_DIM + STATE_DIM * (self.horizon + 1) + ACT_DIM * self.horizon
    }

    fn state_offset(&self, t: usize) -> usize {
        GOAL_DIM + ACT_DIM + STATE_DIM * t
    }

    fn action_offset(&self, t: usize) -> usize {
        GOAL_DIM + ACT_DIM + STATE_DIM * (self.horizon + 1) + ACT_DIM * t
    }

    /// Every segment of `demos` starting at a multiple of `stride` inside its demonstration,
    /// as rows `[n, dim]`.
    pub fn extract(&self, demos: &Demos, stride: usize) -> Vec<f32> {
        let h = self.horizon;
        let mut rows = Vec::new();
        let mut obs = vec![0.0f32; (h + 1) * OBS_DIM];
        for i in 0..demos.num_demos() {
            let d = demos.demo(i);
            let len = d.len();
            for s in (0..len).step_by(stride.max(1)) {
                if s + h > len || (s + h == len && d.ending != Ending::Cut) {
                    break;
                }
                for t in 0..=h {
                    let src = if s + t < len { &d.obs[(s + t) * OBS_DIM..(s + t + 1) * OBS_DIM] } else { d.next_obs };
                    obs[t * OBS_DIM..(t + 1) * OBS_DIM].copy_from_slice(src);
                }
                let start = rows.len();
                rows.resize(start + self.dim(), 0.0);
                self.encode(&obs, &d.actions[s * ACT_DIM..(s + h) * ACT_DIM], &mut rows[start..]);
            }
        }
        rows
    }

    /// One segment's vector from its `H + 1` observations and `H` actions.
    pub fn encode(&self, obs: &[f32], actions: &[f32], out: &mut [f32]) {
        out[..GOAL_DIM].copy_from_slice(&obs[GOAL_OFFSET..GOAL_OFFSET + GOAL_DIM]);
        out[GOAL_DIM..GOAL_DIM + ACT_DIM].copy_from_slice(&obs[LAST_ACTION_OFFSET..LAST_ACTION_OFFSET + ACT_DIM]);
        for t in 0..=self.horizon {
            let o = self.state_offset(t);
            out[o..o + STATE_DIM].copy_from_slice(&obs[t * OBS_DIM..t * OBS_DIM + STATE_DIM]);
        }
        let a = self.action_offset(0);
        out[a..a + ACT_DIM * self.horizon].copy_from_slice(&actions[..ACT_DIM * self.horizon]);
    }

    /// The `H + 1` observations `[H + 1, 36]` and `H` actions `[H, 8]` of a segment vector:
    /// the goal repeated, `last_action` from the previous action, and every gripper value
    /// snapped to ±1 (the env only reads its sign; `a < 0` closes) — the one before `a_0` to
    /// the nearest of −1, 0, 1 (0 at an episode's first step). Returns how many gripper values
    /// moved.
    pub fn decode(&self, row: &[f32], obs: &mut [f32], actions: &mut [f32]) -> usize {
        let h = self.horizon;
        let a0 = self.action_offset(0);
        actions[..h * ACT_DIM].copy_from_slice(&row[a0..a0 + h * ACT_DIM]);
        let mut last = [0.0f32; ACT_DIM];
        last.copy_from_slice(&row[GOAL_DIM..GOAL_DIM + ACT_DIM]);
        let mut snapped = 0;
        let mut snap = |g: &mut f32, s: f32| {
            snapped += usize::from(*g != s);
            *g = s;
        };
        // The action before an episode's first step is all zeros: that one may snap to 0.
        let g = last[GRIPPER_ACTION];
        snap(&mut last[GRIPPER_ACTION], if g.abs() < 0.5 { 0.0 } else { g.signum() });
        for a in actions[..h * ACT_DIM].chunks_exact_mut(ACT_DIM) {
            let g = a[GRIPPER_ACTION];
            snap(&mut a[GRIPPER_ACTION], if g < 0.0 { -1.0 } else { 1.0 });
        }
        for t in 0..=h {
            let o = &mut obs[t * OBS_DIM..(t + 1) * OBS_DIM];
            let s = self.state_offset(t);
            o[..STATE_DIM].copy_from_slice(&row[s..s + STATE_DIM]);
            o[GOAL_OFFSET..GOAL_OFFSET + GOAL_DIM].copy_from_slice(&row[..GOAL_DIM]);
            let prev = if t == 0 { &last[..] } else { &actions[(t - 1) * ACT_DIM..t * ACT_DIM] };
            o[LAST_ACTION_OFFSET..LAST_ACTION_OFFSET + ACT_DIM].copy_from_slice(prev);
        }
        snapped
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::dataset::{DemoInfo, DemoMeta};

    /// A demonstration of `len` steps whose observation fields follow the env's rules (the goal
    /// constant, `last_action` the previous action, ±1 grippers).
    fn demo(len: usize, ending: Ending) -> Demos {
        let mut obs = vec![0.0f32; len * OBS_DIM];
        let mut actions = vec![0.0f32; len * ACT_DIM];
        for t in 0..len {
            for j in 0..ACT_DIM {
                actions[t * ACT_DIM + j] = if j == GRIPPER_ACTION {
                    if t % 3 == 0 {
                        -1.0
                    } else {
                        1.0
                    }
                } else {
                    (t * 10 + j) as f32 * 0.01
                };
            }
        }
        for t in 0..len {
            let o = &mut obs[t * OBS_DIM..(t + 1) * OBS_DIM];
            for (j, v) in o[..STATE_DIM].iter_mut().enumerate() {
                *v = (t * 100 + j) as f32 * 0.001;
            }
            for (j, v) in o[GOAL_OFFSET..GOAL_OFFSET + GOAL_DIM].iter_mut().enumerate() {
                *v = 0.5 + j as f32;
            }
            if t > 0 {
                o[LAST_ACTION_OFFSET..].copy_from_slice(&actions[(t - 1) * ACT_DIM..t * ACT_DIM]);
            }
        }
        let mut next = obs[(len - 1) * OBS_DIM..].to_vec();
        next[0] = 9.0;
        next[LAST_ACTION_OFFSET..].copy_from_slice(&actions[(len - 1) * ACT_DIM..]);
        Demos {
            meta: DemoMeta::new(40, Default::default()),
            obs,
            actions,
            rewards: vec![0.0; len],
            next_obs: next,
            demos: vec![DemoInfo { first_step: 0, len, source_episode: 0, start_step: 0, ending, success: false, lifted: false }],
        }
    }

    #[test]
    fn extract_then_decode_gives_back_the_observations_and_actions() {
        let spec = SegmentSpec::new(4);
        assert_eq!(spec.dim(), 7 + 8 + 21 * 5 + 8 * 4);
        let d = demo(10, Ending::Cut);
        let rows = spec.extract(&d, 1);
        // Starts 0..=6: the last one ends at the demonstration's (cut) end.
        assert_eq!(rows.len(), 7 * spec.dim());
        let (mut obs, mut act) = (vec![0.0; 5 * OBS_DIM], vec![0.0; 4 * ACT_DIM]);
        for (s, row) in rows.chunks_exact(spec.dim()).enumerate() {
            assert_eq!(spec.decode(row, &mut obs, &mut act), 0, "the demonstration's grippers are already ±1");
            for t in 0..=4 {
                let want = if s + t < 10 { &d.obs[(s + t) * OBS_DIM..(s + t + 1) * OBS_DIM] } else { &d.next_obs[..] };
                assert_eq!(&obs[t * OBS_DIM..(t + 1) * OBS_DIM], want, "segment {s}, step {t}");
            }
            assert_eq!(&act[..], &d.actions[s * ACT_DIM..(s + 4) * ACT_DIM]);
        }
        // An episode that ended: the stored next observation is another episode's; no segment
        // ends there.
        assert_eq!(spec.extract(&demo(10, Ending::Truncated), 1).len(), 6 * spec.dim());
        assert_eq!(spec.extract(&demo(10, Ending::Cut), 3).len(), 3 * spec.dim());
        // starts 0, 3, 6
    }

    #[test]
    fn decoding_snaps_grippers() {
        let spec = SegmentSpec::new(2);
        let mut row = spec.extract(&demo(5, Ending::Cut), 1)[..spec.dim()].to_vec();
        let a0 = spec.action_offset(0) + GRIPPER_ACTION;
        row[a0] = -0.3;
        row[a0 + ACT_DIM] = 0.2;
        let (mut obs, mut act) = (vec![0.0; 3 * OBS_DIM], vec![0.0; 2 * ACT_DIM]);
        assert_eq!(spec.decode(&row, &mut obs, &mut act), 2);
        assert_eq!((act[GRIPPER_ACTION], act[ACT_DIM + GRIPPER_ACTION]), (-1.0, 1.0));
        assert_eq!(obs[OBS_DIM + LAST_ACTION_OFFSET + GRIPPER_ACTION], -1.0, "o_1's last action is the snapped a_0");
    }
}
