//! The learner process's loop: collect one segment per worker, train, publish, log, repeat.
//!
//! This file owns the plumbing (services, segment collection, the policy-lag bound, metrics,
//! checkpoints, stopping); the algorithm itself is [`crate::ppo`]. One iteration:
//!
//! 1. **collect** — receive step and action samples of every worker into its
//!    [`WorkerStream`] until each live worker has segment `i` complete. Segments older than
//!    `i` (a restarted worker re-collecting one we already have) are dropped and counted; a
//!    worker silent for `pipeline.worker_timeout_s` is left out of this iteration.
//! 2. **check lag** — policy lag = learner version − the version that produced each chunk;
//!    a segment whose lag exceeds `max_policy_lag` is dropped and counted.
//! 3. **update** — PPO on the segments, in place in shared memory; between minibatches the
//!    learner keeps receiving, so the workers collecting the next segment never wait on it.
//! 4. **publish** — the new weights (version `i + 1`) to the actor; metrics to the launcher
//!    and the CSV; a checkpoint every `run.checkpoint_every` (and `run.record_every`)
//!    iterations.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use shared::config::RunConfig;
use shared::layout::REWARD_TERMS;
use shared::ipc::payload::{now_ns, weights_source, CpuLap, ActionHeader, IterationMetrics, StepHeader, StepLayout, Text256, WeightsHeader};
use shared::ipc::{event, stream_subscriber, Doorbell, Inbox, Ipc, IpcError, RunServices};
use shared::rundir::RunDir;

use crate::metrics::{Fate, MetricsCsv, Row, SegmentLog, SegmentRow, StageSums};
use crate::ppo::{Ppo, PpoError, UpdateStats};
use crate::rollout::{Pushed, Segment, WorkerStream};
use crate::tensorboard::EventWriter;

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

/// The learner's ports.
struct Ports {
    /// Keeps the node (and with it every port) alive.
    _svc: RunServices,
    inbox: Inbox,
    steps: Subscriber<Ipc, [f32], StepHeader>,
    actions: Vec<Subscriber<Ipc, [f32], ActionHeader>>,
    weights: Publisher<Ipc, [f32], WeightsHeader>,
    metrics: Publisher<Ipc, [u8], IterationMetrics>,
    actor_bell: Doorbell,
    launcher_bell: Doorbell,
    worker_bells: Vec<Doorbell>,
}

impl Ports {
    fn open(opts: &LearnerOptions, weights_len: usize) -> Result<Self, IpcError> {
        let cfg = &opts.config;
        let svc = RunServices::new(opts.run.run_id(), cfg.transport_limits(), "learner")?;
        let buffer = cfg.transport_limits().stream_buffer();
        let inbox = svc.inbox("learner")?;
        let steps = stream_subscriber(&svc.steps()?, buffer)?;
        let mut actions = Vec::new();
        let mut worker_bells = Vec::new();
        for w in 0..cfg.pipeline.workers {
            actions.push(stream_subscriber(&svc.actions(w)?, buffer)?);
            worker_bells.push(svc.doorbell(&format!("worker/{w}"))?);
        }
        let weights = svc
            .weights()?
            .publisher_builder()
            .initial_max_slice_len(weights_len)
            .max_loaned_samples(1)
            .create()
            .map_err(|e| IpcError::new("create publisher", "weights", e))?;
        let metrics = svc
            .metrics()?
            .publisher_builder()
            .initial_max_slice_len(1)
            .create()
            .map_err(|e| IpcError::new("create publisher", "metrics", e))?;
        let actor_bell = svc.doorbell("actor")?;
        let launcher_bell = svc.doorbell("launcher")?;
        Ok(Self { _svc: svc, inbox, steps, actions, weights, metrics, actor_bell, launcher_bell, worker_bells })
    }

    /// Handles the inbox's control events and moves every waiting sample into the streams.
    /// Returns true if a STOP arrived.
    fn pump(&self, streams: &mut [WorkerStream], wait: Duration, acc: &mut Accounting) -> Result<bool, IpcError> {
        let ev = if wait.is_zero() { self.inbox.poll()? } else { self.inbox.wait(wait)? };
        // Late subscribers of the latest-only services get the newest sample from history.
        self.weights.update_connections().map_err(|e| IpcError::new("connect", "weights", e))?;
        self.metrics.update_connections().map_err(|e| IpcError::new("connect", "metrics", e))?;
        if ev.has(event::WORKER_READY) {
            // A (re)started worker: connect to its publisher and tell it we listen.
            self.steps.update_connections().map_err(|e| IpcError::new("connect", "steps", e))?;
            for a in &self.actions {
                a.update_connections().map_err(|e| IpcError::new("connect", "actions", e))?;
            }
            for b in &self.worker_bells {
                b.ring(event::LEARNER_READY)?;
            }
        }
        if ev.has(event::ACTOR_READY) {
            // A (re)started actor: hand it the latest weights (history) and connect to its
            // action publishers.
            self.weights.update_connections().map_err(|e| IpcError::new("connect", "weights", e))?;
            for a in &self.actions {
                a.update_connections().map_err(|e| IpcError::new("connect", "actions", e))?;
            }
            self.actor_bell.ring(event::WEIGHTS)?;
        }
        while let Some(s) = self.steps.receive().map_err(|e| IpcError::new("receive", "steps", e))? {
            let w = s.user_header().worker as usize;
            if let Some(st) = streams.get_mut(w) {
                acc.note(w, st.push_step(s));
            }
        }
        for (w, sub) in self.actions.iter().enumerate() {
            while let Some(a) = sub.receive().map_err(|e| IpcError::new("receive", "actions", e))? {
                acc.note(w, streams[w].push_action(a));
            }
        }
        Ok(ev.has(event::STOP))
    }

    fn publish_weights(&self, flat: &[f32], version: u64, fingerprint: u64) -> Result<(), IpcError> {
        let mut s = self.weights.loan_slice_uninit(flat.len()).map_err(|e| IpcError::new("loan", "weights", e))?.write_from_slice(flat);
        *s.user_header_mut() = WeightsHeader {
            version,
            fingerprint,
            n_floats: flat.len() as u64,
            source: weights_source::LEARNER,
            _pad: 0,
            published_at_ns: now_ns(),
            origin: Text256::new("learner"),
        };
        s.send().map_err(|e| IpcError::new("send", "weights", e))?;
        self.actor_bell.ring(event::WEIGHTS)
    }

    fn publish_metrics(&self, m: IterationMetrics) -> Result<(), IpcError> {
        let mut s = self.metrics.loan_slice(0).map_err(|e| IpcError::new("loan", "metrics", e))?;
        *s.user_header_mut() = m;
        s.send().map_err(|e| IpcError::new("send", "metrics", e))?;
        self.launcher_bell.ring(event::METRICS)
    }
}

/// Counters of what the streams reported, and the segment log.
struct Accounting {
    lost_segments: u64,
    dropped_segments: u64,
    log: SegmentLog,
    /// Iteration being collected (for the log).
    iteration: u64,
    /// First write error of the log (reported at the end of the iteration).
    log_error: Option<std::io::Error>,
}

impl Accounting {
    fn note(&mut self, worker: usize, p: Pushed) {
        match p {
            Pushed::Restarted { lost: Some((incarnation, segment)) } => {
                eprintln!("learner: worker {worker} restarted; segment {segment} of incarnation {incarnation} is lost");
                self.lost_segments += 1;
                let row = SegmentRow { iteration: self.iteration, worker, incarnation, segment, ..Default::default() };
                self.log(&row, Fate::Lost);
            }
            Pushed::Gap { expected, got } => {
                eprintln!("learner: worker {worker} skipped from seq {expected} to {got}; stream reset");
                self.lost_segments += 1;
            }
            Pushed::Restarted { lost: None } | Pushed::Appended | Pushed::Stale => {}
        }
    }

    fn log(&mut self, row: &SegmentRow, fate: Fate) {
        if let Err(e) = self.log.write(row, fate) {
            self.log_error.get_or_insert(e);
        }
    }

    fn segment(&mut self, seg: &Segment, fate: Fate) {
        let row = SegmentRow {
            iteration: self.iteration,
            worker: seg.worker,
            incarnation: seg.steps[0].user_header().incarnation,
            segment: seg.index,
            first_seq: Some(seg.steps[0].user_header().seq),
            last_seq: seg.actions.last().map(|a| a.user_header().seq),
            versions: Some(seg.versions()),
        };
        match fate {
            Fate::Stale | Fate::TooOld => self.dropped_segments += 1,
            Fate::Trained | Fate::Lost => {}
        }
        self.log(&row, fate);
    }

    fn check(&mut self) -> Result<(), LearnerError> {
        match self.log_error.take() {
            Some(source) => Err(log_error(self.log.path(), source)),
            None => Ok(()),
        }
    }
}

/// Trains (or consumes) until the iterations are done, `stop` is set or a STOP arrives.
pub fn run(opts: LearnerOptions, stop: &AtomicBool) -> Result<LearnerSummary, LearnerError> {
    shared::ipc::init_logging();
    let cfg = &opts.config;
    let t_len = cfg.segment_len();
    let workers = cfg.pipeline.workers;
    let lag_bound = cfg.pipeline.lag_bound();

    let mut ppo = if opts.resume {
        let path = opts.run.latest_checkpoint().ok_or_else(|| PpoError::NoCheckpoint(opts.run.checkpoints()))?;
        let p = Ppo::resume(cfg, &path)?;
        eprintln!("learner: resumed from {} at iteration {}", path.display(), p.iteration());
        // Rows logged after that checkpoint belong to updates that were lost with it.
        let it = p.iteration();
        let metrics = crate::metrics::keep_rows(&opts.run.metrics(), "iteration", |i| i <= it).map_err(|e| log_error(&opts.run.metrics(), e))?;
        let segments = crate::metrics::keep_rows(&opts.run.segments(), "iteration", |i| i < it).map_err(|e| log_error(&opts.run.segments(), e))?;
        if metrics + segments > 0 {
            eprintln!("learner: dropped {metrics} metrics and {segments} segment rows logged after that checkpoint (their updates were not saved)");
        }
        p
    } else if let Some(init) = &opts.init {
        let p = Ppo::from_pretrained(cfg, init)?;
        eprintln!("learner: initialised from {}", init.display());
        p
    } else {
        Ppo::new(cfg)?
    };
    ppo.set_provenance(opts.provenance.clone());
    let flat_len = ppo.flat_len();
    let ports = Ports::open(&opts, flat_len)?;
    let mut flat = vec![0.0f32; flat_len];
    ppo.export_flat(&mut flat);
    ports.publish_weights(&flat, ppo.iteration(), ppo.fingerprint())?;
    let mut csv = MetricsCsv::open(&opts.run.metrics()).map_err(|e| log_error(&opts.run.metrics(), e))?;
    // TensorBoard: `tb/` by iteration, `tb/time/` by seconds of training (rsl_rl's `/time`
    // charts; their own folder, because a resumed file's session START drops later steps of
    // earlier files, and the two axes count different things).
    let tb_dir = opts.run.tensorboard();
    let mut tb = match opts.mode {
        LearnerMode::Train => Some((
            // Steps after the checkpoint's were lost with the process that logged them.
            EventWriter::create(&tb_dir, opts.resume.then(|| ppo.iteration() + 1)).map_err(|e| log_error(&tb_dir, e))?,
            // By whole seconds: the checkpoint's own second goes too (no orphan survives; up to a
            // second of valid points before the checkpoint may go with it).
            EventWriter::create(&tb_dir.join("time"), opts.resume.then(|| ppo.wall_s() as u64)).map_err(|e| log_error(&tb_dir.join("time"), e))?,
        )),
        LearnerMode::ConsumeOnly => None,
    };
    let wall_before = ppo.wall_s();
    ports.launcher_bell.ring(event::LEARNER_READY)?;
    eprintln!("learner: ready at iteration {} ({:?}, {} workers, segments of {t_len} chunk steps)", ppo.iteration(), opts.mode, workers);

    let mut streams: Vec<WorkerStream> = (0..workers).map(|w| WorkerStream::new(w, t_len)).collect();
    let segment_log =
        SegmentLog::open(&opts.run.segments(), ppo.iteration()).map_err(|e| log_error(&opts.run.segments(), e))?;
    let mut acc = Accounting { lost_segments: 0, dropped_segments: 0, log: segment_log, iteration: 0, log_error: None };
    let mut summary = LearnerSummary::default();
    let mut env_steps_total = ppo.env_steps();
    let wall0 = Instant::now();
    let mut cpu = CpuLap::start();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let worker_timeout = Duration::from_secs_f32(cfg.pipeline.worker_timeout_s);
    let step_layout = StepLayout::new(cfg.pipeline.envs_per_worker);
    let mut last_iter_end_s = 0.0f64;
    let mut ep = EpisodeTally::new();

    while ppo.iteration() < cfg.run.iterations {
        let iteration = ppo.iteration();
        acc.iteration = iteration;
        // 1. collect one segment `iteration` per live worker.
        let t_collect = Instant::now();
        let Some(got) = collect(&ports, &mut streams, &mut acc, iteration, worker_timeout, stop)? else {
            break; // asked to stop
        };
        let collect_s = t_collect.elapsed().as_secs_f64();

        // 2. the lag bound.
        let (segments, lag) = bound_lag(got, iteration, lag_bound, &mut acc);
        if segments.is_empty() {
            // Everything was too old (e.g. all workers restarted): collect again.
            continue;
        }
        ep.next_iteration();
        let stages = tally(&segments, &step_layout, &mut ep);
        env_steps_total += ep.env_steps;

        // 3. update, receiving between minibatches.
        let t_update = Instant::now();
        let mut pump_err = None;
        let stats = match opts.mode {
            LearnerMode::Train => ppo.update(segments.as_slice(), &mut || {
                if pump_err.is_none() {
                    if let Err(e) = ports.pump(&mut streams, Duration::ZERO, &mut acc) {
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
            return Err(e.into());
        }
        acc.check()?;
        let update_s = t_update.elapsed().as_secs_f64();
        summary.segments += segments.len() as u64;
        drop(segments); // release the samples: the workers' memory is free again

        // 4. publish, log, checkpoint.
        ppo.set_env_steps(env_steps_total);
        let version = ppo.iteration();
        ppo.export_flat(&mut flat);
        ports.publish_weights(&flat, version, ppo.fingerprint())?;
        let wall_s = wall0.elapsed().as_secs_f64();
        // Wall time since the previous iteration ended: with asynchronous collection the data
        // of this iteration was gathered while the previous update ran.
        let iter_s = (wall_s - last_iter_end_s).max(1e-9);
        last_iter_end_s = wall_s;
        let learner_cpu_s = cpu.lap() as f64 * 1e-9;
        let env_steps_iter = ep.env_steps;
        let row = Row {
            iteration: version,
            env_steps: env_steps_total,
            wall_s,
            env_steps_per_s: env_steps_iter as f64 / iter_s,
            collect_s,
            update_s,
            stages,
            episodes: ep.episodes,
            mean_return: ep.mean_return(),
            mean_length: ep.mean_length(),
            step_reward: ep.step_reward(),
            reward_terms: ep.reward_terms_per_step(),
            success_rate: ep.success_rate(),
            lift_rate: ep.lift_rate(),
            lag_min: lag.min,
            lag_mean: lag.mean,
            lag_max: lag.max,
            lost_segments: acc.lost_segments,
            dropped_segments: acc.dropped_segments,
            segments: summary.segments,
            update: stats,
            policy_version: version,
            raise_rate: ep.raise_rate(),
            learner_cpu_s,
            cores,
            iteration_env_steps: env_steps_iter,
        };
        csv.write(&row).map_err(|e| log_error(csv.path(), e))?;
        ppo.set_wall_s(wall_before + wall_s);
        if let Some((by_iteration, by_time)) = &mut tb {
            by_iteration.scalars(version, &row.tensorboard_scalars()).map_err(|e| log_error(by_iteration.path(), e))?;
            by_time.scalars(ppo.wall_s() as u64, &row.tensorboard_time_scalars()).map_err(|e| log_error(by_time.path(), e))?;
        }
        // The checkpoint comes before the metrics: a launcher that records an evaluation
        // episode when it sees iteration `version` finds its checkpoint on disk.
        let every = |n: u64| n > 0 && version.is_multiple_of(n);
        if opts.mode == LearnerMode::Train && (every(cfg.run.checkpoint_every) || every(cfg.run.record_every)) {
            save(&ppo, &opts.run, &opts.run.checkpoint(version))?;
        }
        ports.publish_metrics(IterationMetrics {
            iteration: version,
            env_steps: env_steps_total,
            env_steps_per_s: row.env_steps_per_s as f32,
            bound_env_steps_per_s: row.bound_env_steps_per_s() as f32,
            mean_return: row.mean_return as f32,
            success_rate: row.success_rate as f32,
            lift_rate: row.lift_rate as f32,
            lag_min: lag.min as f32,
            lag_mean: lag.mean as f32,
            lag_max: lag.max as f32,
            lost_segments: acc.lost_segments,
            dropped_segments: acc.dropped_segments,
            policy_version: version,
            explained_variance: stats.explained_variance as f32,
            update_kl: stats.update_kl as f32,
        })?;
    }

    summary.iteration = ppo.iteration();
    summary.lost_segments = acc.lost_segments;
    summary.dropped_segments = acc.dropped_segments;
    summary.finished = ppo.iteration() >= cfg.run.iterations;
    if opts.mode == LearnerMode::Train {
        let path = opts.run.final_checkpoint();
        save(&ppo, &opts.run, &path)?;
        eprintln!("learner: final checkpoint {} (iteration {})", path.display(), ppo.iteration());
    }
    Ok(summary)
}

/// The error for a log (metrics, segments, TensorBoard) at `path` that cannot be written.
fn log_error(path: &std::path::Path, source: std::io::Error) -> LearnerError {
    LearnerError::Metrics { path: path.to_path_buf(), source }
}

/// Writes a checkpoint; a failure names the newest checkpoint left and how to continue.
fn save(ppo: &Ppo, run: &RunDir, path: &std::path::Path) -> Result<(), LearnerError> {
    ppo.save(path).map_err(|cause| LearnerError::Save {
        cause: Box::new(cause),
        latest: run.latest_checkpoint().map_or("none (the run has to start again)".into(), |p| p.display().to_string()),
        run: run.root().display().to_string(),
    })
}

/// Stage 1: receives until every live worker delivered segment `iteration` (older segments
/// are dropped as stale; a worker silent for `timeout` is left out once the others delivered).
/// `None` when asked to stop.
fn collect(
    ports: &Ports,
    streams: &mut [WorkerStream],
    acc: &mut Accounting,
    iteration: u64,
    timeout: Duration,
    stop: &AtomicBool,
) -> Result<Option<Vec<Segment>>, IpcError> {
    let workers = streams.len();
    let mut got: Vec<Option<Segment>> = (0..workers).map(|_| None).collect();
    loop {
        if stop.load(Ordering::Relaxed) || ports.pump(streams, Duration::from_millis(100), acc)? {
            return Ok(None);
        }
        for (w, st) in streams.iter_mut().enumerate() {
            while got[w].is_none() {
                match st.ready() {
                    Some(idx) if idx < iteration => {
                        if let Some(seg) = st.take() {
                            acc.segment(&seg, Fate::Stale);
                        }
                    }
                    Some(idx) if idx == iteration => got[w] = st.take(),
                    _ => break,
                }
            }
        }
        let have = got.iter().filter(|g| g.is_some()).count();
        let silent = streams.iter().enumerate().filter(|(w, st)| got[*w].is_none() && st.last_seen.elapsed() > timeout).count();
        if have == workers || (have > 0 && have + silent == workers) {
            if silent > 0 && have < workers {
                eprintln!("learner: iteration {iteration}: {silent} worker(s) silent for {} s, training without them", timeout.as_secs());
            }
            return Ok(Some(got.into_iter().flatten().collect()));
        }
    }
}

/// Policy lag over the chunks trained on: learner version − producing version.
struct Lag {
    min: f64,
    mean: f64,
    max: f64,
}

/// Stage 2: drops (and logs) the segments whose oldest chunk is older than the bound; logs the
/// rest as trained and measures their lag.
fn bound_lag(got: Vec<Segment>, iteration: u64, bound: u64, acc: &mut Accounting) -> (Vec<Segment>, Lag) {
    let mut kept = Vec::with_capacity(got.len());
    let (mut min, mut max, mut sum, mut n) = (u64::MAX, 0u64, 0u64, 0u64);
    for seg in got {
        if iteration.saturating_sub(seg.versions().0) > bound {
            acc.segment(&seg, Fate::TooOld);
            continue;
        }
        acc.segment(&seg, Fate::Trained);
        for a in &seg.actions {
            let lag = iteration.saturating_sub(a.user_header().version);
            (min, max, sum, n) = (min.min(lag), max.max(lag), sum + lag, n + 1);
        }
        kept.push(seg);
    }
    let lag =
        if n > 0 { Lag { min: min as f64, mean: sum as f64 / n as f64, max: max as f64 } } else { Lag { min: 0.0, mean: 0.0, max: 0.0 } };
    (kept, lag)
}

/// The episodes that ended in the data (into `ep`) and the time every stage took producing it,
/// from the sample headers.
fn tally(segments: &[Segment], layout: &StepLayout, ep: &mut EpisodeTally) -> StageSums {
    let mut stages = StageSums::default();
    let s = |ns: u64| ns as f64 * 1e-9;
    for seg in segments {
        for step in &seg.steps[1..] {
            ep.add(&layout.view(step.payload()));
            let h = step.user_header();
            for (s, t) in ep.reward_terms.iter_mut().zip(h.reward_terms) {
                *s += t;
            }
            stages.sim_s += s(h.sim_ns);
            stages.wait_s += s(h.wait_ns);
            stages.transport_s += s(h.actions_received_at_ns.saturating_sub(h.actions_sent_at_ns));
            stages.payload_copied_bytes += h.payload_copied_bytes;
            stages.worker_cpu_s += s(h.cpu_ns);
        }
        for a in &seg.actions {
            let h = a.user_header();
            stages.infer_s += s(h.infer_ns);
            stages.transport_s += s(h.received_at_ns.saturating_sub(h.step_sent_at_ns));
            stages.payload_copied_bytes += h.payload_copied_bytes;
            stages.actor_cpu_s += s(h.cpu_ns);
        }
    }
    stages
}

/// Episode statistics over the last [`EPISODE_WINDOW`] finished episodes (rsl_rl's rolling
/// buffer: episodes end in bursts, so per-iteration means would be mostly empty), plus this
/// iteration's env steps and mean reward per control step.
struct EpisodeTally {
    window: std::collections::VecDeque<Ended>,
    /// Episodes finished in this iteration's data.
    episodes: u64,
    env_steps: u64,
    reward: f64,
    /// Each weighted reward term summed over this iteration's data (the step headers'
    /// `reward_terms`).
    reward_terms: [f64; REWARD_TERMS.len()],
}

/// One finished episode in the window.
struct Ended {
    ret: f32,
    length: f32,
    success: bool,
    lifted: bool,
    raised: bool,
}

/// Finished episodes the success rate, return and lift rate are averaged over.
const EPISODE_WINDOW: usize = 100;

impl EpisodeTally {
    fn new() -> Self {
        Self { window: std::collections::VecDeque::with_capacity(EPISODE_WINDOW), episodes: 0, env_steps: 0, reward: 0.0, reward_terms: [0.0; REWARD_TERMS.len()] }
    }

    /// Starts a new iteration (the window carries over).
    fn next_iteration(&mut self) {
        self.episodes = 0;
        self.env_steps = 0;
        self.reward = 0.0;
        self.reward_terms = [0.0; REWARD_TERMS.len()];
    }

    fn add(&mut self, v: &shared::ipc::payload::StepView<'_>) {
        for e in 0..v.reward.len() {
            self.env_steps += v.steps[e] as u64;
            self.reward += f64::from(v.reward[e]);
            if v.terminated[e] > 0.5 || v.truncated[e] > 0.5 {
                self.episodes += 1;
                if self.window.len() == EPISODE_WINDOW {
                    self.window.pop_front();
                }
                self.window.push_back(Ended {
                    ret: v.ep_return[e],
                    length: v.ep_length[e],
                    success: v.ep_success[e] > 0.5,
                    lifted: v.ep_lifted[e] > 0.5,
                    raised: v.ep_raised[e] > 0.5,
                });
            }
        }
    }

    fn mean(&self, f: impl Fn(&Ended) -> f64) -> f64 {
        if self.window.is_empty() {
            f64::NAN
        } else {
            self.window.iter().map(f).sum::<f64>() / self.window.len() as f64
        }
    }

    fn mean_return(&self) -> f64 {
        self.mean(|e| f64::from(e.ret))
    }

    /// Mean episode length in control steps.
    fn mean_length(&self) -> f64 {
        self.mean(|e| f64::from(e.length))
    }

    fn success_rate(&self) -> f64 {
        self.mean(|e| f64::from(u8::from(e.success)))
    }

    /// Held lifts (`env.lift_hold_steps` in a row).
    fn lift_rate(&self) -> f64 {
        self.mean(|e| f64::from(u8::from(e.lifted)))
    }

    /// Episodes whose cube rose above the lift height at some step (tosses included).
    fn raise_rate(&self) -> f64 {
        self.mean(|e| f64::from(u8::from(e.raised)))
    }

    /// Each weighted reward term per control step of this iteration's data, undiscounted
    /// (NaN without data).
    fn reward_terms_per_step(&self) -> [f64; REWARD_TERMS.len()] {
        self.reward_terms.map(|s| if self.env_steps == 0 { f64::NAN } else { s / self.env_steps as f64 })
    }

    /// Mean reward per control step of this iteration's data (the chunk rewards are
    /// discounted sums; with γ close to 1 this is close to the undiscounted mean).
    fn step_reward(&self) -> f64 {
        if self.env_steps == 0 {
            f64::NAN
        } else {
            self.reward / self.env_steps as f64
        }
    }
}
