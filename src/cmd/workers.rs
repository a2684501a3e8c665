//! `liftrl workers --connect tcp/HOST:PORT`: this host steps another host's run.
//!
//! Asks the bridge of the host that runs `liftrl train` (with `pipeline.remote_workers > 0`) to
//! join, receives the run's id and resolved config, writes both into `--run-dir`, and starts and
//! supervises a bridge (side b) and one simworker per remote slot. A process that dies is
//! started again; the command ends when the run on the other host ends or on Ctrl-C.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context};
use shared::config::RunConfig;
use shared::rundir::RunDir;

use crate::launch::{lock_run, log_tail, stop_flag, Happened, Role, Supervisor};

const AFTER_HELP: &str = "\
On the learner's host (A), a run with remote workers:
  liftrl train --set pipeline.workers=4 --set pipeline.remote_workers=2 \\
               --set pipeline.remote_listen=tcp/0.0.0.0:7447
On the workers' host (B):
  liftrl workers --connect tcp/HOST_A:7447

B receives the run's config from A (both hosts must run the same liftrl build: a version or
layout mismatch is refused at connect). Only steps and actions cross the network; weights stay
on A. Two \"hosts\" on one machine need two iceoryx2 domains: --ipc-domain (tests do this).";

/// Arguments of `liftrl workers`.
#[derive(clap::Args, Debug)]
#[command(after_help = AFTER_HELP)]
pub struct Args {
    /// The learner's host: its bridge's endpoint, `tcp/HOST:PORT` (its pipeline.remote_listen).
    #[arg(long, value_name = "ENDPOINT")]
    connect: String,
    /// This host's folder for the run: the config received, the processes' logs.
    #[arg(long, value_name = "DIR", default_value = "runs/remote")]
    run_dir: PathBuf,
    /// Join only this run (its id is printed by the learner's host's bridge); any other is
    /// refused.
    #[arg(long, value_name = "ID")]
    run_id: Option<String>,
    /// iceoryx2 domain of this host's processes (1-32 characters of A-Z a-z 0-9 _). Needed only
    /// when both "hosts" are one machine.
    #[arg(long, value_name = "NAME")]
    ipc_domain: Option<String>,
    /// Seconds to keep trying to reach the learner's host.
    #[arg(long, value_name = "S", default_value_t = 60)]
    connect_timeout: u64,
}

/// Runs `liftrl workers`.
pub fn run(a: Args) -> anyhow::Result<()> {
    if !shared::config::is_tcp_endpoint(&a.connect) {
        bail!("--connect {:?}: expected a TCP endpoint tcp/HOST:PORT", a.connect);
    }
    if let Some(id) = &a.run_id {
        shared::ipc::RunId::parse(id).map_err(|e| anyhow::anyhow!("--run-id: {e}"))?;
    }
    shared::ipc::init_logging();
    if let Some(d) = &a.ipc_domain {
        // Before any thread or iceoryx2 node exists; the children inherit it.
        std::env::set_var(shared::ipc::IPC_DOMAIN_ENV, d);
        shared::ipc::ipc_config().map_err(|e| anyhow::anyhow!("--ipc-domain {d:?}: {e}"))?;
    }
    let stop = stop_flag()?;
    eprintln!("liftrl: asking {} to serve its remote worker slots (up to {} s) …", a.connect, a.connect_timeout);
    let hello = bridge::wire::Hello::new(a.run_id.clone());
    let (run_id, config_toml, first) = bridge::hello(&a.connect, &hello, Duration::from_secs(a.connect_timeout))?;

    let run = RunDir::new(&a.run_dir);
    run.create().with_context(|| format!("cannot create the run folder {}", run.root().display()))?;
    let _lock = lock_run(&run)?;
    shared::fsutil::write_atomic(&run.config(), config_toml.as_bytes())
        .with_context(|| format!("cannot write {}", run.config().display()))?;
    shared::fsutil::write_atomic(&run.run_id_file(), run_id.as_bytes())
        .with_context(|| format!("cannot write {}", run.run_id_file().display()))?;
    let cfg = RunConfig::load(&run.config()).context("the config the learner's host sent")?;
    if first != bridge::remote_slots(&cfg).start {
        bail!("the learner's host offered slots from {first}, its config says {:?}", bridge::remote_slots(&cfg));
    }

    let mut sup = Supervisor::new(&run)?;
    sup.spawn(Role::Bridge, vec!["--side".into(), "b".into(), "--connect".into(), a.connect.clone().into()])?;
    for w in bridge::remote_slots(&cfg) {
        sup.spawn(Role::Worker(w), Vec::new())?;
    }
    eprintln!(
        "liftrl: serving worker slots {first}..{} of run {run_id} ({} envs each); logs in {}",
        cfg.pipeline.workers,
        cfg.pipeline.envs_per_worker,
        run.logs().display()
    );
    let result = supervise(&mut sup, &run, &stop);
    sup.stop_all(None, Duration::from_secs(10));
    result
}

/// Restarts what dies until the bridge says the run ended, `stop` is set, or a role cannot run.
fn supervise(sup: &mut Supervisor, run: &RunDir, stop: &std::sync::atomic::AtomicBool) -> anyhow::Result<()> {
    use std::sync::atomic::Ordering;
    loop {
        if stop.load(Ordering::Relaxed) {
            eprintln!("liftrl: stopping this host's workers");
            return Ok(());
        }
        for h in sup.check()? {
            match h {
                // Bridge B exits 0, and rings STOP on the workers, when A says the run ended.
                Happened::Exited(..) if stop.load(Ordering::Relaxed) => return Ok(()),
                Happened::Exited(_, status) if status.success() => {
                    eprintln!("liftrl: the run on the learner's host ended");
                    return Ok(());
                }
                Happened::Exited(role, status) => {
                    bail!("the {} process ended ({status}):\n{}", role.name(), log_tail(&run.log(&role.name())))
                }
                Happened::Restarted(role, inc, status) => {
                    eprintln!("liftrl: the {} process died ({status}); started it again (incarnation {inc})", role.name())
                }
            }
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}
