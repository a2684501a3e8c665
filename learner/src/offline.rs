//! The offline training loop: BC and ArCHer on demonstration chunks (`liftrl pretrain`), and
//! the generators on demonstration segments (`liftrl augment train`).
//!
//! A trainer ([`OfflineTrainer`]) makes one gradient step per call on a minibatch it draws
//! itself from a seeded generator and reports that step's metrics under its own column names.
//! [`run`] owns the rest: the step count, the stop flag, the mean of each metric over every
//! `log_every` steps, optional evaluations (a callback: the learner does not know the env),
//! the metrics CSV (rewritten atomically after each row), and the progress reports.
//!
//! [`ChunkTrainer`] is the trainer of the offline RL algorithms: it fits the model's
//! observation normaliser to the dataset once, sets ArCHer's reward units from the
//! demonstrations' and the run's reward scales, draws chunk samples uniformly with
//! replacement, and steps [`Bc`] or [`Archer`].

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use rand::{Rng, SeedableRng};
use shared::dataset::{ChunkBatch, ChunkSamples, Demos};
use shared::nn::ActorCritic;

use crate::archer::{Archer, ArcherConfig};
use crate::bc::{Bc, BcConfig};

/// Any error of a trainer or an evaluation.
pub type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// One gradient step at a time, on minibatches the trainer draws.
pub trait OfflineTrainer {
    /// The metrics of one step, in CSV order.
    fn columns(&self) -> &'static [&'static str];
    /// One step; writes its metrics into `metrics` (one per column; NaN where the step has none).
    fn step(&mut self, rng: &mut rand_pcg::Pcg64, metrics: &mut [f64]) -> Result<(), BoxError>;
}

/// The loop's settings.
#[derive(Clone, Debug)]
pub struct LoopConfig {
    /// Gradient steps.
    pub steps: u64,
    /// A CSV row (and a report) every this many steps, and at the last.
    pub log_every: u64,
    /// Evaluate every this many steps (0: only at the end); `None`: never.
    pub eval_every: Option<u64>,
    /// The metrics CSV.
    pub csv: PathBuf,
    /// Seed of the minibatch draws.
    pub seed: u64,
}

/// One report: a CSV row's values.
#[derive(Clone, Copy, Debug)]
pub struct Report<'a> {
    /// Steps done.
    pub step: u64,
    /// Steps to do.
    pub total: u64,
    /// Seconds since the loop started.
    pub wall_s: f64,
    /// Mean of each trainer metric since the last report (NaN: not reported).
    pub means: &'a [f64],
    /// The evaluation of this step, if one ran.
    pub eval: Option<&'a [f64]>,
}

/// How the loop ended.
#[derive(Clone, Debug, PartialEq)]
pub struct LoopSummary {
    /// Steps done.
    pub steps: u64,
    /// Seconds.
    pub wall_s: f64,
    /// The last report's means.
    pub last: Vec<f64>,
    /// The last evaluation.
    pub last_eval: Option<Vec<f64>>,
    /// Stopped by the flag before the last step.
    pub stopped: bool,
}

/// Runs `trainer` for `cfg.steps` steps (or until `stop`). `eval_columns` name what `eval`
/// returns; `eval` is called when an evaluation is due and `report` after every CSV row.
pub fn run<T: OfflineTrainer>(
    trainer: &mut T,
    cfg: &LoopConfig,
    stop: &AtomicBool,
    eval_columns: &[&str],
    mut eval: impl FnMut(&T, u64) -> Result<Vec<f64>, BoxError>,
    mut report: impl FnMut(&Report<'_>),
) -> Result<LoopSummary, BoxError> {
    if cfg.log_every == 0 {
        return Err("log_every must be at least 1".into());
    }
    let columns = trainer.columns();
    let mut csv = ["step", "wall_s"].iter().chain(columns).chain(eval_columns).copied().collect::<Vec<_>>().join(",") + "\n";
    let mut rng = rand_pcg::Pcg64::seed_from_u64(cfg.seed ^ 0x0ff1_13e5);
    let mut metrics = vec![f64::NAN; columns.len()];
    let mut sums = vec![0.0f64; columns.len()];
    let mut n = 0u64;
    let mut last = vec![f64::NAN; columns.len()];
    let mut last_eval = None;
    let blank = vec![f64::NAN; eval_columns.len()];
    let t0 = Instant::now();
    let mut step = 0u64;
    while step < cfg.steps && !stop.load(Ordering::Relaxed) {
        metrics.fill(f64::NAN);
        trainer.step(&mut rng, &mut metrics)?;
        for (s, m) in sums.iter_mut().zip(&metrics) {
            *s += m;
        }
        n += 1;
        step += 1;
        let eval_now = cfg.eval_every.is_some_and(|every| (every > 0 && step.is_multiple_of(every)) || step == cfg.steps);
        let evals = if eval_now { Some(eval(trainer, step)?) } else { None };
        if step.is_multiple_of(cfg.log_every) || step == cfg.steps || eval_now {
            last = sums.iter().map(|s| s / n as f64).collect();
            let wall_s = t0.elapsed().as_secs_f64();
            let mut row = format!("{step},{wall_s:.3}");
            for v in last.iter().chain(evals.as_deref().unwrap_or(&blank)) {
                if v.is_finite() {
                    let _ = write!(row, ",{v:.6}");
                } else {
                    row.push(',');
                }
            }
            csv.push_str(&row);
            csv.push('\n');
            shared::fsutil::write_atomic(&cfg.csv, csv.as_bytes()).map_err(|e| format!("cannot write {}: {e}", cfg.csv.display()))?;
            report(&Report { step, total: cfg.steps, wall_s, means: &last, eval: evals.as_deref() });
            if evals.is_some() {
                last_eval = evals;
            }
            sums.fill(0.0);
            n = 0;
        }
    }
    Ok(LoopSummary { steps: step, wall_s: t0.elapsed().as_secs_f64(), last, last_eval, stopped: step < cfg.steps })
}

/// The offline RL algorithm of a [`ChunkTrainer`].
pub enum ChunkAlgo {
    /// Behaviour cloning.
    Bc(Box<Bc>),
    /// ArCHer.
    Archer(Box<Archer>),
}

/// What a [`ChunkTrainer`] is built from.
#[derive(Clone, Debug)]
pub enum ChunkAlgoConfig {
    /// BC with this config.
    Bc(BcConfig),
    /// ArCHer with this config; `reward_scale`, `value_units` and `saved_reward_scale` are set
    /// by [`ChunkTrainer::new`] from the scales.
    Archer(ArcherConfig),
}

/// The metrics of a [`ChunkTrainer`] step.
pub const CHUNK_COLUMNS: &[&str] = &[
    "loss/bc",
    "loss/q",
    "loss/v",
    "loss/actor",
    "train/mse",
    "train/logp",
    "train/log_std",
    "critic/q_mean",
    "critic/v_mean",
    "critic/adv_mean",
    "awr/weight_mean",
    "awr/weight_clip_frac",
];

/// BC or ArCHer on uniformly drawn chunk samples of a dataset.
pub struct ChunkTrainer<'a> {
    algo: ChunkAlgo,
    demos: &'a Demos,
    samples: ChunkSamples,
    batch: ChunkBatch,
    idx: Vec<u32>,
}

/// The reward scales a [`ChunkTrainer`] converts between.
#[derive(Clone, Copy, Debug)]
pub struct RewardUnits {
    /// ArCHer learns in units of this factor × the raw reward terms' sum (`--reward-scale`).
    pub learn: f32,
    /// `env.reward.scale` of the run the checkpoint is for (its V/Q heads are in these units).
    pub run: f32,
}

impl<'a> ChunkTrainer<'a> {
    /// A trainer on `demos` cut into chunks of the model's k (γ per control step), drawing
    /// minibatches of `batch`. A model that is not `pretrained` gets its observation
    /// normaliser fitted to the dataset's observations first. `only_success` keeps the chunks of
    /// successful source episodes.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        mut model: ActorCritic,
        pretrained: bool,
        algo: ChunkAlgoConfig,
        demos: &'a Demos,
        gamma: f32,
        units: RewardUnits,
        batch: usize,
        only_success: bool,
        threads: usize,
    ) -> Result<Self, BoxError> {
        let k = model.config().chunk_len;
        let samples = ChunkSamples::new(demos, k, gamma, only_success);
        if samples.is_empty() {
            return Err(format!(
                "no chunk of {k} steps fits in its {} demonstrations{} (horizon {})",
                demos.num_demos(),
                if only_success { " from successful episodes" } else { "" },
                demos.meta.horizon
            )
            .into());
        }
        if !pretrained {
            model.obs_norm_mut().update(&demos.obs);
        }
        let algo = match algo {
            ChunkAlgoConfig::Bc(c) => ChunkAlgo::Bc(Box::new(Bc::new(model, c, batch, threads))),
            ChunkAlgoConfig::Archer(c) => {
                let demo_scale = demos.meta.env.reward.scale;
                let c = ArcherConfig {
                    gamma,
                    // The demonstrations' rewards carry their env's scale; learn in units of
                    // `learn` × the raw sum, so β means the same at any scale.
                    reward_scale: units.learn / demo_scale,
                    value_units: units.run / demo_scale,
                    saved_reward_scale: units.run,
                    ..c
                };
                ChunkAlgo::Archer(Box::new(Archer::new(model, c, batch, threads)?))
            }
        };
        Ok(Self { algo, demos, samples, batch: ChunkBatch::new(batch, k), idx: vec![0; batch] })
    }

    /// Chunk samples in the dataset.
    pub fn samples(&self) -> usize {
        self.samples.len()
    }

    /// The model being trained.
    pub fn model(&self) -> &ActorCritic {
        match &self.algo {
            ChunkAlgo::Bc(a) => a.model(),
            ChunkAlgo::Archer(a) => a.model(),
        }
    }

    /// The algorithm.
    pub fn algo(&self) -> &ChunkAlgo {
        &self.algo
    }

    /// Saves the checkpoint (atomically) with `provenance`.
    pub fn save(&self, path: &Path, provenance: Option<&str>) -> Result<(), BoxError> {
        match &self.algo {
            ChunkAlgo::Bc(a) => a.save(path, provenance)?,
            ChunkAlgo::Archer(a) => a.save(path, provenance)?,
        }
        Ok(())
    }
}

impl OfflineTrainer for ChunkTrainer<'_> {
    fn columns(&self) -> &'static [&'static str] {
        CHUNK_COLUMNS
    }

    fn step(&mut self, rng: &mut rand_pcg::Pcg64, m: &mut [f64]) -> Result<(), BoxError> {
        let n = self.samples.len() as u32;
        for i in self.idx.iter_mut() {
            *i = rng.random_range(0..n);
        }
        self.samples.gather(self.demos, &self.idx, &mut self.batch);
        match &mut self.algo {
            ChunkAlgo::Bc(a) => {
                let s = a.update(&self.batch)?;
                (m[0], m[4], m[6]) = (s.loss, s.mse, s.log_std);
            }
            ChunkAlgo::Archer(a) => {
                let s = a.update(&self.batch)?;
                for (i, v) in [
                    (1, s.q_loss),
                    (2, s.v_loss),
                    (3, s.actor_loss),
                    (4, s.mse),
                    (5, s.logp),
                    (7, s.q_mean),
                    (8, s.v_mean),
                    (9, s.adv_mean),
                    (10, s.weight_mean),
                    (11, s.weight_clip_frac),
                ] {
                    m[i] = v;
                }
            }
        }
        Ok(())
    }
}
