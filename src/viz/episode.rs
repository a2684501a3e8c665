//! Playing episodes with a policy and keeping everything a viewer needs, step by step.
//!
//! One [`Frame`] per control step `t` of an episode holds the state the policy saw (the scene
//! snapshot — every link's world pose and shapes, the cube, the table, the goal — the
//! observation and the TCP), the action it took, and what that action earned (reward, reward
//! terms, and how the episode ended if it did). The reward therefore belongs to the state *after*
//! the frame's action. The env resets inside the step that ends an episode, so the state after
//! the last action is never seen: an episode of `T` steps gives `T` frames, states
//! `s_0 … s_{T−1}`.
//!
//! Episodes run in one [`LiftEnv`], env index 0 of a batch seeded with the recording's seed, so a
//! recording shows exactly what `BatchEnv::new(cfg, n, seed)` env 0 plays with the same actions.
//! Rewards use the curriculum's initial weights (common step counter 0).

use std::sync::Arc;

use shared::env_config::EnvConfig;
use shared::layout::{ACT_DIM, OBS_DIM};
use simworker::env::{EpisodeEnd, LiftEnv};
use simworker::reward::{RewardTerms, RewardWeights};
use simworker::robot::RobotModel;
use simworker::snapshot::SceneSnapshot;

use super::policy::Policy;

/// One control step. See the module docs.
#[derive(Clone, Debug)]
pub struct Frame {
    /// Control step in the episode, from 0.
    pub step: u32,
    /// The scene before the action.
    pub scene: SceneSnapshot,
    /// The observation the policy acted on.
    pub obs: [f32; OBS_DIM],
    /// Tool centre point (robot base frame, m).
    pub tcp: [f32; 3],
    /// The action taken.
    pub action: [f32; ACT_DIM],
    /// The reward the action earned.
    pub reward: f32,
    /// Its unweighted terms.
    pub terms: RewardTerms,
    /// Sum of the episode's rewards up to and including this step.
    pub episode_return: f32,
    /// Set on the episode's last frame.
    pub end: Option<EpisodeEnd>,
}

/// One played episode.
#[derive(Clone, Debug)]
pub struct Episode {
    /// Its frames, one per control step.
    pub frames: Vec<Frame>,
    /// How it ended (also on the last frame).
    pub end: EpisodeEnd,
}

/// Plays `count` consecutive episodes of env 0 of a batch seeded with `seed`, acting with
/// `policy`.
pub fn play(cfg: &EnvConfig, robot: Arc<RobotModel>, policy: &mut Policy, seed: u64, count: usize) -> anyhow::Result<Vec<Episode>> {
    let mut env = LiftEnv::new(Arc::new(cfg.clone()), robot, seed, 0)?;
    let weights = RewardWeights::at_step(&cfg.reward, 0);
    let mut episodes = Vec::with_capacity(count);
    let mut obs = [0.0; OBS_DIM];
    for _ in 0..count {
        let mut frames = Vec::with_capacity(cfg.max_episode_steps() as usize);
        let mut episode_return = 0.0;
        loop {
            env.observe(&mut obs);
            let scene = env.snapshot();
            let tcp = env.tcp_position().to_array();
            let step = env.step_in_episode();
            let mut action = [0.0; ACT_DIM];
            policy.act(&obs, &mut action)?;
            let r = env.step(&action, &weights);
            episode_return += r.reward;
            frames.push(Frame { step, scene, obs, tcp, action, reward: r.reward, terms: r.terms, episode_return, end: r.end });
            if let Some(end) = r.end {
                policy.episode_ended();
                episodes.push(Episode { frames, end });
                break;
            }
        }
    }
    Ok(episodes)
}
