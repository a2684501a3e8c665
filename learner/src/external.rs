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
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use shared::config::RunConfig;
use shared::ipc::{NodeLiveness, RunServices};
use shared::nn::checkpoint::{self, TrainState};
use shared::nn::{ActorCritic, WeightsError};
use shared::rundir::RunDir;

use crate::ppo::{Ppo, PpoError, UpdateStats};
use crate::runner::LearnerError;
use crate::session::{Collected, Poll, Session, Start};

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

/// The external learner's state in the pipeline (see the module docs).
pub struct External {
    session: Session,
    run: RunDir,
    cfg: RunConfig,
    model: ActorCritic,
    iteration: u64,
    /// The cost of the data collected for the current iteration (`None` until collected).
    collected: Option<crate::session::IterationCost>,
    collected_at: Option<std::time::Instant>,
    provenance: Option<String>,
    flat: Vec<f32>,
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
        let cfg = RunConfig::load(&run.config()).map_err(|e| LearnerError::Usage(format!("run directory {}: {e:#}", run.root().display())))?;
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
            return Err(LearnerError::Usage(format!("a learner is already attached to {}; only one can train a run", run.root().display())));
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
        let latest = run.latest_checkpoint();
        let ppo = match &latest {
            Some(path) => Ppo::resume(&cfg, path)?,
            None => Ppo::new(&cfg)?,
        };
        let start = Start { iteration: ppo.iteration(), env_steps: ppo.env_steps(), wall_s: ppo.wall_s(), resumed: latest.is_some() };
        let session = Session::open(run, &cfg, start, ppo.flat_len(), true)?;
        let model = ppo.model().clone();
        let mut flat = vec![0.0; model.flat_len()];
        model.write_flat(&mut flat).expect("sized by flat_len");
        session.publish_weights(&flat, start.iteration, model.fingerprint())?;
        session.announce_ready()?;
        match &latest {
            Some(p) => eprintln!("learner (external): resumed from {} at iteration {}", p.display(), start.iteration),
            None => eprintln!("learner (external): ready at iteration {}", start.iteration),
        }
        Ok(Self { session, run: run.clone(), cfg, model, iteration: start.iteration, collected: None, collected_at: None, provenance, flat })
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
    pub fn weights(&self) -> &[f32] {
        &self.flat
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
            self.note_collected(c);
        }
        Ok(p)
    }

    /// [`poll_collect`](Self::poll_collect) until the segments are there; `None` on a stop.
    pub fn collect(&mut self, stop: &AtomicBool) -> Result<Option<Collected>, PushError> {
        if self.collected.is_some() {
            return self.poll_collect(Duration::ZERO).map(|_| None);
        }
        let c = self.session.collect(self.iteration, stop)?;
        if let Some(c) = &c {
            self.note_collected(c);
        }
        Ok(c)
    }

    fn note_collected(&mut self, c: &Collected) {
        self.collected = Some(c.cost(0.0));
        self.collected_at = Some(std::time::Instant::now());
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
        let Some(mut cost) = self.collected else { return Err(PushError::NotCollected { iteration: self.iteration }) };
        cost.update_s = self.collected_at.map_or(0.0, |t| t.elapsed().as_secs_f64());
        self.model.load_flat(self.model.fingerprint(), flat)?;
        self.flat.copy_from_slice(flat);
        self.iteration += 1;
        self.collected = None;
        let version = self.iteration;
        self.session.publish_weights(&self.flat, version, self.model.fingerprint()).map_err(LearnerError::from)?;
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
        train.counters.insert(crate::ppo::COUNTER_ITERATION.into(), self.iteration);
        train.counters.insert(crate::ppo::COUNTER_ENV_STEPS.into(), self.session.env_steps());
        train.counters.insert(crate::ppo::COUNTER_WALL_MS.into(), (self.session.wall_s() * 1e3) as u64);
        checkpoint::save(path, &self.model, Some(&train)).map_err(|e| LearnerError::Save {
            cause: Box::new(PpoError::from(e)),
            latest: self.run.latest_checkpoint().map_or("none (the run has to start again)".into(), |p| p.display().to_string()),
            run: self.run.root().display().to_string(),
        })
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
