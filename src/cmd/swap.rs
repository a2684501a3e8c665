//! `liftrl swap --run <dir> <checkpoint>`: push a checkpoint into a running actor.
//!
//! The checkpoint is checked against the run's model first; one that does not fit is refused
//! here with the mismatch spelled out, and the run is not touched. One that fits is published
//! on the run's weights service as the next policy version; the command waits until the actor
//! reports that it took it (from its next inference batch on) or refused it.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use shared::config::RunConfig;
use shared::ipc::payload::{now_ns, weights_source, Text256, WeightsHeader};
use shared::ipc::{event, stream_subscriber, IpcError, RunServices};
use shared::rundir::RunDir;

/// Arguments of `liftrl swap`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The run directory of a running `train` or `serve`.
    #[arg(long = "run", value_name = "RUN_DIR")]
    pub run: PathBuf,
    /// The checkpoint (.safetensors) to run.
    #[arg(value_name = "CHECKPOINT")]
    pub checkpoint: PathBuf,
    /// Seconds to wait for the actor's answer.
    #[arg(long, default_value_t = 30.0)]
    pub timeout: f32,
    /// Skip the local check and let the actor judge the weights (for testing the actor's own
    /// refusal path).
    #[arg(long, hide = true)]
    pub no_check: bool,
}

/// Runs `liftrl swap`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let run = RunDir::new(&args.run);
    let cfg = RunConfig::load(&run.config()).with_context(|| format!("--run {}: not a run directory", args.run.display()))?;
    let model = if args.no_check {
        shared::nn::checkpoint::load_model(&args.checkpoint, None)
    } else {
        shared::nn::checkpoint::load_model(&args.checkpoint, Some(&cfg.model))
    }
    .with_context(|| format!("refused {}: it does not fit the run's model (nothing was sent)", args.checkpoint.display()))?;
    let mut flat = vec![0.0f32; model.flat_len()];
    model.write_flat(&mut flat).expect("buffer sized by flat_len");

    shared::ipc::init_logging();
    let svc = RunServices::new(run.run_id(), cfg.transport_limits(), &format!("swap-{}", std::process::id()))?;
    let status = stream_subscriber(&svc.actor_status()?, 2)?;
    // The actor's status (history 1) tells the version in use; without it no actor runs.
    let t0 = Instant::now();
    let timeout = Duration::from_secs_f32(args.timeout);
    let mut current = None;
    while current.is_none() {
        while let Some(s) = status.receive().map_err(|e| IpcError::new("receive", "actor_status", e))? {
            current = Some(*s.user_header());
        }
        if current.is_none() {
            if t0.elapsed() > timeout {
                bail!("no actor is running in {} (no status within {} s)", run.root().display(), args.timeout);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    let before = current.expect("status received");
    let version = before.version.max(before.last_handled_version) + 1;

    let publisher = svc
        .weights()?
        .publisher_builder()
        .initial_max_slice_len(flat.len())
        .max_loaned_samples(1)
        .create()
        .map_err(|e| IpcError::new("create publisher", "weights", e))?;
    let mut s = publisher.loan_slice_uninit(flat.len()).map_err(|e| IpcError::new("loan", "weights", e))?.write_from_slice(&flat);
    *s.user_header_mut() = WeightsHeader {
        version,
        fingerprint: model.fingerprint(),
        n_floats: flat.len() as u64,
        source: weights_source::SWAP,
        _pad: 0,
        published_at_ns: now_ns(),
        origin: Text256::new(&args.checkpoint.display().to_string()),
    };
    s.send().map_err(|e| IpcError::new("send", "weights", e))?;
    svc.doorbell("actor")?.ring(event::WEIGHTS)?;

    // Wait for the verdict (polling the status at 20 Hz; this is a one-off command).
    loop {
        while let Some(s) = status.receive().map_err(|e| IpcError::new("receive", "actor_status", e))? {
            let st = *s.user_header();
            if st.last_handled_version == version && (st.accepted > before.accepted || st.refused > before.refused) {
                if st.last_refused != 0 {
                    bail!(
                        "the actor refused {}: {}; it keeps running policy version {}",
                        args.checkpoint.display(),
                        st.last_refusal.as_str(),
                        st.version
                    );
                }
                println!("swapped: the actor runs {} as policy version {version}", args.checkpoint.display());
                return Ok(());
            }
        }
        if t0.elapsed() > timeout {
            bail!("the actor did not take the weights within {} s", args.timeout);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}
