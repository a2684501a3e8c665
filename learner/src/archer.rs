//! ArCHer offline pretraining, IQL flavour (seed 1; DESIGN §6): a chunk-level critic (Q and V)
//! and an action-level actor trained by advantage-weighted regression, all on the one
//! transformer, with a Polyak-averaged target copy. The algorithm, with its models, optimiser
//! and buffers.
//!
//! One [`Archer::update`] on a minibatch of chunk-level transitions (s, A = a₁…a_k, R, s',
//! terminated, truncated) from [`ChunkBatch`], with `c` = [`ArcherConfig::reward_scale`]:
//!
//! ```text
//! target pass:   Q̄ = Q_target(s, A),  V̄ = V_target(s),  V̄' = V_target(s')
//! Q target:      y = c·R + γᵏ · (1 − terminated) · (truncated ? V̄ : V̄')
//! critic:        L_Q = mean((Q(s, A) − y)²)                          (TD, 1 step of chunks)
//!                L_V = mean(|τ − 1(Q̄ − V < 0)| · (Q̄ − V(s))²)        (expectile τ)
//! actor:         w   = min(exp(β · (Q̄ − V(s))), w_max)                (constant, no gradient)
//!                L_π = −mean(w · log π(A | s)),  log π summed over the chunk's k·8 dims
//! total:         q_coef·L_Q + v_coef·L_V + actor_coef·L_π → one backward, one AdamW step
//!                (policy path at actor_lr; V and Q heads at critic_lr; global norm clip)
//! target:        θ̄ ← θ̄ + polyak · (θ − θ̄)
//! ```
//!
//! A time-out bootstraps from V̄ of the chunk's own start state, as PPO's GAE does (the env
//! auto-resets, so the observation after a time-out is not the episode's). The critic's shared
//! trunk is the policy path: Q's and V's gradients shape the same encoder and decoder the actor
//! uses (seed 1: "one transformer serves as actor and critic").
//!
//! **Units.** The critic learns in scaled reward units: `c` times the rewards of the batch
//! (the `pretrain` runner sets `c` so that it learns in 0.01 × the raw reward terms' sum,
//! whatever `env.reward.scale` the demonstrations were recorded with: raw lift rewards reach
//! ~37 per control step and discounted values ~1,800, which a head initialised near 0 cannot
//! reach at offline learning rates, and β of the advantage weights means the same at any
//! scale). [`Archer::save`] writes the V and Q heads rescaled by `value_units / c` (their last
//! linear layer, exactly), so the checkpoint's V and Q are in the run's reward units, the
//! units PPO's value loss uses after `train --init`, and records that scale
//! ([`EXTRA_REWARD_SCALE`]) so a run with another scale converts them. The checkpoint carries
//! `pretrain.critic = 1`, which tells PPO to keep the V head.

use std::path::Path;

use shared::dataset::ChunkBatch;
use shared::nn::checkpoint::{self, CheckpointError, TrainState};
use shared::nn::loss::{awr_loss, expectile_loss, gaussian_log_prob, gaussian_log_prob_backward, value_loss};
use shared::nn::{
    polyak_update, ActorCritic, AdamW, AdamWConfig, HeadGradBuf, InferWorkspace, NnError, OptimError, ParamGroup, TrainWorkspace,
};

use crate::bc::COUNTER_STEPS;

/// Checkpoint counter set to 1 by ArCHer: the V head learned (PPO keeps it).
pub const COUNTER_CRITIC: &str = "pretrain.critic";
/// Checkpoint counter set to 1 by ArCHer.
pub const COUNTER_ARCHER: &str = "pretrain.archer";

/// ArCHer hyper-parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct ArcherConfig {
    /// Learning rate of the policy path (default: `6e-5`, seed 1's offline rate).
    pub actor_lr: f32,
    /// Learning rate of the V and Q heads (default: `3e-4`).
    pub critic_lr: f32,
    /// Discount per control step (default: `0.98`, the run config's `ppo.gamma`); chunks are
    /// discounted by γᵏ. Must be the γ the chunk rewards were summed with.
    pub gamma: f32,
    /// Expectile τ of the V regression (default: `0.8`; DESIGN: 0.7–0.9).
    pub expectile: f32,
    /// Inverse temperature β of the advantage weights (default: `3.0`, IQL's).
    pub beta: f32,
    /// Cap on the advantage weights (default: `100`).
    pub max_weight: f32,
    /// Polyak rate of the target network per step (default: `0.005`).
    pub polyak: f32,
    /// Factor on the rewards while learning (default: `0.01`; see the module docs).
    pub reward_scale: f32,
    /// Weight of the Q loss (default: `1`).
    pub q_coef: f32,
    /// Weight of the V loss (default: `1`).
    pub v_coef: f32,
    /// Weight of the AWR loss (default: `1`).
    pub actor_coef: f32,
    /// Global gradient-norm clip (default: `1.0`).
    pub max_grad_norm: f32,
    /// Factor from the demonstrations' reward units to the units of the saved V and Q heads
    /// (default: `1`). The `pretrain` runner sets it to the run's `env.reward.scale` over the
    /// one the demonstrations were recorded with, so the critic arrives in the units PPO sees;
    /// training itself (and so the policy) does not depend on it.
    pub value_units: f32,
    /// The `env.reward.scale` of the run the saved critic is for (default: `1`), written to
    /// the checkpoint as `extra.pretrain.reward_scale` so that `train --init` with another
    /// scale converts the critic instead of fine-tuning with values in the wrong units.
    pub saved_reward_scale: f32,
}

/// Checkpoint extra: the reward scale the saved V and Q heads are in.
pub const EXTRA_REWARD_SCALE: &str = "pretrain.reward_scale";

impl Default for ArcherConfig {
    fn default() -> Self {
        Self {
            actor_lr: 6e-5,
            critic_lr: 3e-4,
            gamma: 0.98,
            expectile: 0.8,
            beta: 3.0,
            max_weight: 100.0,
            polyak: 0.005,
            reward_scale: 0.01,
            q_coef: 1.0,
            v_coef: 1.0,
            actor_coef: 1.0,
            max_grad_norm: 1.0,
            value_units: 1.0,
            saved_reward_scale: 1.0,
        }
    }
}

impl ArcherConfig {
    /// Checks the ranges; the message names the field.
    pub fn validate(&self) -> Result<(), ArcherError> {
        let bad = |field: &'static str, value: f32, expected: &'static str| Err(ArcherError::Config { field, value, expected });
        for (field, v) in [("actor_lr", self.actor_lr), ("critic_lr", self.critic_lr), ("max_weight", self.max_weight)] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(field, v, "a finite number >= 0");
            }
        }
        for (field, v) in [
            ("reward_scale", self.reward_scale),
            ("max_grad_norm", self.max_grad_norm),
            ("value_units", self.value_units),
            ("saved_reward_scale", self.saved_reward_scale),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(field, v, "a positive number");
            }
        }
        if !(0.0..=1.0).contains(&self.gamma) {
            return bad("gamma", self.gamma, "0..=1");
        }
        if !(self.expectile > 0.0 && self.expectile < 1.0) {
            return bad("expectile", self.expectile, "strictly between 0 and 1");
        }
        if !(0.0..=1.0).contains(&self.polyak) {
            return bad("polyak", self.polyak, "0..=1");
        }
        if !(self.beta.is_finite() && self.beta >= 0.0) {
            return bad("beta", self.beta, "a finite number >= 0");
        }
        Ok(())
    }
}

/// Means over one update's samples.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ArcherStats {
    /// TD loss of Q (scaled units).
    pub q_loss: f64,
    /// Expectile loss of V (scaled units).
    pub v_loss: f64,
    /// AWR loss `−mean(w · log π)`.
    pub actor_loss: f64,
    /// Mean Q(s, A) (raw reward units).
    pub q_mean: f64,
    /// Mean V(s) (raw reward units).
    pub v_mean: f64,
    /// Mean advantage Q̄ − V (raw reward units).
    pub adv_mean: f64,
    /// Mean advantage weight.
    pub weight_mean: f64,
    /// Fraction of weights cut at `max_weight`.
    pub weight_clip_frac: f64,
    /// Mean log π(A | s) of the chunk.
    pub logp: f64,
    /// MSE of the means against the demonstration.
    pub mse: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
}

/// Why an update or a checkpoint failed.
#[derive(Debug, thiserror::Error)]
pub enum ArcherError {
    /// Writing the checkpoint.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// Inconsistent buffers (a bug).
    #[error(transparent)]
    Nn(#[from] NnError),
    /// The optimiser refused the step (non-finite gradient).
    #[error("archer step {step}: {source}")]
    Optim {
        /// Gradient step.
        step: u64,
        /// The optimiser's error.
        source: OptimError,
    },
    /// A hyper-parameter out of range.
    #[error("archer config error: {field} = {value}: expected {expected}")]
    Config {
        /// Field.
        field: &'static str,
        /// Value.
        value: f32,
        /// Accepted range.
        expected: &'static str,
    },
    /// The batch does not fit the model.
    #[error("archer: a batch of chunk length {batch} for a model with chunk length {model}")]
    ChunkLen {
        /// The batch's.
        batch: usize,
        /// The model's.
        model: usize,
    },
}

/// ArCHer: the model, its target copy, the optimiser, and every buffer, sized once for
/// minibatches of up to `batch`.
pub struct Archer {
    cfg: ArcherConfig,
    model: ActorCritic,
    target: ActorCritic,
    opt: AdamW,
    ws: TrainWorkspace,
    target_ws: TrainWorkspace,
    value_ws: InferWorkspace,
    hg: HeadGradBuf,
    grads: Vec<f32>,
    // [B] per-sample buffers.
    q_bar: Vec<f32>,
    v_bar: Vec<f32>,
    v_next: Vec<f32>,
    y: Vec<f32>,
    adv: Vec<f32>,
    logp: Vec<f32>,
    d_logp: Vec<f32>,
    steps: u64,
}

impl Archer {
    /// ArCHer on `model` (fresh, with its normaliser fitted); the target starts as a copy.
    pub fn new(model: ActorCritic, cfg: ArcherConfig, batch: usize, threads: usize) -> Result<Self, ArcherError> {
        cfg.validate()?;
        let opt_cfg = AdamWConfig { lr: cfg.actor_lr, max_grad_norm: Some(cfg.max_grad_norm), ..Default::default() };
        let mut opt = AdamW::new(model.layout(), opt_cfg);
        opt.set_lr(ParamGroup::Policy, cfg.actor_lr);
        opt.set_lr(ParamGroup::Value, cfg.critic_lr);
        opt.set_lr(ParamGroup::Q, cfg.critic_lr);
        let target = model.clone();
        let buf = || vec![0.0f32; batch];
        Ok(Self {
            ws: TrainWorkspace::with_threads(&model, batch, threads),
            target_ws: TrainWorkspace::with_threads(&model, batch, threads),
            value_ws: InferWorkspace::with_threads(&model, batch, threads),
            hg: HeadGradBuf::new(model.config(), batch),
            grads: vec![0.0; model.num_params()],
            q_bar: buf(),
            v_bar: buf(),
            v_next: buf(),
            y: buf(),
            adv: buf(),
            logp: buf(),
            d_logp: buf(),
            cfg,
            model,
            target,
            opt,
            steps: 0,
        })
    }

    /// Gradient steps so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The model being trained (V and Q heads in scaled units, see the module docs).
    pub fn model(&self) -> &ActorCritic {
        &self.model
    }

    /// The target copy.
    pub fn target(&self) -> &ActorCritic {
        &self.target
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &ArcherConfig {
        &self.cfg
    }

    /// One gradient step on the valid rows of `batch` (see the module docs).
    pub fn update(&mut self, batch: &ChunkBatch) -> Result<ArcherStats, ArcherError> {
        let k = self.model.config().chunk_len;
        if batch.chunk_len() != k {
            return Err(ArcherError::ChunkLen { batch: batch.chunk_len(), model: k });
        }
        let c = &self.cfg;
        let b = batch.len;
        let ka = b * k * shared::layout::ACT_DIM;
        let (obs, act) = (batch.obs(), batch.actions());

        // Target pass: Q̄(s, A), V̄(s), V̄(s').
        let th = self.target.forward_heads(&mut self.target_ws, obs, act, true)?;
        self.q_bar[..b].copy_from_slice(th.q);
        self.v_bar[..b].copy_from_slice(th.value);
        self.target.value(&mut self.value_ws, batch.next_obs(), &mut self.v_next[..b])?;
        let disc = c.gamma.powi(k as i32);
        for i in 0..b {
            let boot = if batch.truncated[i] > 0.5 { self.v_bar[i] } else { self.v_next[i] };
            self.y[i] = c.reward_scale * batch.reward[i] + disc * (1.0 - batch.terminated[i]) * boot;
        }

        // Online pass and the three losses, into one set of head gradients.
        let heads = self.model.forward_train(&mut self.ws, obs, act, true)?;
        self.hg.zero();
        let hg = &mut self.hg;
        let q_loss = value_loss(heads.q, &self.y[..b], None, c.q_coef, b, &mut hg.q[..b]);
        let v_loss = expectile_loss(heads.value, &self.q_bar[..b], c.expectile, c.v_coef, &mut hg.value[..b]);
        for i in 0..b {
            self.adv[i] = self.q_bar[i] - heads.value[i];
        }
        let (logp, d_logp) = (&mut self.logp[..b], &mut self.d_logp[..b]);
        gaussian_log_prob(heads.mu, heads.log_std, act, logp);
        d_logp.fill(0.0);
        let awr = awr_loss(logp, &self.adv[..b], c.beta, c.max_weight, c.actor_coef, d_logp);
        gaussian_log_prob_backward(heads.mu, heads.log_std, act, d_logp, &mut hg.mu[..ka], &mut hg.log_std[..ka]);

        let inv = 1.0 / c.reward_scale as f64;
        let mean = |v: &[f32]| v.iter().map(|&x| x as f64).sum::<f64>() / b.max(1) as f64;
        let mut st = ArcherStats {
            q_loss: q_loss as f64,
            v_loss: v_loss as f64,
            actor_loss: awr.loss as f64,
            q_mean: mean(heads.q) * inv,
            v_mean: mean(heads.value) * inv,
            adv_mean: mean(&self.adv[..b]) * inv,
            weight_mean: awr.weight_mean as f64,
            weight_clip_frac: awr.clip_frac as f64,
            logp: mean(logp),
            mse: heads.mu.iter().zip(act).map(|(m, a)| ((m - a) as f64).powi(2)).sum::<f64>() / ka.max(1) as f64,
            grad_norm: 0.0,
        };

        self.grads.fill(0.0);
        let d = shared::nn::HeadGrads { mu: &hg.mu[..ka], log_std: &hg.log_std[..ka], value: &hg.value[..b], q: &hg.q[..b] };
        self.model.backward(&mut self.ws, &d, &mut self.grads)?;
        let step = self.steps;
        let s = self.opt.step(self.model.params_mut(), &mut self.grads).map_err(|source| ArcherError::Optim { step, source })?;
        st.grad_norm = s.grad_norm as f64;
        polyak_update(self.target.params_mut(), self.model.params(), self.cfg.polyak);
        self.steps += 1;
        Ok(st)
    }

    /// The model as it is saved: V and Q heads rescaled by `value_units / reward_scale` (raw
    /// reward units by default).
    pub fn export_model(&self) -> ActorCritic {
        let mut m = self.model.clone();
        scale_critic_heads(&mut m, self.cfg.value_units / self.cfg.reward_scale);
        m
    }

    /// Saves [`export_model`](Self::export_model) atomically, with the counters
    /// `pretrain.steps`, `pretrain.archer = 1` and `pretrain.critic = 1`, and the critic's
    /// reward scale ([`EXTRA_REWARD_SCALE`]), and `provenance`.
    pub fn save(&self, path: &Path, provenance: Option<&str>) -> Result<(), ArcherError> {
        let mut train = TrainState { provenance: provenance.map(str::to_string), ..Default::default() };
        train.counters.insert(COUNTER_STEPS.into(), self.steps);
        train.counters.insert(COUNTER_ARCHER.into(), 1);
        train.counters.insert(COUNTER_CRITIC.into(), 1);
        train.extra.insert(EXTRA_REWARD_SCALE.into(), vec![self.cfg.saved_reward_scale]);
        checkpoint::save(path, &self.export_model(), Some(&train))?;
        Ok(())
    }
}

/// Multiplies the V and Q heads' outputs by `factor`, exactly: their last linear layer
/// (`head.{v,q}.fc2.{weight,bias}`) is scaled.
pub fn scale_critic_heads(model: &mut ActorCritic, factor: f32) {
    let ranges: Vec<_> = ["head.v.fc2.weight", "head.v.fc2.bias", "head.q.fc2.weight", "head.q.fc2.bias"]
        .iter()
        .filter_map(|n| model.layout().get(n).map(|e| e.range()))
        .collect();
    let p = model.params_mut();
    for r in ranges {
        p[r].iter_mut().for_each(|v| *v *= factor);
    }
}
