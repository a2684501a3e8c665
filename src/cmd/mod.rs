//! The subcommands, one file each.

mod augment;
mod bench_pace;
mod bench_pipeline;
mod bench_policy;
mod bench_sim;
mod demos;
mod eval;
mod experiment;
mod experiment_augment;
mod export;
pub(crate) mod machine;
mod plot;
mod pretrain;
mod record;
mod render;
mod roles;
mod serve;
mod swap;
mod train;
mod workers;

use clap::{Parser, Subcommand};

/// A command that a signal (Ctrl-C, SIGTERM) stopped before it finished its work, after it
/// saved what it had: the process exits with status 130, not 0, so a script or
/// `liftrl experiment` does not take a short checkpoint for a finished one.
#[derive(Debug)]
pub struct Interrupted(pub String);

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Interrupted {}

impl Interrupted {
    /// An offline loop (`pretrain`, `augment train`) stopped after `done` of `wanted` steps,
    /// its state saved in `out`.
    pub fn offline(done: u64, wanted: u64, out: &std::path::Path) -> anyhow::Error {
        Self(format!("stopped after {done} of {wanted} steps; {} holds that state", out.display())).into()
    }
}

/// Transformer RL for a simulated Franka Panda lifting a cube, on one machine.
///
/// `liftrl train` starts the whole pipeline (simworkers, actor, learner) with one command;
/// `liftrl bench …` measures it; `liftrl swap` pushes a checkpoint into a running actor.
#[derive(Parser, Debug)]
#[command(name = "liftrl", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Train with PPO: simworkers + actor + learner on this machine (Ctrl-C stops with a final
    /// checkpoint; --resume continues).
    Train(train::Args),
    /// Run a fixed policy on the simworkers (no learner) and accept `liftrl swap`.
    Serve(serve::Args),
    /// Push a checkpoint into the running actor of a `train` or `serve` run.
    Swap(swap::Args),
    /// Measure throughput: the simulator, the policy, or the whole pipeline.
    #[command(subcommand)]
    Bench(Bench),
    /// Record episodes of a policy as MCAP for Foxglove (scene, transforms, per-step data).
    Record(record::Args),
    /// Render one episode of a policy: PNG filmstrip, GIF or MP4 video (side and top views).
    Render(render::Args),
    /// Generate scripted-expert demonstrations (MCAP) for offline pretraining.
    Demos(demos::Args),
    /// Pretrain offline on demonstrations: BC or ArCHer (checkpoint for `train --init`).
    Pretrain(pretrain::Args),
    /// Seed 2's augmentation: train a segment generator (DDPM, RealNVP), sample augmented
    /// demonstrations (validity and value-guided filters).
    #[command(subcommand)]
    Augment(augment::Command),
    /// Evaluate a checkpoint: success rate (threshold, 95 % CI), lift rate, mean return.
    Eval(eval::Args),
    /// Export a checkpoint's deterministic policy (greedy chunk and V) as an ONNX graph.
    Export(export::Args),
    /// Draw a training run's learning curves (success, lift rate, return) as PNG.
    Plot(plot::Args),
    /// Run seed 1's comparisons (Table 1, Table 2, chunk length) and write tables and curves.
    Experiment(experiment::Args),
    /// Role process (started by `train`/`serve`): step one worker's envs.
    Simworker(roles::SimworkerArgs),
    /// Role process (started by `train`/`serve`): chunked inference for every worker.
    Actor(roles::ActorArgs),
    /// Role process (started by `train`): PPO updates, weights, checkpoints, metrics.
    Learner(roles::LearnerArgs),
    /// Role process (started by `train` with remote workers, and by `workers`): carries steps
    /// and actions between this host and another over zenoh.
    Bridge(roles::BridgeArgs),
    /// Serve a run's remote worker slots from this host: connect to the host that runs
    /// `liftrl train` (pipeline.remote_workers > 0), start a bridge and the simworkers.
    Workers(workers::Args),
}

#[derive(Subcommand, Debug)]
enum Bench {
    /// Step batched lift envs with a random or scripted policy and report env-steps/s.
    Sim(bench_sim::Args),
    /// Time transformer inference (chunks/s) and a PPO training step (samples/s).
    Policy(bench_policy::Args),
    /// Env-steps/s of the whole multi-process pipeline vs the same work in one process.
    Pipeline(bench_pipeline::Args),
    /// Measure the host's pace: the FMA peak and the FMAs fed from L1 (GFLOP/s per thread).
    Pace(bench_pace::Args),
}

/// An output file argument (`flag`) must name a file in an existing folder.
pub(crate) fn check_out_file(out: &std::path::Path, flag: &str) -> anyhow::Result<()> {
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        if !dir.is_dir() {
            anyhow::bail!("{flag} {}: the folder {} does not exist", out.display(), dir.display());
        }
    }
    if out.is_dir() {
        anyhow::bail!("{flag} {} is a folder; give a file name", out.display());
    }
    Ok(())
}

/// Dispatches a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Train(a) => train::run(a),
        Command::Serve(a) => serve::run(a),
        Command::Swap(a) => swap::run(a),
        Command::Bench(Bench::Sim(a)) => bench_sim::run(a),
        Command::Bench(Bench::Policy(a)) => bench_policy::run(a),
        Command::Bench(Bench::Pipeline(a)) => bench_pipeline::run(a),
        Command::Bench(Bench::Pace(a)) => bench_pace::run(a),
        Command::Record(a) => record::run(a),
        Command::Render(a) => render::run(a),
        Command::Demos(a) => demos::run(a),
        Command::Pretrain(a) => pretrain::run(a),
        Command::Augment(a) => augment::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Export(a) => export::run(a),
        Command::Plot(a) => plot::run(a),
        Command::Experiment(a) => experiment::run(a),
        Command::Simworker(a) => roles::simworker(a),
        Command::Actor(a) => roles::actor(a),
        Command::Learner(a) => roles::learner(a),
        Command::Bridge(a) => roles::bridge(a),
        Command::Workers(a) => workers::run(a),
    }
}
