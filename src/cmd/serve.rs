//! `liftrl serve --checkpoint X`: run a fixed policy on the simworkers (actor + workers, no
//! learner), show its throughput and success, accept `liftrl swap` while it runs.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use shared::config::RunConfig;
use shared::rundir::RunDir;

use crate::launch::{lock_run, stop_flag, Launched, Learner, Topology};
use crate::progress::describe;

/// Arguments of `liftrl serve`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The checkpoint to run.
    #[arg(long, value_name = "FILE")]
    pub checkpoint: PathBuf,
    /// Simworker processes.
    #[arg(long)]
    pub workers: Option<usize>,
    /// Envs per simworker.
    #[arg(long)]
    pub envs: Option<usize>,
    /// Stop after this many seconds (default: run until Ctrl-C).
    #[arg(long)]
    pub seconds: Option<f64>,
    /// Run name: the run lives in `<runs-dir>/<name>` (default: `serve-<start time>`).
    #[arg(long)]
    pub name: Option<String>,
    /// Folder that holds the runs.
    #[arg(long, default_value = "runs", value_name = "DIR")]
    pub runs_dir: PathBuf,
    /// Act with the mean action instead of sampling.
    #[arg(long)]
    pub mean_action: bool,
    /// Override one config value (repeatable), e.g. `--set env.success_threshold=0.05`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

/// Runs `liftrl serve`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let stop = stop_flag()?;
    let model = shared::nn::checkpoint::load_model(&args.checkpoint, None)
        .with_context(|| format!("--checkpoint {}", args.checkpoint.display()))?;
    let mut overrides = args.set.clone();
    if let Some(w) = args.workers {
        overrides.push(format!("pipeline.workers={w}"));
    }
    if let Some(e) = args.envs {
        overrides.push(format!("pipeline.envs_per_worker={e}"));
    }
    let mut cfg = RunConfig::resolve("default", None, &overrides)?;
    cfg.model = model.config().clone();
    cfg.validate()?;
    let name = args.name.clone().unwrap_or_else(|| format!("serve-{}", std::process::id()));
    let run = RunDir::new(args.runs_dir.join(&name));
    if run.root().exists() {
        bail!("run directory {} already exists; pick another --name", run.root().display());
    }
    run.create().with_context(|| format!("cannot create {}", run.root().display()))?;
    let _lock = lock_run(&run)?;
    cfg.save(&run.config())?;
    crate::provenance::record_launch(&run)?;
    let ckpt = std::path::absolute(&args.checkpoint)?;
    let mut actor_args = vec!["--checkpoint".into(), ckpt.into_os_string()];
    if args.mean_action {
        actor_args.push("--mean-action".into());
    }
    let Some(mut launched) = Launched::start(&run, &cfg, Topology { learner: Learner::None, actor: actor_args }, &stop)? else {
        eprintln!("liftrl: stopped during start-up");
        return Ok(());
    };
    eprintln!(
        "liftrl: serving {} in {} ({} workers × {} envs); push another policy with `liftrl swap --run {} <checkpoint>`",
        args.checkpoint.display(),
        run.root().display(),
        cfg.pipeline.workers,
        cfg.pipeline.envs_per_worker,
        run.root().display()
    );
    let t0 = Instant::now();
    let deadline = args.seconds.map(Duration::from_secs_f64);
    let outcome = launched.watch(
        &stop,
        || deadline.is_some_and(|d| t0.elapsed() >= d),
        |m| {
            eprintln!("serve: v{} {}", m.policy_version, describe(m));
        },
    );
    launched.shutdown();
    outcome
}
