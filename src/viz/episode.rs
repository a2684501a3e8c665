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
//! A [`Player`] runs one [`LiftEnv`], env index 0 of a batch seeded with the recording's seed, so
//! a recording shows exactly what `BatchEnv::new(cfg, n, seed)` env 0 plays with the same
//! actions; episodes follow each other in that env. [`Player::play_episode`] hands each frame to
//! a sink as it is played (an MCAP file streams them to disk); [`Player::record_episode`] keeps
//! them all (the filmstrip). Rewards use the curriculum's initial weights (common step
//! counter 0).

use std::sync::Arc;

use anyhow::Context;
use shared::env_config::EnvConfig;
use shared::layout::{ACT_DIM, OBS_DIM};
use simworker::env::{EpisodeEnd, LiftEnv};
use simworker::reward::{RewardTerms, RewardWeights};
use simworker::robot::RobotModel;
use simworker::snapshot::SceneSnapshot;

use super::policy::{ActionChoice, Policy, PolicySpec};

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

/// One played episode, kept whole (the filmstrip needs all of it).
#[derive(Clone, Debug)]
pub struct Episode {
    /// Its frames, one per control step.
    pub frames: Vec<Frame>,
    /// How it ended (also on the last frame).
    pub end: EpisodeEnd,
}

/// A policy playing one env, episode after episode. See the module docs.
pub struct Player {
    env: LiftEnv,
    policy: Policy,
    weights: RewardWeights,
}

impl Player {
    /// Env 0 of a batch seeded with `seed` under `cfg`, and `spec` loaded for it. Everything
    /// that can be wrong with the inputs (config, robot, checkpoint) fails here, before any
    /// step.
    pub fn new(cfg: &EnvConfig, spec: &PolicySpec, choice: ActionChoice, seed: u64) -> anyhow::Result<Self> {
        cfg.validate().context("invalid env config")?;
        let robot = Arc::new(RobotModel::embedded().context("loading the robot")?);
        let policy = Policy::load(spec, cfg, &robot, seed, choice)?;
        let env = LiftEnv::new(Arc::new(cfg.clone()), robot, seed, 0)?;
        Ok(Self { env, policy, weights: RewardWeights::at_step(&cfg.reward, 0) })
    }

    /// Plays the next episode, handing each frame to `sink` as it is played, and returns how
    /// the episode ended.
    pub fn play_episode(&mut self, mut sink: impl FnMut(&Frame) -> anyhow::Result<()>) -> anyhow::Result<EpisodeEnd> {
        let env = &mut self.env;
        let mut obs = [0.0; OBS_DIM];
        let mut episode_return = 0.0;
        loop {
            env.observe(&mut obs);
            let scene = env.snapshot();
            let tcp = env.tcp_position().to_array();
            let step = env.step_in_episode();
            let mut action = [0.0; ACT_DIM];
            self.policy.act(&obs, &mut action)?;
            let r = env.step(&action, &self.weights);
            episode_return += r.reward;
            sink(&Frame { step, scene, obs, tcp, action, reward: r.reward, terms: r.terms, episode_return, end: r.end })?;
            if let Some(end) = r.end {
                self.policy.episode_ended();
                return Ok(end);
            }
        }
    }

    /// Plays the next episode and keeps all its frames.
    pub fn record_episode(&mut self) -> anyhow::Result<Episode> {
        let mut frames = Vec::new();
        let end = self.play_episode(|f| {
            frames.push(f.clone());
            Ok(())
        })?;
        Ok(Episode { frames, end })
    }
}
