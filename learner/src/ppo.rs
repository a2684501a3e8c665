//! PPO on chunks (DESIGN §6): the algorithm, with its model, optimiser and buffers.
//!
//! One policy step is a chunk of k control steps. [`Ppo::update`] takes the iteration's data
//! as a [`Rollout`] (the learner's segments, held in shared memory and read in place; or
//! [`crate::rollout::RolloutBuf`] in tests) and runs
//!
//! 1. **returns** — chunk-level GAE ([`chunk_gae`]) from the rewards the workers reported and
//!    the values the actor computed; V of the observation after the last chunk is computed
//!    here. Advantages are normalised over the whole batch (rsl_rl's default);
//! 2. **epochs × minibatches** — for a random permutation of all (segment, step, env)
//!    samples: gather the minibatch, one teacher-forced pass for log π(chunk | s), V and the
//!    entropy, the clipped surrogate + (clipped) value loss − entropy bonus (on the entropy
//!    per control step), backward (the three micro-shard by micro-shard:
//!    [`ActorCritic::train_step`](shared::nn::ActorCritic::train_step)), AdamW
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
//! The KL estimate the adaptive rule uses is `mean((r − 1) − log r)` on the chunk ratio r (the
//! rollout stores log π of the behaviour policy, not its μ and σ). Diagnostics: the first
//! minibatch's ratio before any weight moved (1 on-policy; the lag otherwise), and the
//! closed-form chunk KL between the weights before and after the update on a fixed probe
//! (`UpdateStats::update_kl`). The minibatch step itself is [`Ppo::train_minibatch`] on plain
//! slices ([`Minibatch`]).

use std::path::{Path, PathBuf};

use rand::seq::SliceRandom;
use rand::SeedableRng;
use shared::config::{LrSchedule, PpoConfig, RunConfig};
use shared::ipc::payload::{ActionLayout, StepLayout};
use shared::layout::OBS_DIM;
use shared::nn::checkpoint::{self, CheckpointError, TrainState};
use shared::nn::loss::{gaussian_entropy, gaussian_log_prob, gaussian_log_prob_backward, kl_to_prior, ppo_clip_loss, value_loss};
use shared::nn::{
    ActorCritic, AdamW, AdamWConfig, BackwardScope, HeadGradBuf, InferWorkspace, NnError, OptimError, ParamGroup, ShardLoss, TrainWorkspace,
};

use crate::rollout::Rollout;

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
    /// `ppo.kl_prior_coef > 0` without a pretrained policy.
    #[error("ppo.kl_prior_coef > 0 pulls towards the pretrained policy: start with `train --init CHECKPOINT` (a resumed run keeps the prior its checkpoint carries, `ppo.prior`)")]
    NoPrior,
    /// The prior has another architecture than the model it pulls.
    #[error("the KL-to-prior policy must have the trained model's architecture (model config fingerprints differ)")]
    PriorArchitecture,
    /// `--resume` found no checkpoint.
    #[error("no checkpoint to resume from in {0}")]
    NoCheckpoint(PathBuf),
    /// The model configuration is invalid.
    #[error(transparent)]
    Config(#[from] shared::nn::ConfigError),
}

/// Means over one update's minibatches, and the critic and ratio diagnostics.
#[derive(Clone, Copy, Debug, Default)]
pub struct UpdateStats {
    /// Clipped surrogate loss.
    pub policy_loss: f64,
    /// Value loss (in the units of the returns, squared).
    pub value_loss: f64,
    /// Entropy of the chunk distribution.
    pub entropy: f64,
    /// KL(π_old ‖ π) estimate on the minibatches, against the log π the ratio uses.
    pub approx_kl: f64,
    /// Fraction of clipped ratios.
    pub clip_fraction: f64,
    /// 1 − Var(returns − V_old) / Var(returns).
    pub explained_variance: f64,
    /// Actor learning rate at the end of the update.
    pub actor_lr: f64,
    /// Critic learning rate at the end of the update.
    pub critic_lr: f64,
    /// Value loss over Var(returns): the critic's error in units of what it predicts (1 = no
    /// better than the mean return).
    pub value_loss_rel: f64,
    /// Mean |return| (GAE targets) of the batch.
    pub return_abs_mean: f64,
    /// Mean |V_old| of the batch.
    pub value_abs_mean: f64,
    /// Mean ratio on the first minibatch, before any weight moved: 1 when the ratio's
    /// denominator is the learner's own policy; otherwise it measures the policy lag.
    pub first_ratio_mean: f64,
    /// Largest |log r| on the first minibatch (same caveat).
    pub first_max_abs_log_ratio: f64,
    /// Closed-form chunk KL(π_before ‖ π_after) between the weights before and after this
    /// update, on a fixed probe of this batch (its first samples, teacher-forced on their stored
    /// actions): the policy change the update made, whatever the lag.
    pub update_kl: f64,
    /// Mean global gradient norm before clipping.
    pub grad_norm: f64,
    /// Bytes copied out of the rollout's payloads: the scalars GAE reads (6 per chunk sample)
    /// and every minibatch row's observation and actions (per epoch, plus the update-KL probe
    /// and, with `recompute_logp_old`, one more pass).
    pub rollout_bytes_copied: u64,
    /// Mean σ of the policy's Gaussians, over the update-KL probe's samples (up to 256 chunks,
    /// every step and action dimension), before the update: rsl_rl's `mean_noise_std`.
    pub policy_std_mean: f64,
    /// Mean chunk KL(π ‖ π_pretrained) on the minibatches (`ppo.kl_prior_coef > 0`; NaN
    /// otherwise).
    pub kl_prior: f64,
}

impl UpdateStats {
    /// The metrics CSV's column of each field, in the order [`set`](Self::set) knows them.
    pub const COLUMNS: [&'static str; 18] = [
        "loss/policy",
        "loss/value",
        "loss/entropy",
        "loss/approx_kl",
        "loss/clip_fraction",
        "loss/explained_variance",
        "lr/actor",
        "lr/critic",
        "loss/value_rel",
        "critic/return_abs_mean",
        "critic/value_abs_mean",
        "ratio/first_mean",
        "ratio/first_max_abs_log",
        "loss/update_kl",
        "loss/grad_norm",
        "data/learner_copied_bytes",
        "policy/std_mean",
        "loss/kl_prior",
    ];

    /// Every figure unknown (NaN: an empty cell in the CSV) and no bytes counted: the row of an
    /// update liftrl did not run (an external learner fills in what it reports with
    /// [`set`](Self::set)).
    pub fn not_measured() -> Self {
        let n = f64::NAN;
        Self {
            policy_loss: n,
            value_loss: n,
            entropy: n,
            approx_kl: n,
            clip_fraction: n,
            explained_variance: n,
            actor_lr: n,
            critic_lr: n,
            value_loss_rel: n,
            return_abs_mean: n,
            value_abs_mean: n,
            first_ratio_mean: n,
            first_max_abs_log_ratio: n,
            update_kl: n,
            grad_norm: n,
            rollout_bytes_copied: 0,
            policy_std_mean: n,
            kl_prior: n,
        }
    }

    /// Sets the field of CSV column `column` (one of [`COLUMNS`](Self::COLUMNS)); `false` if
    /// there is no such column.
    pub fn set(&mut self, column: &str, v: f64) -> bool {
        let field = match column {
            "loss/policy" => &mut self.policy_loss,
            "loss/value" => &mut self.value_loss,
            "loss/entropy" => &mut self.entropy,
            "loss/approx_kl" => &mut self.approx_kl,
            "loss/clip_fraction" => &mut self.clip_fraction,
            "loss/explained_variance" => &mut self.explained_variance,
            "lr/actor" => &mut self.actor_lr,
            "lr/critic" => &mut self.critic_lr,
            "loss/value_rel" => &mut self.value_loss_rel,
            "critic/return_abs_mean" => &mut self.return_abs_mean,
            "critic/value_abs_mean" => &mut self.value_abs_mean,
            "ratio/first_mean" => &mut self.first_ratio_mean,
            "ratio/first_max_abs_log" => &mut self.first_max_abs_log_ratio,
            "loss/update_kl" => &mut self.update_kl,
            "loss/grad_norm" => &mut self.grad_norm,
            "policy/std_mean" => &mut self.policy_std_mean,
            "loss/kl_prior" => &mut self.kl_prior,
            "data/learner_copied_bytes" => {
                self.rollout_bytes_copied = v.max(0.0) as u64;
                return true;
            }
            _ => return false,
        };
        *field = v;
        true
    }
}

/// One PPO minibatch as plain slices; B samples, k = the model's chunk length.
#[derive(Clone, Copy, Debug)]
pub struct Minibatch<'a> {
    /// `[B, 36]` raw observations.
    pub obs: &'a [f32],
    /// `[B, k, 8]` the stored action chunks.
    pub actions: &'a [f32],
    /// `[B]` log π_old of each chunk (the ratio's denominator).
    pub logp_old: &'a [f32],
    /// `[B]` V_old (the value clip's centre).
    pub v_old: &'a [f32],
    /// `[B]` advantages (normalised over the batch).
    pub advantages: &'a [f32],
    /// `[B]` value targets.
    pub returns: &'a [f32],
    /// `[B, k, 8]` μ of the pretrained policy on the stored chunks (empty: no KL-to-prior).
    pub prior_mu: &'a [f32],
    /// `[B, k, 8]` its log σ (empty with `prior_mu`).
    pub prior_log_std: &'a [f32],
}

/// What one minibatch step measured.
#[derive(Clone, Copy, Debug, Default)]
pub struct MinibatchStats {
    /// Surrogate, ratio and KL statistics.
    pub ppo: shared::nn::loss::PpoStats,
    /// Largest |log r|.
    pub max_abs_log_ratio: f32,
    /// Value loss.
    pub value_loss: f32,
    /// Mean chunk entropy.
    pub entropy: f32,
    /// Gradient norm before clipping.
    pub grad_norm: f32,
    /// Mean chunk KL(π ‖ π_pretrained) (0 without a prior).
    pub kl_prior: f32,
}

/// The minibatch rows gathered from a rollout (capacity rows each).
struct MinibatchBuf {
    obs: Vec<f32>,
    act: Vec<f32>,
    logp_old: Vec<f32>,
    v_old: Vec<f32>,
    adv: Vec<f32>,
    ret: Vec<f32>,
    /// The prior's μ and log σ of each row (empty without a prior).
    prior_mu: Vec<f32>,
    prior_log_std: Vec<f32>,
    /// k · 8 floats per action chunk.
    ka: usize,
}

impl MinibatchBuf {
    /// Rows `0..b`.
    fn view(&self, b: usize) -> Minibatch<'_> {
        Minibatch {
            obs: &self.obs[..b * OBS_DIM],
            actions: &self.act[..b * self.ka],
            logp_old: &self.logp_old[..b],
            v_old: &self.v_old[..b],
            advantages: &self.adv[..b],
            returns: &self.ret[..b],
            prior_mu: &self.prior_mu[..self.prior_mu.len().min(b * self.ka)],
            prior_log_std: &self.prior_log_std[..self.prior_log_std.len().min(b * self.ka)],
        }
    }
}

/// The frozen pretrained policy of the KL-to-prior term, and its teacher-forced μ and log σ
/// on every sample of the current update (evaluated once per sample, at the update's start, on
/// the learner's own training workspace: the prior has the model's architecture).
struct Prior {
    model: ActorCritic,
    mu: Vec<f32>,
    log_std: Vec<f32>,
}

const EXTRA_PRIOR: &str = "ppo.prior";
const EXTRA_PRIOR_NORM: &str = "ppo.prior_obs_norm";

/// The trainable part: model, optimiser and the buffers of one minibatch step.
struct Net {
    model: ActorCritic,
    opt: AdamW,
    ws: TrainWorkspace,
    grads: Vec<f32>,
    hg: HeadGradBuf,
    logp: Vec<f32>,
    d_logp: Vec<f32>,
    /// How far back the backward goes (`ppo.trainable`).
    scope: BackwardScope,
}

impl Net {
    /// Forward, the three losses, backward, AdamW (gradient-norm clipped).
    fn step(&mut self, c: &PpoConfig, mb: &Minibatch<'_>, iteration: u64) -> Result<MinibatchStats, PpoError> {
        let b = mb.logp_old.len();
        let ka = self.model.config().chunk_len * shared::layout::ACT_DIM;
        for (what, want, got) in [
            ("obs", b * OBS_DIM, mb.obs.len()),
            ("actions", b * ka, mb.actions.len()),
            ("v_old", b, mb.v_old.len()),
            ("advantages", b, mb.advantages.len()),
            ("returns", b, mb.returns.len()),
            ("minibatch rows (at most the capacity)", b.min(self.logp.len()), b),
        ] {
            if want != got {
                return Err(NnError::Shape { what, expected: want, found: got }.into());
            }
        }
        let per_step = 1.0 / self.model.config().chunk_len as f32;
        let mu_len = b * ka;
        let kl_prior_on = c.kl_prior_coef > 0.0 && !mb.prior_mu.is_empty();
        if kl_prior_on {
            for (what, found) in [("prior_mu", mb.prior_mu.len()), ("prior_log_std", mb.prior_log_std.len())] {
                if found != mu_len {
                    return Err(NnError::Shape { what, expected: mu_len, found }.into());
                }
            }
        }
        // The loss of each micro-shard's samples, as a mean over the minibatch (`b`): the
        // clipped surrogate, the entropy bonus (per control step: advantages are normalised, so
        // a bonus on the chunk's entropy would weigh k times more against the surrogate than
        // rsl_rl's coefficient means), the KL to the prior, the (clipped) value loss.
        let loss = |s: ShardLoss<'_>| {
            let (r, n) = (s.rows.clone(), s.rows.len());
            let (ra, acts) = (r.start * ka..r.end * ka, &mb.actions[r.start * ka..r.end * ka]);
            let (logp, d_logp) = s.scratch.split_at_mut(n);
            gaussian_log_prob(s.heads.mu, s.heads.log_std, acts, logp);
            d_logp.fill(0.0);
            ppo_clip_loss(logp, &mb.logp_old[r.clone()], &mb.advantages[r.clone()], c.clip, 1.0, b, d_logp);
            gaussian_log_prob_backward(s.heads.mu, s.heads.log_std, acts, d_logp, s.d_mu, s.d_log_std);
            gaussian_entropy(s.heads.log_std, b, -c.entropy_coef * per_step, s.d_log_std);
            if kl_prior_on {
                let (pm, pl) = (&mb.prior_mu[ra.clone()], &mb.prior_log_std[ra]);
                kl_to_prior(s.heads.mu, s.heads.log_std, pm, pl, b, c.kl_prior_coef, s.d_mu, s.d_log_std);
            }
            let clipped = c.clipped_value_loss.then(|| (&mb.v_old[r.clone()], c.clip));
            value_loss(s.heads.value, &mb.returns[r], clipped, c.value_coef, b, s.d_value);
        };
        self.grads.fill(0.0);
        let heads = self.model.train_step(&mut self.ws, mb.obs, mb.actions, &mut self.grads, self.scope, &loss)?;
        // The minibatch's statistics, from its heads as a whole (the gradients these calls add
        // go to scratch; the ones the step used were the shards').
        self.hg.zero();
        let (logp, d_logp, hg) = (&mut self.logp[..b], &mut self.d_logp[..b], &mut self.hg);
        gaussian_log_prob(heads.mu, heads.log_std, mb.actions, logp);
        let ppo = ppo_clip_loss(logp, mb.logp_old, mb.advantages, c.clip, 1.0, b, d_logp);
        let max_abs_log_ratio = logp.iter().zip(mb.logp_old).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        let entropy = gaussian_entropy(heads.log_std, b, 0.0, &mut hg.log_std[..mu_len]);
        let kl_prior = if kl_prior_on {
            let (dm, ds) = (&mut hg.mu[..mu_len], &mut hg.log_std[..mu_len]);
            kl_to_prior(heads.mu, heads.log_std, mb.prior_mu, mb.prior_log_std, b, 0.0, dm, ds)
        } else {
            0.0
        };
        let clipped = c.clipped_value_loss.then_some((mb.v_old, c.clip));
        let value_loss = value_loss(heads.value, mb.returns, clipped, 0.0, b, &mut hg.value[..b]);
        let st = self.opt.step(self.model.params_mut(), &mut self.grads).map_err(|source| PpoError::Optim { iteration, source })?;
        Ok(MinibatchStats { ppo, max_abs_log_ratio, value_loss, entropy, grad_norm: st.grad_norm, kl_prior })
    }
}

/// PPO: model, optimiser, the iteration counter and every buffer, sized once.
pub struct Ppo {
    cfg: PpoConfig,
    net: Net,
    rng: rand_pcg::Pcg64,
    iteration: u64,
    env_steps: u64,
    /// Milliseconds of training wall-clock so far, over every launch of the run.
    wall_ms: u64,
    /// Written into every checkpoint (`TrainState::provenance`).
    provenance: Option<String>,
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
    /// log π_old of every sample: the behaviour policy's, or the learner's own at the start
    /// of the update (`ppo.recompute_logp_old`).
    logp_old: Vec<f32>,
    order: Vec<u32>,
    vws: InferWorkspace,
    mb: MinibatchBuf,
    // The update-KL probe: μ and log σ before the update, `[P, k, 8]`.
    probe_mu: Vec<f32>,
    probe_log_std: Vec<f32>,
    /// Bytes copied out of the rollout in this update (see `UpdateStats::rollout_bytes_copied`).
    copied_bytes: u64,
    /// The pretrained policy of the KL-to-prior term (`ppo.kl_prior_coef > 0`).
    prior: Option<Box<Prior>>,
}

/// The iteration counter a resume picks its checkpoint by (`RunDir::latest_checkpoint`).
const COUNTER_ITERATION: &str = shared::rundir::ITERATION_COUNTER;
const COUNTER_ENV_STEPS: &str = "ppo.env_steps";
const COUNTER_WALL_MS: &str = "ppo.wall_ms";

/// The progress counters an online learner's checkpoint carries (PPO's, or an external
/// learner's: `train --resume` continues from either).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    /// Updates done (= the version of the weights).
    pub iteration: u64,
    /// Env steps trained on.
    pub env_steps: u64,
    /// Milliseconds of training.
    pub wall_ms: u64,
}

impl Counters {
    /// The counters of a checkpoint's training state (zeros where absent).
    pub fn read(train: Option<&TrainState>) -> Self {
        let get = |k: &str| train.and_then(|t| t.counters.get(k).copied()).unwrap_or(0);
        Self { iteration: get(COUNTER_ITERATION), env_steps: get(COUNTER_ENV_STEPS), wall_ms: get(COUNTER_WALL_MS) }
    }

    /// Writes them into a training state to save.
    pub fn write(&self, train: &mut TrainState) {
        train.counters.insert(COUNTER_ITERATION.into(), self.iteration);
        train.counters.insert(COUNTER_ENV_STEPS.into(), self.env_steps);
        train.counters.insert(COUNTER_WALL_MS.into(), self.wall_ms);
    }
}
const EXTRA_KL_SCALE: &str = "ppo.kl_scale";
/// Samples of the update-KL probe.
const PROBE: usize = 256;

impl Ppo {
    /// A fresh model and optimiser for `cfg`.
    pub fn new(cfg: &RunConfig) -> Result<Self, PpoError> {
        if cfg.ppo.kl_prior_coef > 0.0 {
            return Err(PpoError::NoPrior);
        }
        let model = ActorCritic::new(cfg.model.clone(), cfg.run.seed)?;
        Ok(Self::with_model(cfg, model, None, None))
    }

    /// PPO on `model` (as it is: no re-initialisation, no conversion), with `prior` (of the
    /// same architecture) as the KL-to-prior policy (required when `ppo.kl_prior_coef > 0`):
    /// benchmarks and tests.
    pub fn from_models(cfg: &RunConfig, model: ActorCritic, prior: Option<ActorCritic>) -> Result<Self, PpoError> {
        if cfg.ppo.kl_prior_coef > 0.0 && prior.is_none() {
            return Err(PpoError::NoPrior);
        }
        if prior.as_ref().is_some_and(|p| p.fingerprint() != model.fingerprint()) {
            return Err(PpoError::PriorArchitecture);
        }
        Ok(Self::with_model(cfg, model, None, prior.filter(|_| cfg.ppo.kl_prior_coef > 0.0)))
    }

    /// Continues from a checkpoint written by [`save`](Self::save): model, optimiser moments,
    /// iteration and env-step counters, RNG, adaptive-KL state.
    pub fn resume(cfg: &RunConfig, path: &Path) -> Result<Self, PpoError> {
        let ck = checkpoint::load(path, Some(&cfg.model))?;
        let prior = match (
            cfg.ppo.kl_prior_coef > 0.0,
            ck.train.as_ref().and_then(|t| t.extra.get(EXTRA_PRIOR).zip(t.extra.get(EXTRA_PRIOR_NORM))),
        ) {
            (false, _) => None,
            (true, None) => return Err(PpoError::NoPrior),
            (true, Some((params, norm))) => {
                let mut m = ck.model.clone();
                if params.len() != m.num_params() || norm.len() != 2 * OBS_DIM + 1 {
                    return Err(PpoError::PriorArchitecture);
                }
                m.params_mut().copy_from_slice(params);
                m.obs_norm_mut().set_stats(&norm[..OBS_DIM], &norm[OBS_DIM..2 * OBS_DIM], norm[2 * OBS_DIM] as f64);
                Some(m)
            }
        };
        Ok(Self::with_model(cfg, ck.model, ck.train, prior))
    }

    /// Starts from a pretrained checkpoint (BC or ArCHer): its weights and normaliser, a fresh
    /// optimiser and counters. A BC checkpoint's value head never learned, so it is
    /// re-initialised (seed 1's protocol). An ArCHer critic saved for another reward scale
    /// (`pretrain.reward_scale`) is converted to this run's `env.reward.scale`, exactly (its
    /// last layer is scaled). With `ppo.keep_pretrained_obs_norm` the normaliser keeps the
    /// statistics the policy was pretrained with. With `ppo.init_std_scale` its σ is scaled
    /// (the run's model config has the shifted bounds, [`ModelConfig::with_std_scale`]).
    ///
    /// [`ModelConfig::with_std_scale`]: shared::nn::ModelConfig::with_std_scale
    pub fn from_pretrained(cfg: &RunConfig, path: &Path) -> Result<Self, PpoError> {
        let ck = checkpoint::load_std_scaled(path, Some(&cfg.model), cfg.ppo.init_std_scale)?;
        let mut model = ck.model;
        let trained_critic = ck.train.as_ref().and_then(|t| t.counters.get("pretrain.critic").copied()).unwrap_or(0);
        if trained_critic == 0 {
            model.reinit(ParamGroup::Value, cfg.run.seed ^ 0x5eed);
        } else {
            let saved = ck.train.as_ref().and_then(|t| t.extra.get(crate::archer::EXTRA_REWARD_SCALE)).and_then(|v| v.first().copied());
            // Checkpoints from before the scale was recorded were all made at scale 1.
            let saved = saved.unwrap_or(1.0);
            if saved != cfg.env.reward.scale {
                eprintln!(
                    "learner: the pretrained critic is in units of reward scale {saved}; converted to this run's {}",
                    cfg.env.reward.scale
                );
                crate::archer::scale_critic_heads(&mut model, cfg.env.reward.scale / saved);
            }
        }
        if cfg.ppo.keep_pretrained_obs_norm {
            // Saved with the model (`liftrl.obs_norm.frozen`), so resumes keep it too.
            model.obs_norm_mut().set_frozen(true);
        }
        // The prior is the policy PPO starts from (σ scaled as the run's).
        let prior = (cfg.ppo.kl_prior_coef > 0.0).then(|| model.clone());
        Ok(Self::with_model(cfg, model, None, prior))
    }

    fn with_model(cfg: &RunConfig, model: ActorCritic, train: Option<TrainState>, prior: Option<ActorCritic>) -> Self {
        let envs = cfg.pipeline.envs_per_worker;
        let k = cfg.model.chunk_len;
        let n = cfg.pipeline.workers * cfg.segment_len() * envs;
        let mb = n.div_ceil(cfg.ppo.minibatches);
        let ka = k * shared::layout::ACT_DIM;
        let opt_cfg = AdamWConfig { lr: cfg.ppo.actor_lr, max_grad_norm: Some(cfg.ppo.max_grad_norm), ..Default::default() };
        let mut opt = AdamW::new(model.layout(), opt_cfg);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(cfg.run.seed ^ 0x9e37_79b9);
        let Counters { iteration, env_steps, wall_ms } = Counters::read(train.as_ref());
        let mut kl_scale = 1.0;
        if let Some(t) = train {
            if let Some(o) = t.optimizer {
                opt = o;
            }
            if let Some(r) = t.rng {
                rng = r;
            }
            kl_scale = t.extra.get(EXTRA_KL_SCALE).and_then(|v| v.first().copied()).unwrap_or(1.0);
        }
        opt.set_max_grad_norm(Some(cfg.ppo.max_grad_norm));
        let threads = cfg.pipeline.learner_threads;
        let cap = mb.max(PROBE.min(n));
        let net = Net {
            ws: TrainWorkspace::with_threads(&model, cap, threads),
            grads: vec![0.0; model.num_params()],
            hg: HeadGradBuf::new(model.config(), cap),
            logp: vec![0.0; cap],
            d_logp: vec![0.0; cap],
            scope: BackwardScope::of(cfg.ppo.trainable, cfg.model.dec_layers),
            opt,
            model,
        };
        let prior_len = if prior.is_some() { cap * ka } else { 0 };
        let prior = prior.map(|m| Box::new(Prior { mu: vec![0.0; n * ka], log_std: vec![0.0; n * ka], model: m }));
        let probe = PROBE.min(n);
        Self {
            cfg: cfg.ppo.clone(),
            vws: InferWorkspace::with_threads(&net.model, envs, threads),
            net,
            rng,
            iteration,
            env_steps,
            wall_ms,
            provenance: None,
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
            logp_old: vec![0.0; n],
            order: Vec::with_capacity(n),
            mb: MinibatchBuf {
                obs: vec![0.0; cap * OBS_DIM],
                act: vec![0.0; cap * ka],
                logp_old: vec![0.0; cap],
                v_old: vec![0.0; cap],
                adv: vec![0.0; cap],
                ret: vec![0.0; cap],
                prior_mu: vec![0.0; prior_len],
                prior_log_std: vec![0.0; prior_len],
                ka,
            },
            probe_mu: vec![0.0; probe * ka],
            probe_log_std: vec![0.0; probe * ka],
            copied_bytes: 0,
            prior,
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

    /// What checkpoints record about where they were made (JSON).
    pub fn set_provenance(&mut self, provenance: Option<String>) {
        self.provenance = provenance;
    }

    /// Seconds of training wall-clock so far, over every launch (saved in checkpoints, so a
    /// resumed run's time axis goes on from its checkpoint).
    pub fn wall_s(&self) -> f64 {
        self.wall_ms as f64 * 1e-3
    }

    /// Sets the wall-clock counter (the runner keeps the time).
    pub fn set_wall_s(&mut self, s: f64) {
        self.wall_ms = (s.max(0.0) * 1e3) as u64;
    }

    /// The model.
    pub fn model(&self) -> &ActorCritic {
        &self.net.model
    }

    /// The optimiser (its per-group rates and freeze mask are what the update applies).
    pub fn optimizer(&self) -> &AdamW {
        &self.net.opt
    }

    /// Floats of the flat weights (parameters + normaliser).
    pub fn flat_len(&self) -> usize {
        self.net.model.flat_len()
    }

    /// Architecture fingerprint of the weights.
    pub fn fingerprint(&self) -> u64 {
        self.net.model.fingerprint()
    }

    /// Writes the flat weights for publication.
    pub fn export_flat(&self, dst: &mut [f32]) {
        self.net.model.write_flat(dst).expect("buffer sized by flat_len");
    }

    /// Counts an iteration without changing the weights (consume-only learner).
    pub fn advance_without_update(&mut self) {
        self.iteration += 1;
    }

    /// Saves model, optimiser, counters and RNG atomically.
    pub fn save(&self, path: &Path) -> Result<(), PpoError> {
        let mut train = TrainState {
            optimizer: Some(self.net.opt.clone()),
            rng: Some(self.rng.clone()),
            provenance: self.provenance.clone(),
            ..Default::default()
        };
        Counters { iteration: self.iteration, env_steps: self.env_steps, wall_ms: self.wall_ms }.write(&mut train);
        train.extra.insert(EXTRA_KL_SCALE.into(), vec![self.kl_scale]);
        if let Some(p) = &self.prior {
            train.extra.insert(EXTRA_PRIOR.into(), p.model.params().to_vec());
            let norm = p.model.obs_norm();
            let mut v = norm.mean().to_vec();
            v.extend_from_slice(norm.var());
            v.push(norm.count() as f32);
            train.extra.insert(EXTRA_PRIOR_NORM.into(), v);
        }
        checkpoint::save(path, &self.net.model, Some(&train))?;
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
        let (opt, scope) = (&mut self.net.opt, self.net.scope);
        if actor_trains {
            opt.unfreeze_all();
            if scope != BackwardScope::FULL {
                opt.set_frozen(|e| !scope.trains(&e.name));
            }
        } else {
            opt.freeze_all_except(&[ParamGroup::Value]);
        }
        opt.set_lr(ParamGroup::Policy, c.actor_lr * ramp * self.kl_scale);
        let critic_scale = if c.kl_scales_critic { self.kl_scale } else { 1.0 };
        opt.set_lr(ParamGroup::Value, c.critic_lr * critic_scale);
        opt.set_lr(ParamGroup::Q, c.critic_lr * critic_scale);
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

    /// Copies the scalar fields of the rollout into (S, T, E) arrays, checks them, and
    /// computes advantages and returns.
    fn compute_returns<R: Rollout + ?Sized>(&mut self, data: &R) -> Result<usize, PpoError> {
        let e_n = self.envs;
        let t_len = data.chunk_steps();
        let mut n = 0;
        for s in 0..data.segments() {
            for t in 0..t_len {
                let next = self.step_layout.view(data.step(s, t + 1));
                let act = self.action_layout.view(data.action(s, t));
                let base = n + t * e_n;
                for e in 0..e_n {
                    let i = base + e;
                    self.reward[i] = next.reward[e];
                    self.steps[i] = next.steps[e];
                    self.terminated[i] = next.terminated[e];
                    self.truncated[i] = next.truncated[e];
                    self.values[i] = act.value[e];
                    self.logp_old[i] = act.logp[e];
                    for (field, v) in [("reward", next.reward[e]), ("value", act.value[e]), ("log-prob", act.logp[e])] {
                        if !v.is_finite() {
                            let (worker, segment) = data.origin(s);
                            return Err(PpoError::NonFinite { iteration: self.iteration, field, worker, segment, step: t, env: e });
                        }
                    }
                }
            }
            self.copied_bytes += (t_len * e_n * 6 * 4) as u64;
            let last = self.step_layout.view(data.step(s, t_len));
            let lv = &mut self.last_values[s * e_n..(s + 1) * e_n];
            self.net.model.value(&mut self.vws, last.obs, lv)?;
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

    /// Copies sample `i` (in (S, T, E) order) of the rollout into minibatch row `j`.
    fn gather<R: Rollout + ?Sized>(&mut self, data: &R, i: usize, j: usize) {
        let (t_len, e_n) = (data.chunk_steps(), self.envs);
        let ka = self.action_layout.chunk_len * shared::layout::ACT_DIM;
        let (s, rem) = (i / (t_len * e_n), i % (t_len * e_n));
        let (t, e) = (rem / e_n, rem % e_n);
        let obs = self.step_layout.view(data.step(s, t)).obs;
        let mb = &mut self.mb;
        mb.obs[j * OBS_DIM..(j + 1) * OBS_DIM].copy_from_slice(&obs[e * OBS_DIM..(e + 1) * OBS_DIM]);
        let act = self.action_layout.view(data.action(s, t));
        mb.act[j * ka..(j + 1) * ka].copy_from_slice(&act.actions[e * ka..(e + 1) * ka]);
        self.copied_bytes += (4 * (OBS_DIM + ka)) as u64;
        mb.logp_old[j] = self.logp_old[i];
        mb.v_old[j] = self.values[i];
        mb.adv[j] = self.advantages[i];
        mb.ret[j] = self.returns[i];
        if let Some(p) = &self.prior {
            mb.prior_mu[j * ka..(j + 1) * ka].copy_from_slice(&p.mu[i * ka..(i + 1) * ka]);
            mb.prior_log_std[j * ka..(j + 1) * ka].copy_from_slice(&p.log_std[i * ka..(i + 1) * ka]);
        }
    }

    /// With a prior: its teacher-forced μ and log σ on every sample of this update, once.
    fn evaluate_prior<R: Rollout + ?Sized>(&mut self, data: &R, n: usize) -> Result<(), PpoError> {
        if self.prior.is_none() {
            return Ok(());
        }
        let (cap, ka) = (self.mb.logp_old.len(), self.mb.ka);
        for lo in (0..n).step_by(cap) {
            let b = cap.min(n - lo);
            self.gather_rows(data, lo, b);
            let m = self.mb.view(b);
            let p = self.prior.as_mut().expect("checked above");
            let h = p.model.forward_heads(&mut self.net.ws, m.obs, m.actions, false)?;
            p.mu[lo * ka..(lo + b) * ka].copy_from_slice(h.mu);
            p.log_std[lo * ka..(lo + b) * ka].copy_from_slice(h.log_std);
        }
        Ok(())
    }

    /// Copies the contiguous samples `lo..lo + b` (in (S, T, E) order) into minibatch rows `0..b`.
    fn gather_rows<R: Rollout + ?Sized>(&mut self, data: &R, lo: usize, b: usize) {
        for j in 0..b {
            self.gather(data, lo + j, j);
        }
    }

    /// With `ppo.recompute_logp_old`: log π_old of every sample under the weights as they are
    /// before this update (the "proximal" policy of decoupled PPO), so the ratio, the clip and
    /// the KL rule measure this update's change alone, not the policy lag.
    fn recompute_logp_old<R: Rollout + ?Sized>(&mut self, data: &R, n: usize) -> Result<(), PpoError> {
        let cap = self.mb.logp_old.len();
        for lo in (0..n).step_by(cap) {
            let b = cap.min(n - lo);
            self.gather_rows(data, lo, b);
            let m = self.mb.view(b);
            let h = self.net.model.forward_heads(&mut self.net.ws, m.obs, m.actions, false)?;
            gaussian_log_prob(h.mu, h.log_std, m.actions, &mut self.logp_old[lo..lo + b]);
        }
        Ok(())
    }

    /// Teacher-forced μ, log σ of the probe (the batch's first samples) into `mu`, `log_std`.
    fn probe<R: Rollout + ?Sized>(&mut self, data: &R, n: usize) -> Result<usize, PpoError> {
        let p = PROBE.min(n);
        self.gather_rows(data, 0, p);
        let ka = self.mb.ka;
        let m = self.mb.view(p);
        let h = self.net.model.forward_heads(&mut self.net.ws, m.obs, m.actions, false)?;
        self.probe_mu[..p * ka].copy_from_slice(h.mu);
        self.probe_log_std[..p * ka].copy_from_slice(h.log_std);
        Ok(p)
    }

    /// Chunk KL(before ‖ now) on the probe, closed form per Gaussian dimension.
    fn probe_kl<R: Rollout + ?Sized>(&mut self, data: &R, p: usize) -> Result<f64, PpoError> {
        let ka = self.mb.ka;
        self.gather_rows(data, 0, p);
        let m = self.mb.view(p);
        let h = self.net.model.forward_heads(&mut self.net.ws, m.obs, m.actions, false)?;
        let kl = gaussian_kl(&self.probe_mu[..p * ka], &self.probe_log_std[..p * ka], h.mu, h.log_std);
        Ok(kl / p.max(1) as f64)
    }

    /// One minibatch step on plain slices (what [`update`](Self::update) runs
    /// `epochs × minibatches` times): teacher-forced pass, clipped surrogate + (clipped)
    /// value loss − entropy bonus, backward, AdamW with gradient-norm clipping, at the rates
    /// in force. `liftrl bench policy` times this.
    pub fn train_minibatch(&mut self, mb: &Minibatch<'_>) -> Result<MinibatchStats, PpoError> {
        self.net.step(&self.cfg, mb, self.iteration)
    }

    /// One PPO update on `data`; calls `between_minibatches` after every minibatch (the
    /// runner keeps receiving there).
    pub fn update<R: Rollout + ?Sized>(&mut self, data: &R, between_minibatches: &mut dyn FnMut()) -> Result<UpdateStats, PpoError> {
        self.copied_bytes = 0;
        let n = self.compute_returns(data)?;
        let (ret, val) = (&self.returns[..n], &self.values[..n]);
        let explained_variance = explained_variance(ret, val);
        let nf = n.max(1) as f64;
        let ret_mean = ret.iter().map(|&r| r as f64).sum::<f64>() / nf;
        let ret_var = ret.iter().map(|&r| (r as f64 - ret_mean).powi(2)).sum::<f64>() / nf;
        let mut st = UpdateStats {
            explained_variance,
            return_abs_mean: ret.iter().map(|r| r.abs() as f64).sum::<f64>() / nf,
            value_abs_mean: val.iter().map(|v| v.abs() as f64).sum::<f64>() / nf,
            ..Default::default()
        };
        if self.cfg.recompute_logp_old {
            self.recompute_logp_old(data, n)?;
        }
        self.evaluate_prior(data, n)?;
        let p = self.probe(data, n)?;
        let probed = &self.probe_log_std[..p * self.mb.ka];
        st.policy_std_mean = probed.iter().map(|&l| f64::from(l).exp()).sum::<f64>() / probed.len().max(1) as f64;
        let actor_trains = self.set_rates();
        let mb = n.div_ceil(self.cfg.minibatches);
        let mut count = 0usize;
        for _epoch in 0..self.cfg.epochs {
            self.order.clear();
            self.order.extend(0..n as u32);
            self.order.shuffle(&mut self.rng);
            for chunk_start in (0..n).step_by(mb.max(1)) {
                let b = mb.min(n - chunk_start);
                for j in 0..b {
                    let i = self.order[chunk_start + j] as usize;
                    self.gather(data, i, j);
                }
                let m = self.net.step(&self.cfg, &self.mb.view(b), self.iteration)?;
                if count == 0 {
                    st.first_ratio_mean = m.ppo.ratio_mean as f64;
                    st.first_max_abs_log_ratio = m.max_abs_log_ratio as f64;
                }
                if actor_trains {
                    self.adapt(m.ppo.approx_kl);
                    self.set_rates();
                }
                st.policy_loss += m.ppo.loss as f64;
                st.value_loss += m.value_loss as f64;
                st.entropy += m.entropy as f64;
                st.approx_kl += m.ppo.approx_kl as f64;
                st.clip_fraction += m.ppo.clip_frac as f64;
                st.grad_norm += m.grad_norm as f64;
                st.kl_prior += m.kl_prior as f64;
                count += 1;
                between_minibatches();
            }
        }
        let c = count.max(1) as f64;
        for x in [
            &mut st.policy_loss,
            &mut st.value_loss,
            &mut st.entropy,
            &mut st.approx_kl,
            &mut st.clip_fraction,
            &mut st.grad_norm,
            &mut st.kl_prior,
        ] {
            *x /= c;
        }
        if self.prior.is_none() {
            st.kl_prior = f64::NAN;
        }
        st.value_loss_rel = if ret_var > 0.0 { st.value_loss / ret_var } else { f64::NAN };
        st.update_kl = self.probe_kl(data, p)?;
        st.rollout_bytes_copied = self.copied_bytes;
        st.actor_lr = self.net.opt.lr(ParamGroup::Policy) as f64;
        st.critic_lr = self.net.opt.lr(ParamGroup::Value) as f64;
        // The normaliser learns from this iteration's observations, after the update — but
        // not while the actor is frozen (it feeds the policy, whose outputs must not move), nor
        // when it is frozen itself (a pretrained policy's statistics).
        if actor_trains {
            for s in 0..data.segments() {
                for t in 0..data.chunk_steps() {
                    self.net.model.obs_norm_mut().update(self.step_layout.view(data.step(s, t)).obs);
                }
            }
        }
        self.iteration += 1;
        Ok(st)
    }
}

/// `Σ KL(N(μ₀, σ₀) ‖ N(μ₁, σ₁))` over all dimensions:
/// `log σ₁ − log σ₀ + (σ₀² + (μ₀ − μ₁)²) / (2σ₁²) − ½`.
pub fn gaussian_kl(mu0: &[f32], log_std0: &[f32], mu1: &[f32], log_std1: &[f32]) -> f64 {
    let mut kl = 0.0f64;
    for i in 0..mu0.len() {
        let (l0, l1) = (log_std0[i] as f64, log_std1[i] as f64);
        let d = (mu0[i] - mu1[i]) as f64;
        kl += l1 - l0 + ((2.0 * l0).exp() + d * d) / (2.0 * (2.0 * l1).exp()) - 0.5;
    }
    kl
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
