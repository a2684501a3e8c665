//! An external learner (`liftrl train --learner external`): the algorithm lives elsewhere (a
//! Python process, through `liftrl.attach`), the rest is the Rust learner's.
//!
//! [`External`] sits in the same [`Session`] as the PPO loop — the same segment collection,
//! lag bound, accounting, metrics CSV, TensorBoard and progress line — and owns what the
//! algorithm would otherwise own: the current weights, the iteration (= policy version) and
//! env-step counters, and the checkpoints. Weights pushed from outside go through the same
//! checks the actor applies before a hot-swap (fingerprint, length, finiteness); refused
//! weights change nothing and the run goes on.
//!
//! Checkpoints are ordinary actor-critic checkpoints with the PPO counters and no optimiser
//! state (the external optimiser's state is its own): `eval`, `export`, `liftrl.Policy` read
//! them, `train --resume` (Rust or external learner) continues from them.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use shared::config::RunConfig;
use shared::ipc::{NodeLiveness, RunServices};
use shared::nn::checkpoint::{self, TrainState};
use shared::nn::{ActorCritic, WeightsError};
use shared::rundir::RunDir;

use crate::ppo::{Counters, PpoError, UpdateStats};
use crate::runner::{save_error, LearnerError};
use crate::session::{IterationCost, Poll, Session, Start};

/// Why pushed weights were refused.
#[derive(Debug, thiserror::Error)]
pub enum PushError {
    /// The checks the actor applies (fingerprint, length, finiteness).
    #[error(transparent)]
    Weights(#[from] WeightsError),
    /// `push` came before the iteration's data was collected.
    #[error("weights pushed before the segments of iteration {iteration} were collected: collect, train, then push")]
    NotCollected {
        /// The iteration waiting for its data.
        iteration: u64,
    },
    /// Publishing, logging or saving failed.
    #[error(transparent)]
    Learner(#[from] LearnerError),
}

/// A model's flat weights (parameters, then the normaliser's mean and variance).
fn flat_weights(model: &ActorCritic) -> Vec<f32> {
    let mut flat = vec![0.0; model.flat_len()];
    model.write_flat(&mut flat).expect("sized by flat_len");
    flat
}

/// The external learner's state in the pipeline (see the module docs).
pub struct External {
    session: Session,
    run: RunDir,
    cfg: RunConfig,
    model: ActorCritic,
    iteration: u64,
    /// The cost of the data collected for the current iteration and when it was collected
    /// (`None` until collected).
    collected: Option<(IterationCost, Instant)>,
    provenance: Option<String>,
}

impl External {
    /// Joins the run in `run`: starts from its latest checkpoint if it has one (a resumed run,
    /// or the iteration-0 checkpoint `train --learner external --init` writes), else from a
    /// fresh model seeded by `run.seed`; publishes those weights and tells the launcher the
    /// learner is up.
    pub fn open(run: &RunDir, provenance: Option<String>) -> Result<Self, LearnerError> {
        if !run.config().exists() {
            return Err(LearnerError::Usage(format!(
                "no launcher is running {} (it has no config.toml): start it with `liftrl train --learner external …`, then attach",
                run.root().display()
            )));
        }
        let cfg =
            RunConfig::load(&run.config()).map_err(|e| LearnerError::Usage(format!("run directory {}: {e:#}", run.root().display())))?;
        // Before this learner's node exists: is there a run to join, and no learner in it yet?
        let probe = RunServices::new(run.run_id(), cfg.transport_limits(), "attach")?;
        if probe.node_liveness("launcher") != NodeLiveness::Alive {
            return Err(LearnerError::Usage(format!(
                "no launcher is running {}: start it with `liftrl train --learner external …` (or `--resume {} --learner external`), then attach",
                run.root().display(),
                run.root().display()
            )));
        }
        if probe.node_liveness("learner") == NodeLiveness::Alive {
            return Err(LearnerError::Usage(format!(
                "a learner is already attached to {}; only one can train a run",
                run.root().display()
            )));
        }
        // `train --learner external` starts the actor only once a learner attached; an actor
        // without a learner is a `liftrl serve` run, which has nothing to train.
        if probe.node_liveness("actor") == NodeLiveness::Alive {
            return Err(LearnerError::Usage(format!(
                "{} is running an actor without a learner (a `liftrl serve` run?); a learner attaches to `liftrl train --learner external` runs",
                run.root().display()
            )));
        }
        drop(probe);
        // The model and counters `Ppo::resume` / `Ppo::new` would start from, without PPO's
        // optimiser and buffers.
        let latest = run.latest_checkpoint();
        let (model, counters) = match &latest {
            Some(path) => {
                let ck = checkpoint::load(path, Some(&cfg.model)).map_err(PpoError::from)?;
                let counters = Counters::read(ck.train.as_ref());
                (ck.model, counters)
            }
            None => (ActorCritic::new(cfg.model.clone(), cfg.run.seed).map_err(PpoError::from)?, Counters::default()),
        };
        let start = Start {
            iteration: counters.iteration,
            env_steps: counters.env_steps,
            wall_s: counters.wall_ms as f64 * 1e-3,
            resumed: latest.is_some(),
        };
        let session = Session::open(run, &cfg, start, model.flat_len(), true)?;
        session.publish_weights(&flat_weights(&model), start.iteration, model.fingerprint())?;
        session.announce_ready()?;
        match &latest {
            Some(p) => eprintln!("learner (external): resumed from {} at iteration {}", p.display(), start.iteration),
            None => eprintln!("learner (external): ready at iteration {}", start.iteration),
        }
        Ok(Self { session, run: run.clone(), cfg, model, iteration: start.iteration, collected: None, provenance })
    }

    /// The run's resolved config.
    pub fn config(&self) -> &RunConfig {
        &self.cfg
    }

    /// The model whose weights are published (its config, layout, fingerprint).
    pub fn model(&self) -> &ActorCritic {
        &self.model
    }

    /// The current weights, flat (parameters, then the normaliser's mean and variance).
    pub fn weights(&self) -> Vec<f32> {
        flat_weights(&self.model)
    }

    /// The iteration being collected (= the version of the weights the actor acts with).
    pub fn iteration(&self) -> u64 {
        self.iteration
    }

    /// Env steps collected so far.
    pub fn env_steps(&self) -> u64 {
        self.session.env_steps()
    }

    /// Whether the run's iterations are done.
    pub fn finished(&self) -> bool {
        self.iteration >= self.cfg.run.iterations
    }

    /// One wait of up to `wait` for the current iteration's segments (see
    /// [`Session::poll_collect`]). Collecting again before pushing is refused.
    pub fn poll_collect(&mut self, wait: Duration) -> Result<Poll, PushError> {
        if self.collected.is_some() {
            return Err(LearnerError::Usage(format!(
                "the segments of iteration {} were already collected: push the new weights before collecting again",
                self.iteration
            ))
            .into());
        }
        let p = self.session.poll_collect(self.iteration, wait)?;
        if let Poll::Ready(c) = &p {
            self.collected = Some((c.cost(0.0), Instant::now()));
        }
        Ok(p)
    }

    /// Receives what is waiting without blocking (call it during a long update so the workers
    /// collecting the next segment do not wait on the learner).
    pub fn pump(&mut self) -> Result<(), LearnerError> {
        self.session.pump()
    }

    /// Publishes the weights trained on the collected iteration as version `iteration + 1`:
    /// checked first (a refusal changes nothing), then published, logged (`stats` fills the
    /// update columns; the rest stay empty), checkpointed when due, reported to the launcher.
    pub fn push(&mut self, flat: &[f32], stats: &UpdateStats) -> Result<u64, PushError> {
        self.model.check_flat(self.model.fingerprint(), flat)?;
        let Some((mut cost, collected_at)) = self.collected else { return Err(PushError::NotCollected { iteration: self.iteration }) };
        cost.update_s = collected_at.elapsed().as_secs_f64();
        self.model.load_flat(self.model.fingerprint(), flat)?;
        self.iteration += 1;
        self.collected = None;
        let version = self.iteration;
        self.session.publish_weights(flat, version, self.model.fingerprint()).map_err(LearnerError::from)?;
        let metrics = self.session.record(version, &cost, stats)?;
        let every = |n: u64| n > 0 && version.is_multiple_of(n);
        if every(self.cfg.run.checkpoint_every) || every(self.cfg.run.record_every) {
            self.save(&self.run.checkpoint(version))?;
        }
        self.session.publish_metrics(metrics).map_err(LearnerError::from)?;
        Ok(version)
    }

    /// Saves the current weights as a checkpoint at `path` (atomically), with the counters.
    pub fn save(&self, path: &Path) -> Result<(), LearnerError> {
        let mut train = TrainState { provenance: self.provenance.clone(), ..Default::default() };
        let wall_ms = (self.session.wall_s() * 1e3) as u64;
        Counters { iteration: self.iteration, env_steps: self.session.env_steps(), wall_ms }.write(&mut train);
        checkpoint::save(path, &self.model, Some(&train)).map_err(|e| save_error(&self.run, e.into()))
    }

    /// Ends the learner's part: writes the final checkpoint and tells the launcher, which stops
    /// the run. Returns the checkpoint's path.
    pub fn close(&self) -> Result<PathBuf, LearnerError> {
        let path = self.run.final_checkpoint();
        self.save(&path)?;
        self.session.announce_done()?;
        eprintln!("learner (external): final checkpoint {} (iteration {})", path.display(), self.iteration);
        Ok(path)
    }
}
