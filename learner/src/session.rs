//! A learner's seat in a running pipeline: the services it subscribes and publishes, the
//! worker streams, the accounting of every segment, the episode statistics and the logs.
//!
//! Two learners sit in it: the Rust PPO loop ([`crate::runner`]) and an external learner (the
//! Python binding's `liftrl.attach`, for `liftrl train --learner external`). Both go through
//! the same steps each iteration:
//!
//! 1. [`Session::collect`] — receive step and action samples of every worker into its
//!    [`WorkerStream`] until each live worker has segment `i` complete. Segments older than
//!    `i` (a restarted worker re-collecting one we already have) are dropped and counted; a
//!    worker silent for `pipeline.worker_timeout_s` is left out of this iteration. Then the
//!    lag bound: policy lag = learner version − the version that produced each chunk; a
//!    segment whose lag exceeds `max_policy_lag` is dropped and counted.
//! 2. train on the segments, in place in shared memory, calling [`Session::pump`] now and
//!    then so the workers collecting the next segment never wait on the learner;
//! 3. drop the segments (the workers' memory is free again), [`Session::publish_weights`]
//!    with version `i + 1`, [`Session::record`] the metrics row (CSV, TensorBoard), save a
//!    checkpoint if one is due, and [`Session::publish_metrics`] to the launcher.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use shared::config::RunConfig;
use shared::ipc::payload::{
    now_ns, weights_source, ActionHeader, CpuLap, IterationMetrics, StepHeader, StepLayout, Text256, WeightsHeader,
};
use shared::ipc::{event, stream_subscriber, Doorbell, Inbox, Ipc, IpcError, RunServices};
use shared::layout::REWARD_TERMS;
use shared::rundir::RunDir;

use crate::metrics::{Fate, MetricsCsv, Row, SegmentLog, SegmentRow, StageSums};
use crate::ppo::UpdateStats;
use crate::rollout::{Pushed, Segment, WorkerStream};
use crate::runner::LearnerError;
use crate::tensorboard::EventWriter;

/// Where the learner starts: the counters of the checkpoint it continues from (zeros for a new
/// run).
#[derive(Clone, Copy, Debug, Default)]
pub struct Start {
    /// Iteration (= policy version) the learner starts at.
    pub iteration: u64,
    /// Env steps trained on before.
    pub env_steps: u64,
    /// Seconds of training before.
    pub wall_s: f64,
    /// Continuing a run from its checkpoint: rows logged after it are dropped.
    pub resumed: bool,
}

/// One iteration's segments, after the lag bound, and what they cost to make.
pub struct Collected {
    /// One complete segment per live worker, in worker order.
    pub segments: Vec<Segment>,
    /// Policy lag over their chunks.
    pub lag: Lag,
    /// Time every stage took producing them.
    pub stages: StageSums,
    /// Seconds the learner spent collecting.
    pub collect_s: f64,
}

/// What one wait of [`Session::poll_collect`] came to.
pub enum Poll {
    /// The iteration's segments.
    Ready(Collected),
    /// Not all workers delivered yet.
    Pending,
    /// The launcher asked the learner to stop.
    Stop,
}

/// The learner's side of a running pipeline (see the module docs).
pub struct Session {
    ports: Ports,
    streams: Vec<WorkerStream>,
    acc: Accounting,
    csv: MetricsCsv,
    /// By iteration and by whole seconds of training (none for `bench pipeline`).
    tb: Option<(EventWriter, EventWriter)>,
    ep: EpisodeTally,
    step_layout: StepLayout,
    lag_bound: u64,
    worker_timeout: Duration,
    /// Segments of the iteration being collected, by worker.
    got: Vec<Option<Segment>>,
    collect_started: Option<Instant>,
    env_steps_total: u64,
    wall_before: f64,
    wall0: Instant,
    last_iter_end_s: f64,
    cpu: CpuLap,
    cores: usize,
    segments_trained: u64,
}

impl Session {
    /// Opens the services, the logs (appending; on `start.resumed` the rows after the
    /// checkpoint are dropped first) and TensorBoard if `tensorboard`; weights of `weights_len`
    /// floats.
    pub fn open(run: &RunDir, cfg: &RunConfig, start: Start, weights_len: usize, tensorboard: bool) -> Result<Self, LearnerError> {
        if start.resumed {
            // Rows logged after that checkpoint belong to updates that were lost with it.
            let it = start.iteration;
            let metrics = crate::metrics::keep_rows(&run.metrics(), "iteration", |i| i <= it).map_err(|e| log_error(&run.metrics(), e))?;
            let segments =
                crate::metrics::keep_rows(&run.segments(), "iteration", |i| i < it).map_err(|e| log_error(&run.segments(), e))?;
            if metrics + segments > 0 {
                eprintln!("learner: dropped {metrics} metrics and {segments} segment rows logged after that checkpoint (their updates were not saved)");
            }
        }
        let ports = Ports::open(run, cfg, weights_len)?;
        let csv = MetricsCsv::open(&run.metrics()).map_err(|e| log_error(&run.metrics(), e))?;
        // TensorBoard: `tb/` by iteration, `tb/time/` by seconds of training (rsl_rl's `/time`
        // charts; their own folder, because a resumed file's session START drops later steps of
        // earlier files, and the two axes count different things).
        let tb_dir = run.tensorboard();
        let tb = if tensorboard {
            Some((
                // Steps after the checkpoint's were lost with the process that logged them.
                EventWriter::create(&tb_dir, start.resumed.then_some(start.iteration + 1)).map_err(|e| log_error(&tb_dir, e))?,
                // By whole seconds: the checkpoint's own second goes too (no orphan survives; up
                // to a second of valid points before the checkpoint may go with it).
                EventWriter::create(&tb_dir.join("time"), start.resumed.then_some(start.wall_s as u64))
                    .map_err(|e| log_error(&tb_dir.join("time"), e))?,
            ))
        } else {
            None
        };
        let t_len = cfg.segment_len();
        let workers = cfg.pipeline.workers;
        let log = SegmentLog::open(&run.segments(), start.iteration).map_err(|e| log_error(&run.segments(), e))?;
        Ok(Self {
            ports,
            streams: (0..workers).map(|w| WorkerStream::new(w, t_len)).collect(),
            acc: Accounting { lost_segments: 0, dropped_segments: 0, log, iteration: start.iteration, log_error: None },
            csv,
            tb,
            ep: EpisodeTally::new(),
            step_layout: StepLayout::new(cfg.pipeline.envs_per_worker),
            lag_bound: cfg.pipeline.lag_bound(),
            worker_timeout: Duration::from_secs_f32(cfg.pipeline.worker_timeout_s),
            got: (0..workers).map(|_| None).collect(),
            collect_started: None,
            env_steps_total: start.env_steps,
            wall_before: start.wall_s,
            wall0: Instant::now(),
            last_iter_end_s: 0.0,
            cpu: CpuLap::start(),
            cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
            segments_trained: 0,
        })
    }

    /// Tells the launcher the learner is up (after the first weights are published: the actor
    /// starts next and needs them).
    pub fn announce_ready(&self) -> Result<(), IpcError> {
        self.ports.launcher_bell.ring(event::LEARNER_READY)
    }

    /// Publishes weights `version` (the actor hot-swaps them; a late actor gets them from the
    /// service's history).
    pub fn publish_weights(&self, flat: &[f32], version: u64, fingerprint: u64) -> Result<(), IpcError> {
        self.ports.publish_weights(flat, version, fingerprint)
    }

    /// Receives whatever is waiting without blocking (between minibatches).
    pub fn pump(&mut self) -> Result<(), LearnerError> {
        self.ports.pump(&mut self.streams, Duration::ZERO, &mut self.acc)?;
        Ok(())
    }

    /// Collects segment `iteration` of every live worker (see the module docs); `None` when
    /// `stop` is set or the launcher asks the learner to stop.
    pub fn collect(&mut self, iteration: u64, stop: &AtomicBool) -> Result<Option<Collected>, LearnerError> {
        loop {
            if stop.load(Ordering::Relaxed) {
                return Ok(None);
            }
            match self.poll_collect(iteration, Duration::from_millis(100))? {
                Poll::Ready(c) => return Ok(Some(c)),
                Poll::Pending => {}
                Poll::Stop => return Ok(None),
            }
        }
    }

    /// One step of [`collect`](Self::collect): waits up to `wait` for samples, then takes what
    /// is complete. Segments whose lag exceeds the bound are dropped here; when that leaves
    /// nothing (every worker restarted, say) the collection starts again.
    pub fn poll_collect(&mut self, iteration: u64, wait: Duration) -> Result<Poll, LearnerError> {
        let t0 = *self.collect_started.get_or_insert_with(Instant::now);
        self.acc.iteration = iteration;
        if self.ports.pump(&mut self.streams, wait, &mut self.acc)? {
            return Ok(Poll::Stop);
        }
        let workers = self.streams.len();
        for (w, st) in self.streams.iter_mut().enumerate() {
            while self.got[w].is_none() {
                match st.ready() {
                    Some(idx) if idx < iteration => {
                        if let Some(seg) = st.take() {
                            self.acc.segment(&seg, Fate::Stale);
                        }
                    }
                    Some(idx) if idx == iteration => self.got[w] = st.take(),
                    _ => break,
                }
            }
        }
        let have = self.got.iter().filter(|g| g.is_some()).count();
        let silent = self
            .streams
            .iter()
            .enumerate()
            .filter(|(w, st)| self.got[*w].is_none() && st.last_seen.elapsed() > self.worker_timeout)
            .count();
        // A worker whose stream already starts past this segment lost it (a gap: samples lost in
        // a bridge to another host that died) and will not send it.
        let got = &self.got;
        let mut past = 0;
        for (w, st) in self.streams.iter_mut().enumerate() {
            if got[w].is_none() && st.first_segment().is_some_and(|s| s > iteration) {
                past += 1;
            }
        }
        if !(have == workers || (have > 0 && have + silent + past == workers)) {
            return Ok(Poll::Pending);
        }
        if silent > 0 && have < workers {
            eprintln!(
                "learner: iteration {iteration}: {silent} worker(s) silent for {} s, training without them",
                self.worker_timeout.as_secs()
            );
        }
        if past > 0 && have < workers {
            eprintln!("learner: iteration {iteration}: {past} worker(s) lost this segment and sent the next one; training without them");
        }
        let got: Vec<Segment> = self.got.iter_mut().filter_map(Option::take).collect();
        let (segments, lag) = bound_lag(got, iteration, self.lag_bound, &mut self.acc);
        self.acc.check()?;
        if segments.is_empty() {
            // Everything was too old (e.g. all workers restarted): collect again.
            return Ok(Poll::Pending);
        }
        self.collect_started = None;
        self.ep.next_iteration();
        let stages = tally(&segments, &self.step_layout, &mut self.ep);
        self.env_steps_total += self.ep.env_steps;
        self.segments_trained += segments.len() as u64;
        Ok(Poll::Ready(Collected { segments, lag, stages, collect_s: t0.elapsed().as_secs_f64() }))
    }

    /// Env steps so far, this iteration's included.
    pub fn env_steps(&self) -> u64 {
        self.env_steps_total
    }

    /// Seconds of training so far (before this learner started, plus since).
    pub fn wall_s(&self) -> f64 {
        self.wall_before + self.wall0.elapsed().as_secs_f64()
    }

    /// Segments lost to worker deaths so far.
    pub fn lost_segments(&self) -> u64 {
        self.acc.lost_segments
    }

    /// Segments dropped as too old so far.
    pub fn dropped_segments(&self) -> u64 {
        self.acc.dropped_segments
    }

    /// Segments handed to the learner so far.
    pub fn segments(&self) -> u64 {
        self.segments_trained
    }

    /// Writes the metrics row of the iteration that produced `version` (CSV, TensorBoard) and
    /// returns what to publish to the launcher once the checkpoint (if due) is saved.
    pub fn record(&mut self, version: u64, c: &IterationCost, stats: &UpdateStats) -> Result<IterationMetrics, LearnerError> {
        self.acc.check()?;
        let wall_s = self.wall0.elapsed().as_secs_f64();
        // Wall time since the previous iteration ended: with asynchronous collection the data
        // of this iteration was gathered while the previous update ran.
        let iter_s = (wall_s - self.last_iter_end_s).max(1e-9);
        self.last_iter_end_s = wall_s;
        let learner_cpu_s = self.cpu.lap() as f64 * 1e-9;
        let ep = &self.ep;
        // Seconds of training so far, the launches before a `--resume` included (like
        // `iteration` and `env_steps`; the checkpoint and TensorBoard's time axis count the same).
        let trained_s = self.wall_before + wall_s;
        let row = Row {
            iteration: version,
            env_steps: self.env_steps_total,
            wall_s: trained_s,
            env_steps_per_s: ep.env_steps as f64 / iter_s,
            collect_s: c.collect_s,
            update_s: c.update_s,
            stages: c.stages,
            episodes: ep.episodes,
            mean_return: ep.mean_return(),
            mean_length: ep.mean_length(),
            step_reward: ep.step_reward(),
            reward_terms: ep.reward_terms_per_step(),
            success_rate: ep.success_rate(),
            lift_rate: ep.lift_rate(),
            lag_min: c.lag.min,
            lag_mean: c.lag.mean,
            lag_max: c.lag.max,
            lost_segments: self.acc.lost_segments,
            dropped_segments: self.acc.dropped_segments,
            segments: self.segments_trained,
            update: *stats,
            policy_version: version,
            raise_rate: ep.raise_rate(),
            learner_cpu_s,
            cores: self.cores,
            iteration_env_steps: ep.env_steps,
        };
        self.csv.write(&row).map_err(|e| log_error(self.csv.path(), e))?;
        if let Some((by_iteration, by_time)) = &mut self.tb {
            by_iteration.scalars(version, &row.tensorboard_scalars()).map_err(|e| log_error(by_iteration.path(), e))?;
            by_time.scalars(trained_s as u64, &row.tensorboard_time_scalars()).map_err(|e| log_error(by_time.path(), e))?;
        }
        Ok(IterationMetrics {
            iteration: version,
            env_steps: self.env_steps_total,
            env_steps_per_s: row.env_steps_per_s as f32,
            bound_env_steps_per_s: row.bound_env_steps_per_s() as f32,
            mean_return: row.mean_return as f32,
            success_rate: row.success_rate as f32,
            lift_rate: row.lift_rate as f32,
            lag_min: c.lag.min as f32,
            lag_mean: c.lag.mean as f32,
            lag_max: c.lag.max as f32,
            lost_segments: self.acc.lost_segments,
            dropped_segments: self.acc.dropped_segments,
            policy_version: version,
            explained_variance: stats.explained_variance as f32,
            update_kl: stats.update_kl as f32,
        })
    }

    /// Sends the iteration's metrics to the launcher (its progress line).
    pub fn publish_metrics(&self, m: IterationMetrics) -> Result<(), IpcError> {
        self.ports.publish_metrics(m)
    }

    /// Tells the launcher this (external) learner finished: the run can stop.
    pub fn announce_done(&self) -> Result<(), IpcError> {
        self.ports.launcher_bell.ring(event::LEARNER_DONE)
    }
}

/// What an iteration's collection and update cost, for its metrics row.
#[derive(Clone, Copy, Debug)]
pub struct IterationCost {
    /// Seconds collecting.
    pub collect_s: f64,
    /// Seconds updating.
    pub update_s: f64,
    /// The policy lag of the data.
    pub lag: Lag,
    /// The stages' time producing the data.
    pub stages: StageSums,
}

impl Collected {
    /// The cost of this data, with the update's seconds.
    pub fn cost(&self, update_s: f64) -> IterationCost {
        IterationCost { collect_s: self.collect_s, update_s, lag: self.lag, stages: self.stages }
    }
}

/// The error for a log (metrics, segments, TensorBoard) at `path` that cannot be written.
pub(crate) fn log_error(path: &std::path::Path, source: std::io::Error) -> LearnerError {
    LearnerError::Metrics { path: path.to_path_buf(), source }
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
    fn open(run: &RunDir, cfg: &RunConfig, weights_len: usize) -> Result<Self, IpcError> {
        let svc = RunServices::new(run.run_id(), cfg.transport_limits(), "learner")?;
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
                if expected == got {
                    eprintln!("learner: worker {worker}: step {got} was lost on its way (its re-send arrived); stream reset");
                } else {
                    eprintln!("learner: worker {worker} skipped from seq {expected} to {got}; stream reset");
                }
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

/// Policy lag over the chunks trained on: learner version − producing version.
#[derive(Clone, Copy, Debug)]
pub struct Lag {
    /// Smallest.
    pub min: f64,
    /// Mean.
    pub mean: f64,
    /// Largest.
    pub max: f64,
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
        Self {
            window: std::collections::VecDeque::with_capacity(EPISODE_WINDOW),
            episodes: 0,
            env_steps: 0,
            reward: 0.0,
            reward_terms: [0.0; REWARD_TERMS.len()],
        }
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
