//! Behaviour cloning on demonstration chunks (seed 1's offline baseline, DESIGN §6): the
//! algorithm, with its model, optimiser and buffers.
//!
//! [`Bc::update`] takes one minibatch of chunk-level samples ([`ChunkBatch`]: s and the k
//! demonstrated actions A = a₁…a_k) and makes one AdamW step on one of two losses:
//!
//! - **MSE** (seed 1, the default): `mean over B·k·8 of (μ_i(s, a_{<i}) − a_i)²`, the
//!   teacher-forced means against the demonstration. log σ gets no gradient and stays where it
//!   was (the initial σ = 1 of a fresh model), so *sampling* from an MSE-cloned policy adds that
//!   noise; evaluate it with the mean action too.
//! - **NLL** (seed 2): `−mean over B of log π(A | s)` (the chunk's summed Gaussian log-density),
//!   which trains μ and σ.
//!
//! Only the policy path learns (the V and Q heads are frozen: BC has no critic, and
//! `train --init` re-initialises the V head of a BC checkpoint). Gradients are clipped to a
//! global norm. The observation normaliser is the caller's to set before training (the
//! `pretrain` runner fits it to the dataset once) and is not changed here.

use std::path::Path;

use shared::dataset::ChunkBatch;
use shared::nn::checkpoint::{self, CheckpointError, TrainState};
use shared::nn::loss::{gaussian_log_prob, gaussian_log_prob_backward, mse};
use shared::nn::{ActorCritic, AdamW, AdamWConfig, HeadGradBuf, HeadGrads, NnError, OptimError, ParamGroup, TrainWorkspace};

/// Checkpoint counter: pretraining gradient steps.
pub const COUNTER_STEPS: &str = "pretrain.steps";
/// Checkpoint counter set to 1 by BC (the V head never learned).
pub const COUNTER_BC: &str = "pretrain.bc";

/// Which loss BC minimises.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BcLoss {
    /// Mean squared error of the predicted means (seed 1).
    Mse,
    /// Negative log-likelihood of the demonstrated chunk (trains σ too).
    Nll,
}

/// BC hyper-parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct BcConfig {
    /// Learning rate of the policy path (default: `6e-5`, seed 1's offline rate).
    pub lr: f32,
    /// The loss (default: [`BcLoss::Mse`]).
    pub loss: BcLoss,
    /// Global gradient-norm clip (default: `1.0`).
    pub max_grad_norm: f32,
}

impl Default for BcConfig {
    fn default() -> Self {
        Self { lr: 6e-5, loss: BcLoss::Mse, max_grad_norm: 1.0 }
    }
}

/// What one update did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BcStats {
    /// The minimised loss (MSE or NLL).
    pub loss: f64,
    /// MSE of the means against the demonstration (reported for both losses).
    pub mse: f64,
    /// Mean log σ of the predicted actions.
    pub log_std: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
}

/// Why an update or a checkpoint failed.
#[derive(Debug, thiserror::Error)]
pub enum BcError {
    /// Writing the checkpoint.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// Inconsistent buffers (a bug) or a batch for another chunk length.
    #[error(transparent)]
    Nn(#[from] NnError),
    /// The optimiser refused the step (non-finite gradient).
    #[error("bc step {step}: {source}")]
    Optim {
        /// Gradient step.
        step: u64,
        /// The optimiser's error.
        source: OptimError,
    },
    /// The batch does not fit the model.
    #[error("bc: a batch of chunk length {batch} for a model with chunk length {model}")]
    ChunkLen {
        /// The batch's.
        batch: usize,
        /// The model's.
        model: usize,
    },
}

/// BC: model, optimiser, step counter and every buffer, sized once for batches up to `batch`.
pub struct Bc {
    cfg: BcConfig,
    model: ActorCritic,
    opt: AdamW,
    ws: TrainWorkspace,
    hg: HeadGradBuf,
    grads: Vec<f32>,
    logp: Vec<f32>,
    d_logp: Vec<f32>,
    steps: u64,
}

impl Bc {
    /// BC on `model` (fresh, with its normaliser already fitted) for minibatches of up to
    /// `batch` samples, the passes split over `threads` threads of the current rayon pool.
    pub fn new(model: ActorCritic, cfg: BcConfig, batch: usize, threads: usize) -> Self {
        let opt_cfg = AdamWConfig { lr: cfg.lr, max_grad_norm: Some(cfg.max_grad_norm), ..Default::default() };
        let mut opt = AdamW::new(model.layout(), opt_cfg);
        opt.freeze_all_except(&[ParamGroup::Policy]);
        let ws = TrainWorkspace::with_threads(&model, batch, threads);
        Self {
            hg: HeadGradBuf::new(model.config(), batch),
            grads: vec![0.0; model.num_params()],
            logp: vec![0.0; batch],
            d_logp: vec![0.0; batch],
            cfg,
            model,
            opt,
            ws,
            steps: 0,
        }
    }

    /// Gradient steps so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The model being trained.
    pub fn model(&self) -> &ActorCritic {
        &self.model
    }

    /// One gradient step on the valid rows of `batch`.
    pub fn update(&mut self, batch: &ChunkBatch) -> Result<BcStats, BcError> {
        let k = self.model.config().chunk_len;
        if batch.chunk_len() != k {
            return Err(BcError::ChunkLen { batch: batch.chunk_len(), model: k });
        }
        let b = batch.len;
        let ka = b * k * shared::layout::ACT_DIM;
        let (obs, act) = (batch.obs(), batch.actions());
        let heads = self.model.forward_train(&mut self.ws, obs, act, false)?;
        self.hg.zero();
        let hg = &mut self.hg;
        let mut st = BcStats::default();
        match self.cfg.loss {
            BcLoss::Mse => {
                st.loss = mse(heads.mu, act, 1.0, &mut hg.mu[..ka]) as f64;
                st.mse = st.loss;
            }
            BcLoss::Nll => {
                let (logp, d_logp) = (&mut self.logp[..b], &mut self.d_logp[..b]);
                gaussian_log_prob(heads.mu, heads.log_std, act, logp);
                st.loss = -logp.iter().map(|&l| l as f64).sum::<f64>() / b.max(1) as f64;
                d_logp.fill(-1.0 / b.max(1) as f32);
                gaussian_log_prob_backward(heads.mu, heads.log_std, act, d_logp, &mut hg.mu[..ka], &mut hg.log_std[..ka]);
                st.mse = heads.mu.iter().zip(act).map(|(m, a)| ((m - a) as f64).powi(2)).sum::<f64>() / ka.max(1) as f64;
            }
        }
        st.log_std = heads.log_std.iter().map(|&l| l as f64).sum::<f64>() / ka.max(1) as f64;
        let d = HeadGrads { mu: &hg.mu[..ka], log_std: &hg.log_std[..ka], value: &[], q: &[] };
        self.grads.fill(0.0);
        self.model.backward(&mut self.ws, &d, &mut self.grads)?;
        let step = self.steps;
        let s = self.opt.step(self.model.params_mut(), &mut self.grads).map_err(|source| BcError::Optim { step, source })?;
        st.grad_norm = s.grad_norm as f64;
        self.steps += 1;
        Ok(st)
    }

    /// Saves the model atomically, with the counters `pretrain.steps` and `pretrain.bc = 1`
    /// (no `pretrain.critic`: `train --init` re-initialises the V head), and `provenance`.
    pub fn save(&self, path: &Path, provenance: Option<&str>) -> Result<(), BcError> {
        let mut train = TrainState { provenance: provenance.map(str::to_string), ..Default::default() };
        train.counters.insert(COUNTER_STEPS.into(), self.steps);
        train.counters.insert(COUNTER_BC.into(), 1);
        checkpoint::save(path, &self.model, Some(&train))?;
        Ok(())
    }
}
