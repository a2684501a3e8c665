//! The role processes `liftrl train`, `serve` and `bench pipeline` start: `simworker`,
//! `actor`, `learner`. Each reads the run's `config.toml` and runs until it is told to stop
//! (SIGINT, SIGTERM or a STOP on its inbox). They can be started by hand for debugging, with
//! the same arguments the launcher uses.

use std::path::PathBuf;

use anyhow::Context;
use shared::config::RunConfig;
use shared::rundir::RunDir;

use crate::launch::stop_flag;

/// Arguments every role takes.
#[derive(clap::Args, Debug)]
pub struct Common {
    /// The run directory (holds `config.toml`).
    #[arg(long, value_name = "DIR")]
    pub run_dir: PathBuf,
    /// Restarts of this role before this process (set by the launcher).
    #[arg(long, default_value_t = 0)]
    pub incarnation: u32,
}

impl Common {
    fn load(&self) -> anyhow::Result<(RunDir, RunConfig)> {
        let run = RunDir::new(&self.run_dir);
        let cfg = RunConfig::load(&run.config()).with_context(|| format!("run directory {}", run.root().display()))?;
        Ok((run, cfg))
    }
}

/// Arguments of `liftrl simworker`.
#[derive(clap::Args, Debug)]
pub struct SimworkerArgs {
    #[command(flatten)]
    common: Common,
    /// Worker slot, `0..pipeline.workers`.
    #[arg(long)]
    worker: usize,
    /// The run has no learner (serve): no policy-lag bound, no learner handshake.
    #[arg(long)]
    no_learner: bool,
}

/// Runs one simworker.
pub fn simworker(args: SimworkerArgs) -> anyhow::Result<()> {
    let (run, config) = args.common.load()?;
    if args.worker >= config.pipeline.workers {
        anyhow::bail!("--worker {}: the run has {} workers (0..{})", args.worker, config.pipeline.workers, config.pipeline.workers);
    }
    let stop = stop_flag()?;
    let opts = simworker::process::WorkerOptions {
        run,
        config,
        worker: args.worker,
        incarnation: args.common.incarnation,
        no_learner: args.no_learner,
    };
    simworker::process::run(opts, &stop)?;
    Ok(())
}

/// Arguments of `liftrl actor`.
#[derive(clap::Args, Debug)]
pub struct ActorArgs {
    #[command(flatten)]
    common: Common,
    /// Start from this checkpoint instead of the learner's weights.
    #[arg(long, value_name = "FILE")]
    checkpoint: Option<PathBuf>,
    /// The run has no learner (serve).
    #[arg(long)]
    no_learner: bool,
    /// Act with the mean action instead of sampling.
    #[arg(long)]
    mean_action: bool,
}

/// Runs the actor.
pub fn actor(args: ActorArgs) -> anyhow::Result<()> {
    let (run, config) = args.common.load()?;
    let stop = stop_flag()?;
    // In a serve run the launcher passes the checkpoint; a restarted actor prefers the last
    // one a swap installed (kept in the run directory), so swaps survive actor restarts.
    let checkpoint = args.checkpoint.map(|c| actor::latest_serving_checkpoint(&run).unwrap_or(c));
    let opts = actor::ActorOptions {
        run,
        config,
        incarnation: args.common.incarnation,
        checkpoint,
        no_learner: args.no_learner,
        mean_action: args.mean_action,
    };
    actor::run(opts, &stop)?;
    Ok(())
}

/// Arguments of `liftrl learner`.
#[derive(clap::Args, Debug)]
pub struct LearnerArgs {
    #[command(flatten)]
    common: Common,
    /// Continue from the run's latest checkpoint.
    #[arg(long)]
    resume: bool,
    /// Initialise the model from this pretrained checkpoint.
    #[arg(long, value_name = "FILE")]
    init: Option<PathBuf>,
    /// Only receive and account for segments; publish versions without training
    /// (`bench pipeline`).
    #[arg(long)]
    consume_only: bool,
}

/// Runs the learner.
pub fn learner(args: LearnerArgs) -> anyhow::Result<()> {
    let (run, config) = args.common.load()?;
    let stop = stop_flag()?;
    let mode = if args.consume_only { learner::runner::LearnerMode::ConsumeOnly } else { learner::runner::LearnerMode::Train };
    let provenance = Some(crate::provenance::for_checkpoint(Some(run.root())));
    let opts = learner::runner::LearnerOptions { run, config, resume: args.resume, init: args.init, mode, provenance };
    let s = learner::runner::run(opts, &stop)?;
    eprintln!(
        "learner: {} at iteration {} ({} segments trained, {} lost, {} dropped)",
        if s.finished { "finished" } else { "stopped" },
        s.iteration,
        s.segments,
        s.lost_segments,
        s.dropped_segments
    );
    Ok(())
}

/// Arguments of `liftrl bridge`.
#[derive(clap::Args, Debug)]
pub struct BridgeArgs {
    #[command(flatten)]
    common: Common,
    /// `a`: the learner's host (listens on `pipeline.remote_listen`); `b`: the workers' host.
    #[arg(long, value_parser = ["a", "b"])]
    side: String,
    /// Side b: the endpoint of side a, `tcp/HOST:PORT`.
    #[arg(long, value_name = "ENDPOINT")]
    connect: Option<String>,
    /// The run has no learner (serve).
    #[arg(long)]
    no_learner: bool,
}

/// Runs one side of the bridge.
pub fn bridge(args: BridgeArgs) -> anyhow::Result<()> {
    let (run, config) = args.common.load()?;
    let side = if args.side == "a" { bridge::Side::A } else { bridge::Side::B };
    if side == bridge::Side::B && args.connect.is_none() {
        anyhow::bail!("--side b needs --connect tcp/HOST:PORT (the learner's host)");
    }
    if config.pipeline.remote_workers == 0 {
        anyhow::bail!("run {}: pipeline.remote_workers is 0, so there is nothing to bridge", run.root().display());
    }
    let stop = stop_flag()?;
    let opts =
        bridge::BridgeOptions { run, config, incarnation: args.common.incarnation, connect: args.connect, no_learner: args.no_learner };
    bridge::run(opts, side, &stop)?;
    Ok(())
}
