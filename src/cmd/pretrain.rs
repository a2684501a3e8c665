//! `liftrl pretrain`: offline pretraining on demonstrations, BC or ArCHer — the runner.
//!
//! The algorithms ([`learner::bc`], [`learner::archer`]) own their model, optimiser and
//! buffers and expose `update(batch)`; this file owns the loop: load and validate the
//! demonstrations, build the model from the run config (architecture, chunk length k, γ — the
//! same `--preset`/`--config`/`--set` tree as `liftrl train`), fit the observation normaliser to
//! the dataset once, then per step draw a minibatch of chunk-level transitions uniformly (with
//! replacement, seeded) from [`ChunkSamples`], update, and every `--log-every` steps report the
//! mean losses (progress line + metrics CSV, rewritten atomically). With `--eval-every N` the
//! policy is evaluated every N steps ([`super::eval::evaluate`], sampled and mean action) and
//! the success rates go into the CSV. The checkpoint is written atomically at the end (also on
//! Ctrl-C); it loads in `train --init`, `serve`, `eval` and `record`.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{bail, Context};
use learner::archer::ArcherConfig;
use learner::bc::{BcConfig, BcLoss};
use learner::offline::{self, ChunkAlgoConfig, ChunkTrainer, LoopConfig, RewardUnits, CHUNK_COLUMNS};
use shared::config::RunConfig;
use shared::dataset::Demos;
use shared::nn::{checkpoint, ActorCritic};

use crate::progress::StepLine;

use super::eval::{evaluate, loadavg, pool, EvalOptions, EvalPolicy, EvalReport};

/// Pretrain the actor-critic offline on demonstrations (BC or ArCHer).
#[derive(clap::Args, Debug)]
#[command(after_help = AFTER_HELP)]
pub struct Args {
    /// The algorithm: `bc` (behaviour cloning) or `archer` (Q/V critic + advantage-weighted
    /// actor).
    #[arg(long, value_enum)]
    pub algo: Algo,
    /// The demonstrations (`liftrl demos`).
    #[arg(long, value_name = "FILE")]
    pub demos: PathBuf,
    /// Output checkpoint (safetensors).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Gradient steps (seed 1: 12,000).
    #[arg(long, default_value_t = 12_000)]
    pub steps: u64,
    /// Learning rate of the policy path (seed 1: 6e-5).
    #[arg(long, default_value_t = 6e-5)]
    pub lr: f32,
    /// Chunk samples per minibatch.
    #[arg(long, default_value_t = 256)]
    pub batch: usize,
    /// BC loss: `mse` of the predicted means (seed 1) or `nll` of the demonstrated chunk.
    #[arg(long, value_enum, default_value_t = Loss::Mse)]
    pub bc_loss: Loss,
    /// ArCHer: learning rate of the V and Q heads.
    #[arg(long, default_value_t = ArcherConfig::default().critic_lr)]
    pub critic_lr: f32,
    /// ArCHer: expectile τ of the V regression (0.7–0.9).
    #[arg(long, default_value_t = ArcherConfig::default().expectile)]
    pub expectile: f32,
    /// ArCHer: inverse temperature β of the advantage weights exp(β·(Q − V)).
    #[arg(long, default_value_t = ArcherConfig::default().beta)]
    pub beta: f32,
    /// ArCHer: cap on the advantage weights.
    #[arg(long, default_value_t = ArcherConfig::default().max_weight)]
    pub max_weight: f32,
    /// ArCHer: Polyak rate of the target network per step.
    #[arg(long, default_value_t = ArcherConfig::default().polyak)]
    pub polyak: f32,
    /// ArCHer: factor on the raw reward terms' sum while learning (whatever `env.reward.scale`
    /// the demonstrations were recorded with; the advantage weights exp(β·(Q − V)) are in these
    /// units). The saved V/Q heads are in the run's reward units.
    #[arg(long, default_value_t = ArcherConfig::default().reward_scale)]
    pub reward_scale: f32,
    /// Train only on demonstrations cut from successful expert episodes.
    #[arg(long)]
    pub only_success: bool,
    /// Start from this checkpoint's weights and normaliser instead of a fresh model (its
    /// architecture must match the config).
    #[arg(long, value_name = "CHECKPOINT")]
    pub init: Option<PathBuf>,
    /// Config preset (model architecture and γ come from the run config, as in `train`).
    #[arg(long, default_value = "default")]
    pub preset: String,
    /// A TOML file with overrides on top of the preset.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Override one config value, e.g. `--set model.chunk_len=8` or `--set ppo.gamma=0.99`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Seed of the model's initialisation and of the minibatch sampling (overrides
    /// `run.seed`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Threads of the rayon pool [default: the machine's cores].
    #[arg(long)]
    pub threads: Option<usize>,
    /// Report (progress line and CSV row) every this many steps.
    #[arg(long, default_value_t = 100)]
    pub log_every: u64,
    /// Evaluate the policy every this many steps (0 = only at the end if --eval-envs > 0).
    #[arg(long, default_value_t = 0)]
    pub eval_every: u64,
    /// Envs of those evaluations (one episode each, sampled and mean action; 0 = none).
    #[arg(long, default_value_t = 0)]
    pub eval_envs: usize,
    /// Metrics CSV [default: the output path with `.csv`].
    #[arg(long, value_name = "FILE")]
    pub metrics: Option<PathBuf>,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
    /// No progress display.
    #[arg(long)]
    pub quiet: bool,
}

const AFTER_HELP: &str = "\
BC: MSE of the predicted means vs the demonstrated actions (log σ is not trained), or NLL.
ArCHer: Q(s,A) by TD toward c·R + γᵏ(1−terminated)V_target(s'), V by expectile regression toward
Q_target(s,A), actor by AWR with weights min(exp(β(Q_target−V)), max_weight) over the chunk's
actions, Polyak target. Checkpoints carry pretrain.critic = 1 for ArCHer (train --init keeps the
V head) and not for BC (the V head is re-initialised).

Examples:
  liftrl pretrain --algo bc --demos data/demos.mcap --steps 12000 --lr 6e-5 --out pre/bc.safetensors
  liftrl pretrain --algo archer --demos data/demos.mcap --steps 12000 --out pre/archer.safetensors \\
      --eval-every 2000 --eval-envs 64
  liftrl pretrain --algo archer --demos data/demos.mcap --set model.chunk_len=8 --out pre/k8.safetensors";

/// The offline algorithm.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Algo {
    /// Behaviour cloning.
    Bc,
    /// ArCHer (IQL critic + AWR actor).
    Archer,
}

/// BC's loss.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Loss {
    /// Mean squared error of the means.
    Mse,
    /// Negative log-likelihood.
    Nll,
}

/// Final figures, for `--json`.
#[derive(serde::Serialize)]
struct Summary {
    algo: &'static str,
    steps: u64,
    batch: usize,
    chunk_len: usize,
    gamma: f32,
    demos: usize,
    samples: usize,
    out: String,
    metrics: String,
    wall_s: f64,
    last: serde_json::Value,
    eval_sampled: Option<EvalReport>,
    eval_mean: Option<EvalReport>,
}

/// Runs `liftrl pretrain`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let stop = crate::launch::stop_flag()?;
    if args.batch == 0 {
        bail!("--batch must be at least 1");
    }
    if args.log_every == 0 {
        bail!("--log-every must be at least 1");
    }
    if !(args.lr.is_finite() && args.lr >= 0.0) {
        bail!("--lr must be a finite number >= 0 (got {})", args.lr);
    }
    let mut overrides = args.set.clone();
    if let Some(s) = args.seed {
        overrides.push(format!("run.seed={s}"));
    }
    let cfg = RunConfig::resolve(&args.preset, args.config.as_deref(), &overrides)?;
    super::check_out_file(&args.out, "--out")?;
    let metrics = args.metrics.clone().unwrap_or_else(|| args.out.with_extension("csv"));
    let demos = Demos::read(&args.demos).context("--demos")?;
    let k = cfg.model.chunk_len;
    let gamma = cfg.ppo.gamma;
    // The reward scale may differ (ArCHer's saved critic is converted); anything else is worth
    // a warning: the policy is evaluated and fine-tuned on this run's env.
    let mut demo_env = demos.meta.env.clone();
    demo_env.reward.scale = cfg.env.reward.scale;
    if demo_env != cfg.env {
        eprintln!("liftrl: warning: the demonstrations were recorded with another env config than this run's");
    }
    let model = match &args.init {
        Some(p) => checkpoint::load_model(p, Some(&cfg.model)).with_context(|| format!("--init {}", p.display()))?,
        None => ActorCritic::new(cfg.model.clone(), cfg.run.seed)?,
    };
    let (pool, threads) = pool(args.threads)?;
    let algo = match args.algo {
        Algo::Bc => {
            let loss = match args.bc_loss {
                Loss::Mse => BcLoss::Mse,
                Loss::Nll => BcLoss::Nll,
            };
            ChunkAlgoConfig::Bc(BcConfig { lr: args.lr, loss, ..BcConfig::default() })
        }
        Algo::Archer => ChunkAlgoConfig::Archer(ArcherConfig {
            actor_lr: args.lr,
            critic_lr: args.critic_lr,
            expectile: args.expectile,
            beta: args.beta,
            max_weight: args.max_weight,
            polyak: args.polyak,
            ..ArcherConfig::default()
        }),
    };
    let units = RewardUnits { learn: args.reward_scale, run: cfg.env.reward.scale };
    let mut trainer = ChunkTrainer::new(model, args.init.is_some(), algo, &demos, gamma, units, args.batch, args.only_success, threads)
        .map_err(|e| anyhow::anyhow!("pretraining on --demos {}: {e}", args.demos.display()))?;
    let algo_name = match args.algo {
        Algo::Bc => "bc",
        Algo::Archer => "archer",
    };
    eprintln!(
        "liftrl: pretraining {algo_name} on {} ({} demonstrations, {} steps → {} chunk samples, k = {k}, γ = {gamma}) for {} steps of {} (≈ {:.1} epochs), {threads} threads; load {}",
        args.demos.display(),
        demos.num_demos(),
        demos.num_steps(),
        trainer.samples(),
        args.steps,
        args.batch,
        (args.steps as f64 * args.batch as f64) / trainer.samples() as f64,
        loadavg().map_or("?".into(), |l| format!("{l:.2}")),
    );

    let eval_opts = EvalOptions { env: cfg.env.clone(), envs: args.eval_envs, episodes_per_env: 1, seed: 1, threads };
    let loop_cfg = LoopConfig {
        steps: args.steps,
        log_every: args.log_every,
        eval_every: (args.eval_envs > 0).then_some(args.eval_every),
        csv: metrics.clone(),
        seed: cfg.run.seed,
    };
    let mut progress = StepLine::new(args.steps, args.quiet);
    let (mut eval_s, mut eval_m): (Option<EvalReport>, Option<EvalReport>) = (None, None);
    let summary = pool
        .install(|| {
            offline::run(
                &mut trainer,
                &loop_cfg,
                &stop,
                EVAL_COLUMNS,
                |t, _| {
                    let m = t.model();
                    let s = evaluate(&EvalPolicy::Model { model: m, mean: false }, &eval_opts, |_, _| {})?;
                    let mm = evaluate(&EvalPolicy::Model { model: m, mean: true }, &eval_opts, |_, _| {})?;
                    let row = vec![s.success_rate, mm.success_rate, s.lift_rate, mm.lift_rate, mm.mean_return];
                    (eval_s, eval_m) = (Some(s), Some(mm));
                    Ok(row)
                },
                |r| progress.update(r.step, &describe(args.algo, r.means, r.eval)),
            )
        })
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    progress.finish();
    trainer
        .save(&args.out, Some(&crate::provenance::for_checkpoint(None)))
        .map_err(|e| anyhow::anyhow!("cannot save {}: {e}", args.out.display()))?;
    let (step, wall) = (summary.steps, summary.wall_s);
    eprintln!(
        "liftrl: {} {algo_name} after {step} steps in {wall:.1} s; checkpoint {}, metrics {}",
        if summary.stopped { "stopped" } else { "finished" },
        args.out.display(),
        metrics.display()
    );
    if args.json {
        let last_json: serde_json::Map<String, serde_json::Value> = CHUNK_COLUMNS
            .iter()
            .zip(&summary.last)
            .filter(|(_, v)| v.is_finite())
            .map(|(n, v)| (n.to_string(), serde_json::json!(v)))
            .collect();
        let s = Summary {
            algo: algo_name,
            steps: step,
            batch: args.batch,
            chunk_len: k,
            gamma,
            demos: demos.num_demos(),
            samples: trainer.samples(),
            out: args.out.display().to_string(),
            metrics: metrics.display().to_string(),
            wall_s: wall,
            last: serde_json::Value::Object(last_json),
            eval_sampled: eval_s,
            eval_mean: eval_m,
        };
        println!("{}", serde_json::to_string_pretty(&s)?);
    }
    if summary.stopped {
        return Err(super::Interrupted::offline(step, args.steps, &args.out));
    }
    Ok(())
}

/// The evaluation columns of the metrics CSV.
const EVAL_COLUMNS: &[&str] = &["eval/success_sampled", "eval/success_mean", "eval/lift_sampled", "eval/lift_mean", "eval/return_mean"];

fn describe(algo: Algo, m: &[f64], eval: Option<&[f64]>) -> String {
    let mut s = match algo {
        Algo::Bc => format!("loss {:.4} | mse {:.4} | log σ {:.2}", m[0], m[4], m[6]),
        Algo::Archer => format!(
            "Q {:.4} V {:.4} actor {:.2} | Q̄ {:.0} V̄ {:.0} adv {:.1} | w {:.2} (clip {:.1} %) | mse {:.4}",
            m[1],
            m[2],
            m[3],
            m[7],
            m[8],
            m[9],
            m[10],
            100.0 * m[11],
            m[4]
        ),
    };
    if let Some(e) = eval {
        let _ = write!(s, " | eval success {:.0} % / {:.0} % (sampled / mean)", 100.0 * e[0], 100.0 * e[1]);
    }
    s
}
