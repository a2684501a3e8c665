//! `liftrl train`: multi-process PPO on one machine.
//!
//! Resolves the config, creates the run directory, starts the learner and the actor, then the
//! simworkers once both are ready, shows a live progress line from the learner's metrics,
//! restarts a simworker or actor that dies, and on Ctrl-C / SIGTERM stops everything with a
//! final checkpoint (`liftrl train --resume runs/<name>` continues from it).
//!
//! With `--learner external` the launcher starts no learner: it waits for one to attach
//! (`liftrl.attach(run_dir)` in Python), then starts the actor and the workers, shows the
//! attached learner's progress, and stops the run when that learner is done or gone.

use std::ffi::OsString;
use std::path::PathBuf;
use std::sync::atomic::Ordering;

use anyhow::{bail, Context};
use shared::config::RunConfig;
use shared::rundir::RunDir;

use crate::launch::{lock_run, stop_flag, Launched, Learner, Topology};
use crate::progress::Progress;

/// Arguments of `liftrl train`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Config preset to start from: `default` (rsl_rl's lift PPO), `seed1` (seed 1's online
    /// rates and actor freeze), `reach` (reach-only reward, a quick learning check).
    #[arg(long, default_value = "default")]
    pub preset: String,
    /// A TOML file with overrides on top of the preset (same tables as `config.toml`).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Override one config value, e.g. `--set ppo.gamma=0.99` (repeatable; applied last).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Run name: the run lives in `<runs-dir>/<name>` (default: the start time).
    #[arg(long)]
    pub name: Option<String>,
    /// Folder that holds the runs.
    #[arg(long, default_value = "runs", value_name = "DIR")]
    pub runs_dir: PathBuf,
    /// Continue the run in this directory from its latest checkpoint (iteration counters,
    /// optimiser and RNG state); its `config.toml` is used, plus any `--set`.
    #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["preset", "config", "name"])]
    pub resume: Option<PathBuf>,
    /// PPO iterations (overrides `run.iterations`).
    #[arg(long)]
    pub iterations: Option<u64>,
    /// Simworker processes (overrides `pipeline.workers`).
    #[arg(long)]
    pub workers: Option<usize>,
    /// Envs per simworker (overrides `pipeline.envs_per_worker`).
    #[arg(long)]
    pub envs: Option<usize>,
    /// Master seed (overrides `run.seed`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Strict on-policy collection: workers wait for every update.
    #[arg(long)]
    pub sync: bool,
    /// Bound on the policy lag in versions (overrides `pipeline.max_policy_lag`).
    #[arg(long)]
    pub max_policy_lag: Option<u64>,
    /// Every N iterations record one evaluation episode of the current policy (mean action)
    /// into `<run>/recordings/` as MCAP (for Foxglove), a PNG filmstrip and a GIF (overrides
    /// `run.record_every`; 0 = never).
    #[arg(long, value_name = "N")]
    pub record_every: Option<u64>,
    /// Start from this pretrained checkpoint (`liftrl pretrain`): ArCHer keeps actor and
    /// critic, BC's value head is re-initialised.
    #[arg(long, value_name = "CHECKPOINT", conflicts_with = "resume")]
    pub init: Option<PathBuf>,
    /// Iterations at the start during which only the value head learns (overrides
    /// `ppo.freeze_actor_iters`; seed 1 uses 100).
    #[arg(long, value_name = "N")]
    pub freeze_actor_iters: Option<u64>,
    /// Iterations after the freeze over which the actor's learning rate ramps from 0 to its
    /// target (overrides `ppo.lr_ramp_iters`).
    #[arg(long, value_name = "N")]
    pub lr_ramp_iters: Option<u64>,
    /// No live progress line (the metrics CSV is still written).
    #[arg(long)]
    pub quiet: bool,
    /// Who trains: `internal` starts liftrl's PPO learner; `external` starts the workers and
    /// the actor and waits for a learner to attach (`liftrl.attach("<run dir>")` in Python):
    /// it gets each rollout segment as numpy views of the shared memory and publishes weights
    /// with `push_weights`. With `--init`, the pretrained model is its iteration-0 checkpoint.
    #[arg(long, value_enum, default_value_t = LearnerKind::Internal)]
    pub learner: LearnerKind,
}

/// Who trains in `liftrl train`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum LearnerKind {
    /// liftrl's PPO learner process.
    Internal,
    /// A learner that attaches to the run (Python: `liftrl.attach`).
    External,
}

/// Runs `liftrl train`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let stop = stop_flag()?;
    let (run, cfg, resume, _lock) = prepare(&args)?;
    crate::provenance::record_launch(&run)?;
    let learner = match args.learner {
        LearnerKind::Internal => {
            let mut learner_args: Vec<OsString> = Vec::new();
            if resume {
                learner_args.push("--resume".into());
            }
            if let Some(init) = &args.init {
                learner_args.push("--init".into());
                learner_args.push(std::path::absolute(init)?.into_os_string());
            }
            Learner::Process(learner_args)
        }
        LearnerKind::External => {
            if let Some(init) = &args.init {
                // The pretrained model the way the PPO learner would start from it (a BC value
                // head re-initialised, the critic converted to this reward scale, σ scaled), as
                // the checkpoint the attached learner starts from.
                let ppo = learner::ppo::Ppo::from_pretrained(&cfg, init).with_context(|| format!("--init {}", init.display()))?;
                ppo.save(&run.checkpoint(0))?;
            }
            Learner::External
        }
    };
    let Some(mut launched) = Launched::start(&run, &cfg, Topology { learner, actor: Vec::new() }, &stop)? else {
        eprintln!("liftrl: stopped during start-up; continue with `liftrl train --resume {}`", run.root().display());
        return Ok(());
    };
    eprintln!(
        "liftrl: training in {} ({} workers × {} envs, k = {}, {} iterations); Ctrl-C stops with a final checkpoint",
        run.root().display(),
        cfg.pipeline.workers,
        cfg.pipeline.envs_per_worker,
        cfg.model.chunk_len,
        cfg.run.iterations
    );
    let mut progress = Progress::new(cfg.run.iterations, args.quiet);
    let mut recorder = Recorder::new(&run, &cfg);
    let outcome = launched.watch(
        &stop,
        || false,
        |m| {
            progress.update(m);
            recorder.on_iteration(m.iteration);
        },
    );
    progress.finish();
    recorder.finish();
    let stopped_by_user = stop.load(Ordering::Relaxed);
    launched.shutdown();
    outcome?;
    if stopped_by_user {
        eprintln!("liftrl: stopped; continue with `liftrl train --resume {}`", run.root().display());
    } else {
        eprintln!("liftrl: done; checkpoints in {}", run.checkpoints().display());
    }
    Ok(())
}

/// Resolves the config and prepares the run directory, holding its lock (kept until the run
/// ends).
fn prepare(args: &Args) -> anyhow::Result<(RunDir, RunConfig, bool, std::fs::File)> {
    let mut overrides = args.set.clone();
    let mut flag = |key: &str, v: Option<String>| {
        if let Some(v) = v {
            overrides.push(format!("{key}={v}"));
        }
    };
    flag("run.iterations", args.iterations.map(|v| v.to_string()));
    flag("pipeline.workers", args.workers.map(|v| v.to_string()));
    flag("pipeline.envs_per_worker", args.envs.map(|v| v.to_string()));
    flag("run.seed", args.seed.map(|v| v.to_string()));
    flag("pipeline.max_policy_lag", args.max_policy_lag.map(|v| v.to_string()));
    flag("run.record_every", args.record_every.map(|v| v.to_string()));
    flag("ppo.freeze_actor_iters", args.freeze_actor_iters.map(|v| v.to_string()));
    flag("ppo.lr_ramp_iters", args.lr_ramp_iters.map(|v| v.to_string()));
    if args.sync {
        overrides.push("pipeline.sync=true".into());
    }
    if let Some(dir) = &args.resume {
        let run = RunDir::new(dir);
        if !run.config().exists() {
            bail!("--resume {}: no config.toml there; is it a run directory?", dir.display());
        }
        let lock = lock_run(&run)?;
        if run.latest_checkpoint().is_none() {
            bail!("--resume {}: no checkpoint in {}", dir.display(), run.checkpoints().display());
        }
        let cfg = RunConfig::load_with_overrides(&run.config(), &overrides)?;
        cfg.save(&run.config())?;
        return Ok((run, cfg, true, lock));
    }
    let mut cfg = RunConfig::resolve(&args.preset, args.config.as_deref(), &overrides)?;
    if let Some(init) = &args.init {
        // The run takes the pretrained model's architecture; checked before anything is
        // created, so a wrong file fails early.
        let model = shared::nn::checkpoint::load_model(init, None).with_context(|| format!("--init {}", init.display()))?;
        cfg.model = model.config().with_std_scale(cfg.ppo.init_std_scale);
        cfg.validate()?;
    } else if cfg.ppo.kl_prior_coef > 0.0 {
        bail!("ppo.kl_prior_coef = {} pulls towards a pretrained policy: give it with --init CHECKPOINT", cfg.ppo.kl_prior_coef);
    }
    let name = args.name.clone().unwrap_or_else(timestamp_name);
    let run = RunDir::new(args.runs_dir.join(&name));
    if run.root().exists() {
        bail!(
            "run directory {} already exists; pick another --name or continue it with --resume {}",
            run.root().display(),
            run.root().display()
        );
    }
    run.create().with_context(|| format!("cannot create the run directory {}", run.root().display()))?;
    let lock = lock_run(&run)?;
    cfg.save(&run.config())?;
    Ok((run, cfg, false, lock))
}

fn timestamp_name() -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let (d, s) = (secs / 86_400, secs % 86_400);
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = d as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02}_{:02}-{:02}-{:02}", s / 3600, s % 3600 / 60, s % 60)
}

/// Records an evaluation episode every `run.record_every` iterations, in a background thread
/// of the launcher, from the checkpoint the learner wrote for that iteration. One recording
/// runs at a time; while it runs, the newest due iteration waits its turn (older ones it
/// supersedes are skipped), and the last one is always recorded before the launcher exits.
struct Recorder {
    run: RunDir,
    env: shared::env_config::EnvConfig,
    every: u64,
    seed: u64,
    busy: Option<std::thread::JoinHandle<()>>,
    pending: Option<u64>,
}

impl Recorder {
    fn new(run: &RunDir, cfg: &RunConfig) -> Self {
        Self { run: run.clone(), env: cfg.env.clone(), every: cfg.run.record_every, seed: cfg.run.seed, busy: None, pending: None }
    }

    fn on_iteration(&mut self, iteration: u64) {
        if self.every > 0 && iteration.is_multiple_of(self.every) {
            self.pending = Some(iteration);
        }
        if self.busy.as_ref().is_none_or(|h| h.is_finished()) {
            if let Some(it) = self.pending.take() {
                self.busy = Some(self.start(it));
            }
        }
    }

    fn start(&self, iteration: u64) -> std::thread::JoinHandle<()> {
        let ckpt = self.run.checkpoint(iteration);
        let stem = self.run.recordings().join(format!("iter_{iteration:06}"));
        let (env, seed) = (self.env.clone(), self.seed);
        std::thread::spawn(move || {
            if let Err(e) = crate::viz::record_checkpoint(&ckpt, &env, seed, &stem) {
                eprintln!("liftrl: recording iteration {iteration} failed: {e:#}");
            }
        })
    }

    /// Finishes the recording in progress and the one waiting.
    fn finish(&mut self) {
        if let Some(h) = self.busy.take() {
            let _ = h.join();
        }
        if let Some(it) = self.pending.take() {
            let _ = self.start(it).join();
        }
    }
}
