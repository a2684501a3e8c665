//! The learner process's loop: collect one segment per worker, train, publish, log, repeat.
//!
//! The plumbing (services, segment collection, the policy-lag bound, metrics) is
//! [`crate::session`]; the algorithm is [`crate::ppo`]; this file is the loop between them,
//! with the checkpoints and the stop. One iteration:
//!
//! 1. **collect** — one complete segment per live worker, within the lag bound
//!    ([`Session::collect`]).
//! 2. **update** — PPO on the segments, in place in shared memory; between minibatches the
//!    learner keeps receiving, so the workers collecting the next segment never wait on it.
//! 3. **publish** — the new weights (version `i + 1`) to the actor; metrics to the launcher
//!    and the CSV; a checkpoint every `run.checkpoint_every` (and `run.record_every`)
//!    iterations.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use shared::config::RunConfig;
use shared::ipc::IpcError;
use shared::rundir::RunDir;

use crate::ppo::{Ppo, PpoError, UpdateStats};
use crate::session::{Session, Start};

/// What the learner does with the segments.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LearnerMode {
    /// PPO updates (`liftrl train`).
    Train,
    /// Receive and account for segments, publish a new version per iteration without changing
    /// the weights (`liftrl bench pipeline`: the transport and the hot-swap path at full rate).
    ConsumeOnly,
}

/// What the learner needs to start.
#[derive(Clone, Debug)]
pub struct LearnerOptions {
    /// The run directory.
    pub run: RunDir,
    /// The resolved config.
    pub config: RunConfig,
    /// Continue from the run's latest checkpoint.
    pub resume: bool,
    /// Initialise from this (pretrained) checkpoint.
    pub init: Option<PathBuf>,
    /// Train or only consume.
    pub mode: LearnerMode,
    /// Where the checkpoints come from (JSON, `liftrl.provenance` in their metadata).
    pub provenance: Option<String>,
}

/// Why the learner stopped working.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// Transport failure.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// The algorithm failed (checkpoint, NaN, …).
    #[error(transparent)]
    Ppo(#[from] PpoError),
    /// A checkpoint could not be written (a full or read-only disk): the run stops, and the
    /// previous checkpoints are intact (writes are atomic).
    #[error("learner: cannot save {cause}. The run stops here; the last complete checkpoint is {latest}. Make room and continue with `liftrl train --resume {run}`")]
    Save {
        /// What failed (it names the checkpoint).
        cause: Box<PpoError>,
        /// The newest checkpoint on disk (described for the message).
        latest: String,
        /// The run directory.
        run: String,
    },
    /// The learner was used the wrong way (an external learner's call out of order, a run
    /// directory without a config).
    #[error("{0}")]
    Usage(String),
    /// The metrics file could not be written.
    #[error("learner: cannot write {path}: {source}")]
    Metrics {
        /// The CSV.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// Totals when the learner stops.
#[derive(Clone, Copy, Debug, Default)]
pub struct LearnerSummary {
    /// Iteration reached.
    pub iteration: u64,
    /// Segments trained on.
    pub segments: u64,
    /// Segments lost to worker deaths.
    pub lost_segments: u64,
    /// Segments dropped as too old.
    pub dropped_segments: u64,
    /// Why it stopped: `true` = all iterations done, `false` = asked to stop.
    pub finished: bool,
}

/// Trains (or consumes) until the iterations are done, `stop` is set or a STOP arrives.
pub fn run(opts: LearnerOptions, stop: &AtomicBool) -> Result<LearnerSummary, LearnerError> {
    shared::ipc::init_logging();
    let cfg = &opts.config;
    let mut ppo = if opts.resume {
        let path = opts.run.latest_checkpoint().ok_or_else(|| PpoError::NoCheckpoint(opts.run.checkpoints()))?;
        let p = Ppo::resume(cfg, &path)?;
        eprintln!("learner: resumed from {} at iteration {}", path.display(), p.iteration());
        p
    } else if let Some(init) = &opts.init {
        let p = Ppo::from_pretrained(cfg, init)?;
        eprintln!("learner: initialised from {}", init.display());
        p
    } else {
        Ppo::new(cfg)?
    };
    ppo.set_provenance(opts.provenance.clone());
    let start = Start { iteration: ppo.iteration(), env_steps: ppo.env_steps(), wall_s: ppo.wall_s(), resumed: opts.resume };
    let mut session = Session::open(&opts.run, cfg, start, ppo.flat_len(), opts.mode == LearnerMode::Train)?;
    let mut flat = vec![0.0f32; ppo.flat_len()];
    ppo.export_flat(&mut flat);
    session.publish_weights(&flat, ppo.iteration(), ppo.fingerprint())?;
    session.announce_ready()?;
    eprintln!(
        "learner: ready at iteration {} ({:?}, {} workers, segments of {} chunk steps)",
        ppo.iteration(),
        opts.mode,
        cfg.pipeline.workers,
        cfg.segment_len()
    );

    while ppo.iteration() < cfg.run.iterations {
        // 1. collect one segment `iteration` per live worker, within the lag bound.
        let Some(data) = session.collect(ppo.iteration(), stop)? else {
            break; // asked to stop
        };

        // 2. update, receiving between minibatches.
        let t_update = Instant::now();
        let mut pump_err = None;
        let stats = match opts.mode {
            LearnerMode::Train => ppo.update(data.segments.as_slice(), &mut || {
                if pump_err.is_none() {
                    if let Err(e) = session.pump() {
                        pump_err = Some(e);
                    }
                }
            })?,
            LearnerMode::ConsumeOnly => {
                ppo.advance_without_update();
                UpdateStats::default()
            }
        };
        if let Some(e) = pump_err {
            return Err(e);
        }
        let cost = data.cost(t_update.elapsed().as_secs_f64());
        drop(data); // release the samples: the workers' memory is free again

        // 3. publish, log, checkpoint.
        ppo.set_env_steps(session.env_steps());
        let version = ppo.iteration();
        ppo.export_flat(&mut flat);
        session.publish_weights(&flat, version, ppo.fingerprint())?;
        let metrics = session.record(version, &cost, &stats)?;
        ppo.set_wall_s(session.wall_s());
        // The checkpoint comes before the metrics: a launcher that records an evaluation
        // episode when it sees iteration `version` finds its checkpoint on disk.
        let every = |n: u64| n > 0 && version.is_multiple_of(n);
        if opts.mode == LearnerMode::Train && (every(cfg.run.checkpoint_every) || every(cfg.run.record_every)) {
            save(&ppo, &opts.run, &opts.run.checkpoint(version))?;
        }
        session.publish_metrics(metrics)?;
    }

    let summary = LearnerSummary {
        iteration: ppo.iteration(),
        segments: session.segments(),
        lost_segments: session.lost_segments(),
        dropped_segments: session.dropped_segments(),
        finished: ppo.iteration() >= cfg.run.iterations,
    };
    if opts.mode == LearnerMode::Train {
        let path = opts.run.final_checkpoint();
        save(&ppo, &opts.run, &path)?;
        eprintln!("learner: final checkpoint {} (iteration {})", path.display(), ppo.iteration());
    }
    Ok(summary)
}

/// Writes a checkpoint; a failure names the newest checkpoint left and how to continue.
fn save(ppo: &Ppo, run: &RunDir, path: &std::path::Path) -> Result<(), LearnerError> {
    ppo.save(path).map_err(|cause| save_error(run, cause))
}

/// A checkpoint of `run` that could not be saved, with the newest one left and how to continue.
pub(crate) fn save_error(run: &RunDir, cause: PpoError) -> LearnerError {
    LearnerError::Save {
        cause: Box::new(cause),
        latest: run.latest_checkpoint().map_or("none (the run has to start again)".into(), |p| p.display().to_string()),
        run: run.root().display().to_string(),
    }
}
