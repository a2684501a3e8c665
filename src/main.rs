//! `liftrl`: one executable for every role and every user-facing command.
//!
//! The binary is glue: it parses arguments, validates them into library configs and calls the
//! role crates (`simworker`, `actor`, `learner`) and `shared`. Each subcommand lives in one file
//! under `cmd/` with its own `Args` and a `run(args) -> anyhow::Result<()>`. Errors are printed
//! once, here, with their cause chain, and decide the exit code.

mod cmd;
mod launch;
mod onnx;
mod progress;
mod provenance;
mod viz;

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = cmd::Cli::parse();
    match cmd::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => match err.downcast_ref::<cmd::Interrupted>() {
            Some(i) => {
                eprintln!("liftrl: interrupted: {i}");
                ExitCode::from(130)
            }
            None => {
                eprintln!("liftrl: error: {err:#}");
                ExitCode::from(1)
            }
        },
    }
}
