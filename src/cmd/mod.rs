//! The subcommands, one file each.

mod bench_policy;
mod bench_sim;

use clap::{Parser, Subcommand};

/// Transformer RL for a simulated Franka Panda lifting a cube, on one machine.
#[derive(Parser, Debug)]
#[command(name = "liftrl", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Measure throughput: the simulator, the policy, or the whole pipeline.
    #[command(subcommand)]
    Bench(Bench),
}

#[derive(Subcommand, Debug)]
enum Bench {
    /// Step batched lift envs with a random or scripted policy and report env-steps/s.
    Sim(bench_sim::Args),
    /// Time transformer inference (chunks/s) and a PPO training step (samples/s).
    Policy(bench_policy::Args),
}

/// Dispatches a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Bench(Bench::Sim(a)) => bench_sim::run(a),
        Command::Bench(Bench::Policy(a)) => bench_policy::run(a),
    }
}
