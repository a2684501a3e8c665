//! PPO on chunks (DESIGN §6): the algorithm, with its model, optimiser and buffers.
//!
//! One policy step is a chunk of k control steps. [`Ppo::update`] takes the iteration's
//! segments (held in shared memory, read in place) and runs
//!
//! 1. **returns** — chunk-level GAE ([`chunk_gae`]) from the rewards the workers reported and
//!    the values the actor computed; V of the observation after the last chunk is computed
//!    here. Advantages are normalised over the whole batch (rsl_rl's default);
//! 2. **epochs × minibatches** — for a random permutation of all (segment, step, env)
//!    samples: gather the minibatch, one teacher-forced pass for log π(chunk | s), V and the
//!    entropy, the clipped surrogate + (clipped) value loss − entropy bonus (on the entropy
//!    per control step), backward, AdamW
//!    with gradient-norm clipping; the adaptive-KL rule adjusts the learning rates after every
//!    minibatch (rsl_rl's);
//! 3. **normaliser** — the observation statistics absorb this iteration's observations, after
//!    the update, so the data of an iteration is collected and trained with the same
//!    normalisation.
//!
//! Offline → online (seed 1): for the first `freeze_actor_iters` iterations only the V head
//! learns (the actor — policy path and observation normaliser — is bit-for-bit unchanged),
//! then the actor's rate ramps linearly from 0 to its target over `lr_ramp_iters` iterations.
//! The pretrained normaliser stays as it was (`keep_pretrained_obs_norm`, default on): a
//! pretrained policy is sharp (σ near its floor), and online statistics drifting from the
//! demonstrations' shift its inputs. Keeping them slowed PPO's unlearning of an ArCHer policy
//! (success 31 % instead of 9 % after 1.5 M env steps) but did not stop it; more data per
//! update did (README, "Offline → online").
//!
//! The KL estimate is `mean((r − 1) − log r)` on the chunk ratio r (the rollout stores log π of
//! the behaviour policy, not its μ and σ, so rsl_rl's closed-form Gaussian KL is not available).

use std::path::{Path, PathBuf};

use rand::seq::SliceRandom;
use rand::SeedableRng;
use shared::config::{LrSchedule, PpoConfig, RunConfig};
use shared::ipc::payload::{ActionLayout, StepLayout};
use shared::layout::OBS_DIM;
use shared::nn::checkpoint::{self, CheckpointError, TrainState};
use shared::nn::loss::{gaussian_entropy, gaussian_log_prob, gaussian_log_prob_backward, ppo_clip_loss, value_loss};
use shared::nn::{ActorCritic, AdamW, AdamWConfig, HeadGradBuf, InferWorkspace, NnError, OptimError, ParamGroup, TrainWorkspace};

use crate::rollout::Segment;

/// Why an update or a checkpoint failed.
#[derive(Debug, thiserror::Error)]
pub enum PpoError {
    /// Reading or writing a checkpoint.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// A pass was called with inconsistent buffers (a bug).
    #[error(transparent)]
    Nn(#[from] NnError),
    /// The optimiser refused a step (non-finite gradient).
    #[error("ppo update at iteration {iteration}: {source}")]
    Optim {
        /// Iteration.
        iteration: u64,
        /// The optimiser's error.
        source: OptimError,
    },
    /// Non-finite values in the rollout.
    #[error(
        "ppo update at iteration {iteration}: non-finite {field} from worker {worker} (segment {segment}, chunk step {step}, env {env})"
    )]
    NonFinite {
        /// Iteration.
        iteration: u64,
        /// Field name.
        field: &'static str,
        /// Worker.
        worker: usize,
        /// Segment index.
        segment: u64,
        /// Chunk step.
        step: usize,
        /// Env.
        env: usize,
    },
    /// `--resume` found no checkpoint.
    #[error("no checkpoint to resume from in {0}")]
    NoCheckpoint(PathBuf),
    /// The model configuration is invalid.
    #[error(transparent)]
    Config(#[from] shared::nn::ConfigError),
}

/// Means over one update's minibatches.
#[derive(Clone, Copy, Debug, Default)]
pub struct UpdateStats {
    /// Clipped surrogate loss.
    pub policy_loss: f64,
    /// Value loss.
    pub value_loss: f64,
    /// Entropy of the chunk distribution.
    pub entropy: f64,
    /// KL(π_old ‖ π) estimate.
    pub approx_kl: f64,
    /// Fraction of clipped ratios.
    pub clip_fraction: f64,
    /// 1 − Var(returns − V_old) / Var(returns).
    pub explained_variance: f64,
    /// Actor learning rate at the end of the update.
    pub actor_lr: f64,
    /// Critic learning rate at the end of the update.
    pub critic_lr: f64,
}

/// PPO: model, optimiser, the iteration counter and every buffer, sized once.
pub struct Ppo {
    cfg: PpoConfig,
    model: ActorCritic,
    opt: AdamW,
    rng: rand_pcg::Pcg64,
    iteration: u64,
    env_steps: u64,
    /// Adaptive-KL factor on both learning rates.
    kl_scale: f32,
    envs: usize,
    step_layout: StepLayout,
    action_layout: ActionLayout,
    // Per-iteration storage, (S, T, E) flattened; S ≤ workers.
    reward: Vec<f32>,
    steps: Vec<f32>,
    terminated: Vec<f32>,
    truncated: Vec<f32>,
    values: Vec<f32>,
    last_values: Vec<f32>,
    advantages: Vec<f32>,
    returns: Vec<f32>,
    order: Vec<u32>,
    // Minibatch buffers.
    ws: TrainWorkspace,
    vws: InferWorkspace,
    grads: Vec<f32>,
    hg: HeadGradBuf,
    mb_obs: Vec<f32>,
    mb_act: Vec<f32>,
    mb_logp_old: Vec<f32>,
    mb_v_old: Vec<f32>,
    mb_adv: Vec<f32>,
    mb_ret: Vec<f32>,
    logp: Vec<f32>,
    d_logp: Vec<f32>,
}

const COUNTER_ITERATION: &str = "ppo.iteration";
const COUNTER_ENV_STEPS: &str = "ppo.env_steps";
const EXTRA_KL_SCALE: &str = "ppo.kl_scale";

impl Ppo {
    /// A fresh model and optimiser for `cfg`.
    pub fn new(cfg: &RunConfig) -> Result<Self, PpoError> {
        let model = ActorCritic::new(cfg.model.clone(), cfg.run.seed)?;
        Ok(Self::with_model(cfg, model, None))
    }

    /// Continues from a checkpoint written by [`save`](Self::save): model, optimiser moments,
    /// iteration and env-step counters, RNG, adaptive-KL state.
    pub fn resume(cfg: &RunConfig, path: &Path) -> Result<Self, PpoError> {
        let ck = checkpoint::load(path, Some(&cfg.model))?;
        Ok(Self::with_model(cfg, ck.model, ck.train))
    }

    /// Starts from a pretrained checkpoint (BC or ArCHer): its weights and normaliser, a fresh
    /// optimiser and counters. A BC checkpoint's value head never learned, so it is
    /// re-initialised (seed 1's protocol). With `ppo.keep_pretrained_obs_norm` the normaliser
    /// keeps the statistics the policy was pretrained with.
    pub fn from_pretrained(cfg: &RunConfig, path: &Path) -> Result<Self, PpoError> {
        let ck = checkpoint::load(path, Some(&cfg.model))?;
        let mut model = ck.model;
        let trained_critic = ck.train.as_ref().and_then(|t| t.counters.get("pretrain.critic").copied()).unwrap_or(0);
        if trained_critic == 0 {
            model.reinit(ParamGroup::Value, cfg.run.seed ^ 0x5eed);
        }
        if cfg.ppo.keep_pretrained_obs_norm {
            // Saved with the model (`liftrl.obs_norm.frozen`), so resumes keep it too.
            model.obs_norm_mut().set_frozen(true);
        }
        Ok(Self::with_model(cfg, model, None))
    }

    fn with_model(cfg: &RunConfig, model: ActorCritic, train: Option<TrainState>) -> Self {
        let envs = cfg.pipeline.envs_per_worker;
        let k = cfg.model.chunk_len;
        let n = cfg.pipeline.workers * cfg.segment_len() * envs;
        let mb = n.div_ceil(cfg.ppo.minibatches);
        let ka = k * shared::layout::ACT_DIM;
        let opt_cfg = AdamWConfig { lr: cfg.ppo.actor_lr, max_grad_norm: Some(cfg.ppo.max_grad_norm), ..Default::default() };
        let mut opt = AdamW::new(model.layout(), opt_cfg);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(cfg.run.seed ^ 0x9e37_79b9);
        let (mut iteration, mut env_steps, mut kl_scale) = (0, 0, 1.0);
        if let Some(t) = train {
            if let Some(o) = t.optimizer {
                opt = o;
            }
            if let Some(r) = t.rng {
                rng = r;
            }
            iteration = t.counters.get(COUNTER_ITERATION).copied().unwrap_or(0);
            env_steps = t.counters.get(COUNTER_ENV_STEPS).copied().unwrap_or(0);
            kl_scale = t.extra.get(EXTRA_KL_SCALE).and_then(|v| v.first().copied()).unwrap_or(1.0);
        }
        opt.set_max_grad_norm(Some(cfg.ppo.max_grad_norm));
        let threads = cfg.pipeline.learner_threads;
        let ws = TrainWorkspace::with_threads(&model, mb, threads);
        let vws = InferWorkspace::with_threads(&model, envs, threads);
        let grads = vec![0.0; model.num_params()];
        let hg = HeadGradBuf::new(model.config(), mb);
        Self {
            cfg: cfg.ppo.clone(),
            opt,
            rng,
            iteration,
            env_steps,
            kl_scale,
            envs,
            step_layout: StepLayout::new(envs),
            action_layout: ActionLayout::new(envs, k),
            reward: vec![0.0; n],
            steps: vec![0.0; n],
            terminated: vec![0.0; n],
            truncated: vec![0.0; n],
            values: vec![0.0; n],
            last_values: vec![0.0; n / cfg.segment_len().max(1)],
            advantages: vec![0.0; n],
            returns: vec![0.0; n],
            order: Vec::with_capacity(n),
            ws,
            vws,
            grads,
            hg,
            mb_obs: vec![0.0; mb * OBS_DIM],
            mb_act: vec![0.0; mb * ka],
            mb_logp_old: vec![0.0; mb],
            mb_v_old: vec![0.0; mb],
            mb_adv: vec![0.0; mb],
            mb_ret: vec![0.0; mb],
            logp: vec![0.0; mb],
            d_logp: vec![0.0; mb],
            model,
        }
    }

    /// Updates done so far (= the version of the current weights).
    pub fn iteration(&self) -> u64 {
        self.iteration
    }

    /// Control steps trained on so far.
    pub fn env_steps(&self) -> u64 {
        self.env_steps
    }

    /// Sets the env-step counter (the runner counts the data).
    pub fn set_env_steps(&mut self, n: u64) {
        self.env_steps = n;
    }

    /// The model.
    pub fn model(&self) -> &ActorCritic {
        &self.model
    }

    /// Floats of the flat weights (parameters + normaliser).
    pub fn flat_len(&self) -> usize {
        self.model.flat_len()
    }

    /// Architecture fingerprint of the weights.
    pub fn fingerprint(&self) -> u64 {
        self.model.fingerprint()
    }

    /// Writes the flat weights for publication.
    pub fn export_flat(&self, dst: &mut [f32]) {
        self.model.write_flat(dst).expect("buffer sized by flat_len");
    }

    /// Counts an iteration without changing the weights (consume-only learner).
    pub fn advance_without_update(&mut self) {
        self.iteration += 1;
    }

    /// Saves model, optimiser, counters and RNG atomically.
    pub fn save(&self, path: &Path) -> Result<(), PpoError> {
        let mut train = TrainState { optimizer: Some(self.opt.clone()), rng: Some(self.rng.clone()), ..Default::default() };
        train.counters.insert(COUNTER_ITERATION.into(), self.iteration);
        train.counters.insert(COUNTER_ENV_STEPS.into(), self.env_steps);
        train.extra.insert(EXTRA_KL_SCALE.into(), vec![self.kl_scale]);
        checkpoint::save(path, &self.model, Some(&train))?;
        Ok(())
    }

    /// Learning rates in force for this iteration: the freeze, then the ramp, times the
    /// adaptive-KL factor. Returns whether the actor trains.
    fn set_rates(&mut self) -> bool {
        let c = &self.cfg;
        let it = self.iteration;
        let ramp = if it < c.freeze_actor_iters {
            0.0
        } else if c.lr_ramp_iters > 0 {
            (((it - c.freeze_actor_iters) + 1) as f32 / c.lr_ramp_iters as f32).min(1.0)
        } else {
            1.0
        };
        let actor_trains = ramp > 0.0;
        if actor_trains {
            self.opt.unfreeze_all();
        } else {
            self.opt.freeze_all_except(&[ParamGroup::Value]);
        }
        self.opt.set_lr(ParamGroup::Policy, c.actor_lr * ramp * self.kl_scale);
        let critic_scale = if c.kl_scales_critic { self.kl_scale } else { 1.0 };
        self.opt.set_lr(ParamGroup::Value, c.critic_lr * critic_scale);
        self.opt.set_lr(ParamGroup::Q, c.critic_lr * critic_scale);
        actor_trains
    }

    /// rsl_rl's adaptive rule on the factor, keeping the actor rate within [min_lr, 1e-2]; the
    /// target is per control step, so a chunk's is `desired_kl · k`.
    fn adapt(&mut self, kl: f32) {
        let c = &self.cfg;
        if c.schedule != LrSchedule::Adaptive || !kl.is_finite() {
            return;
        }
        let (lo, hi) = (c.min_lr / c.actor_lr, 1e-2 / c.actor_lr);
        let target = c.desired_kl * self.action_layout.chunk_len as f32;
        if kl > 2.0 * target {
            self.kl_scale = (self.kl_scale / 1.5).max(lo.min(1.0));
        } else if kl < 0.5 * target && kl > 0.0 {
            self.kl_scale = (self.kl_scale * 1.5).min(hi.max(1.0));
        }
    }

    /// Copies the scalar fields of the segments into (S, T, E) arrays, checks them, and
    /// computes advantages and returns.
    fn compute_returns(&mut self, segments: &[Segment]) -> Result<usize, PpoError> {
        let e_n = self.envs;
        let mut n = 0;
        for (s, seg) in segments.iter().enumerate() {
            let t_len = seg.len();
            for t in 0..t_len {
                let next = self.step_layout.view(seg.steps[t + 1].payload());
                let act = self.action_layout.view(seg.actions[t].payload());
                let base = n + t * e_n;
                for e in 0..e_n {
                    let i = base + e;
                    self.reward[i] = next.reward[e];
                    self.steps[i] = next.steps[e];
                    self.terminated[i] = next.terminated[e];
                    self.truncated[i] = next.truncated[e];
                    self.values[i] = act.value[e];
                    for (field, v) in [("reward", next.reward[e]), ("value", act.value[e]), ("log-prob", act.logp[e])] {
                        if !v.is_finite() {
                            return Err(PpoError::NonFinite {
                                iteration: self.iteration,
                                field,
                                worker: seg.worker,
                                segment: seg.index,
                                step: t,
                                env: e,
                            });
                        }
                    }
                }
            }
            let last = self.step_layout.view(seg.steps[t_len].payload());
            let lv = &mut self.last_values[s * e_n..(s + 1) * e_n];
            self.model.value(&mut self.vws, last.obs, lv)?;
            let r = n..n + t_len * e_n;
            chunk_gae(
                e_n,
                self.cfg.gamma,
                self.cfg.lam,
                &self.reward[r.clone()],
                &self.steps[r.clone()],
                &self.terminated[r.clone()],
                &self.truncated[r.clone()],
                &self.values[r.clone()],
                lv,
                &mut self.advantages[r.clone()],
                &mut self.returns[r],
            );
            n += t_len * e_n;
        }
        // Normalise the advantages over the batch.
        let adv = &mut self.advantages[..n];
        let mean = adv.iter().map(|&a| a as f64).sum::<f64>() / n.max(1) as f64;
        let var = adv.iter().map(|&a| (a as f64 - mean).powi(2)).sum::<f64>() / n.max(1) as f64;
        let inv = 1.0 / (var.sqrt() + 1e-8);
        for a in adv.iter_mut() {
            *a = ((*a as f64 - mean) * inv) as f32;
        }
        Ok(n)
    }

    /// One PPO update on `segments`; calls `between_minibatches` after every minibatch (the
    /// runner keeps receiving there).
    pub fn update(&mut self, segments: &[Segment], between_minibatches: &mut dyn FnMut()) -> Result<UpdateStats, PpoError> {
        let n = self.compute_returns(segments)?;
        let explained_variance = explained_variance(&self.returns[..n], &self.values[..n]);
        let actor_trains = self.set_rates();
        let t_len = segments.first().map_or(0, |s| s.len());
        let e_n = self.envs;
        let ka = self.action_layout.chunk_len * shared::layout::ACT_DIM;
        let mb = n.div_ceil(self.cfg.minibatches);
        let mut st = UpdateStats { explained_variance, ..Default::default() };
        let mut count = 0usize;
        for _epoch in 0..self.cfg.epochs {
            self.order.clear();
            self.order.extend(0..n as u32);
            self.order.shuffle(&mut self.rng);
            for chunk_start in (0..n).step_by(mb.max(1)) {
                let b = mb.min(n - chunk_start);
                // Gather the minibatch from shared memory.
                for (j, &idx) in self.order[chunk_start..chunk_start + b].iter().enumerate() {
                    let i = idx as usize;
                    let (s, rem) = (i / (t_len * e_n), i % (t_len * e_n));
                    let (t, e) = (rem / e_n, rem % e_n);
                    let obs = self.step_layout.view(segments[s].steps[t].payload()).obs;
                    self.mb_obs[j * OBS_DIM..(j + 1) * OBS_DIM].copy_from_slice(&obs[e * OBS_DIM..(e + 1) * OBS_DIM]);
                    let act = self.action_layout.view(segments[s].actions[t].payload());
                    self.mb_act[j * ka..(j + 1) * ka].copy_from_slice(&act.actions[e * ka..(e + 1) * ka]);
                    self.mb_logp_old[j] = act.logp[e];
                    self.mb_v_old[j] = self.values[i];
                    self.mb_adv[j] = self.advantages[i];
                    self.mb_ret[j] = self.returns[i];
                }
                let (obs, act) = (&self.mb_obs[..b * OBS_DIM], &self.mb_act[..b * ka]);
                let heads = self.model.forward_train(&mut self.ws, obs, act, false)?;
                self.hg.zero();
                let d_logp = &mut self.d_logp[..b];
                d_logp.fill(0.0);
                let logp = &mut self.logp[..b];
                let (mu_len, hg) = (b * ka, &mut self.hg);
                gaussian_log_prob(heads.mu, heads.log_std, act, logp);
                let ppo = ppo_clip_loss(logp, &self.mb_logp_old[..b], &self.mb_adv[..b], self.cfg.clip, 1.0, d_logp);
                gaussian_log_prob_backward(heads.mu, heads.log_std, act, d_logp, &mut hg.mu[..mu_len], &mut hg.log_std[..mu_len]);
                // The bonus is on the entropy per control step (the chunk's over k): advantages
                // are normalised, so a bonus on the chunk's entropy would weigh k times more
                // against the surrogate than rsl_rl's coefficient means.
                let per_step = 1.0 / self.action_layout.chunk_len as f32;
                let entropy = gaussian_entropy(heads.log_std, b, -self.cfg.entropy_coef * per_step, &mut hg.log_std[..mu_len]);
                let clipped = self.cfg.clipped_value_loss.then_some((&self.mb_v_old[..b], self.cfg.clip));
                let vl = value_loss(heads.value, &self.mb_ret[..b], clipped, self.cfg.value_coef, &mut hg.value[..b]);
                let d = shared::nn::HeadGrads { mu: &hg.mu[..mu_len], log_std: &hg.log_std[..mu_len], value: &hg.value[..b], q: &[] };
                self.grads.fill(0.0);
                self.model.backward(&mut self.ws, &d, &mut self.grads)?;
                let iteration = self.iteration;
                self.opt.step(self.model.params_mut(), &mut self.grads).map_err(|source| PpoError::Optim { iteration, source })?;
                if actor_trains {
                    self.adapt(ppo.approx_kl);
                    self.set_rates();
                }
                st.policy_loss += ppo.loss as f64;
                st.value_loss += vl as f64;
                st.entropy += entropy as f64;
                st.approx_kl += ppo.approx_kl as f64;
                st.clip_fraction += ppo.clip_frac as f64;
                count += 1;
                between_minibatches();
            }
        }
        let c = count.max(1) as f64;
        for x in [&mut st.policy_loss, &mut st.value_loss, &mut st.entropy, &mut st.approx_kl, &mut st.clip_fraction] {
            *x /= c;
        }
        st.actor_lr = self.opt.lr(ParamGroup::Policy) as f64;
        st.critic_lr = self.opt.lr(ParamGroup::Value) as f64;
        // The normaliser learns from this iteration's observations, after the update — but
        // not while the actor is frozen (it feeds the policy, whose outputs must not move), nor
        // when it is frozen itself (a pretrained policy's statistics).
        for seg in segments.iter().filter(|_| actor_trains) {
            for s in &seg.steps[..seg.len()] {
                self.model.obs_norm_mut().update(self.step_layout.view(s.payload()).obs);
            }
        }
        self.iteration += 1;
        Ok(st)
    }
}

/// `1 − Var(returns − values) / Var(returns)`.
fn explained_variance(returns: &[f32], values: &[f32]) -> f64 {
    let n = returns.len().max(1) as f64;
    let mean = |it: &mut dyn Iterator<Item = f64>| it.sum::<f64>() / n;
    let mr = mean(&mut returns.iter().map(|&r| r as f64));
    let vr = mean(&mut returns.iter().map(|&r| (r as f64 - mr).powi(2)));
    let md = mean(&mut returns.iter().zip(values).map(|(&r, &v)| (r - v) as f64));
    let vd = mean(&mut returns.iter().zip(values).map(|(&r, &v)| ((r - v) as f64 - md).powi(2)));
    if vr > 0.0 {
        1.0 - vd / vr
    } else {
        f64::NAN
    }
}

/// Chunk-level returns of one segment, all arrays `(T, E)` row-major (chunk step, env).
///
/// A chunk step of `n` control steps earned `R = Σⱼ γʲ rⱼ` and is discounted by `γⁿ`:
///
/// ```text
/// R'ₜ = Rₜ + γⁿ · Vₜ · truncatedₜ              time-out: bootstrap (rsl_rl's approximation,
///                                             V of the chunk's own start state)
/// δₜ  = R'ₜ + γⁿ · Vₜ₊₁ · (1 − doneₜ) − Vₜ      doneₜ = terminatedₜ or truncatedₜ
/// Aₜ  = δₜ + γⁿ · λ · (1 − doneₜ) · Aₜ₊₁        λ once per chunk step
/// retₜ = Aₜ + Vₜ
/// ```
///
/// `values` holds V(sₜ) as the actor computed it; `last_values` is V(s_T) of the observation
/// after the last chunk (computed by the learner).
#[allow(clippy::too_many_arguments)]
pub fn chunk_gae(
    envs: usize,
    gamma: f32,
    lam: f32,
    reward: &[f32],
    steps: &[f32],
    terminated: &[f32],
    truncated: &[f32],
    values: &[f32],
    last_values: &[f32],
    advantages: &mut [f32],
    returns: &mut [f32],
) {
    let t_len = values.len() / envs;
    debug_assert_eq!(values.len(), t_len * envs);
    for (e, &last_value) in last_values.iter().enumerate().take(envs) {
        let mut next_adv = 0.0f32;
        let mut next_value = last_value;
        for t in (0..t_len).rev() {
            let i = t * envs + e;
            let disc = gamma.powf(steps[i]);
            let done = terminated[i] > 0.5 || truncated[i] > 0.5;
            let not_done = if done { 0.0 } else { 1.0 };
            let r = reward[i] + if truncated[i] > 0.5 { disc * values[i] } else { 0.0 };
            let delta = r + disc * next_value * not_done - values[i];
            let adv = delta + disc * lam * not_done * next_adv;
            advantages[i] = adv;
            returns[i] = adv + values[i];
            next_adv = adv;
            next_value = values[i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three chunk steps, one env, by hand: a normal step, a time-out, then a termination.
    #[test]
    fn chunk_gae_matches_a_hand_computed_case() {
        let (g, l) = (0.9f32, 0.5f32);
        let reward = [1.0, 2.0, 3.0];
        let steps = [2.0, 1.0, 3.0];
        let term = [0.0, 0.0, 1.0];
        let trunc = [0.0, 1.0, 0.0];
        let v = [0.5, 0.25, 2.0];
        let last = [10.0];
        let (mut a, mut r) = ([0.0f32; 3], [0.0f32; 3]);
        chunk_gae(1, g, l, &reward, &steps, &term, &trunc, &v, &last, &mut a, &mut r);
        // t = 2: terminated, no bootstrap: δ = 3 − 2 = 1; A = 1.
        let a2 = 1.0f32;
        // t = 1: time-out: R' = 2 + 0.9·0.25; done → δ = R' − 0.25 = 1.975; A = δ.
        let a1 = 2.0 + 0.9 * 0.25 - 0.25;
        // t = 0: δ = 1 + 0.81·0.25 − 0.5 = 0.7025; A = δ + 0.81·0.5·A₁.
        let a0 = 1.0 + 0.81 * 0.25 - 0.5 + 0.81 * 0.5 * a1;
        for (got, want) in a.iter().zip([a0, a1, a2]) {
            assert!((got - want).abs() < 1e-6, "{a:?} vs {:?}", [a0, a1, a2]);
        }
        for t in 0..3 {
            assert!((r[t] - (a[t] + v[t])).abs() < 1e-6);
        }
    }

    #[test]
    fn envs_are_independent() {
        // Env 1 is env 0's data; interleaving must not mix them.
        let reward = [1.0, 7.0, 2.0, 7.0];
        let steps = [4.0, 4.0, 4.0, 4.0];
        let zeros = [0.0; 4];
        let v = [0.1, 3.0, 0.2, 3.0];
        let (mut a, mut r) = ([0.0f32; 4], [0.0f32; 4]);
        chunk_gae(2, 0.98, 0.95, &reward, &steps, &zeros, &zeros, &v, &[0.3, 3.0], &mut a, &mut r);
        let (mut a1, mut r1) = ([0.0f32; 2], [0.0f32; 2]);
        chunk_gae(1, 0.98, 0.95, &[1.0, 2.0], &[4.0, 4.0], &[0.0; 2], &[0.0; 2], &[0.1, 0.2], &[0.3], &mut a1, &mut r1);
        assert_eq!([a[0], a[2]], a1);
    }
}
