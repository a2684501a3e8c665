//! # liftrl-actor
//!
//! The actor process: one transformer forward pass per step batch gives every env of that
//! worker a chunk of k actions, their log-probability and the value of the observation.
//!
//! The loop, top to bottom:
//!
//! 1. sleep on the actor's inbox (workers ring it after sending a step batch, the learner and
//!    `liftrl swap` after publishing weights);
//! 2. before every inference batch, take the newest weights sample if there is one — check
//!    that it fits the model (fingerprint and size) and either swap it in or refuse it and keep
//!    the current policy; publish the outcome on `actor_status`. Weights therefore change
//!    *between* batches, never inside one, and are in use from the first batch after they
//!    arrive;
//! 3. answer each step batch whose policy-lag bound the current version meets: read its
//!    observations in place, write actions / log π / V straight into a loaned action sample,
//!    tag it with the policy version, send it to `actions/<w>` and ring the worker (and the
//!    learner, which reads the same sample). Batches that need a newer policy wait for it.
//!
//! One inference batch is one worker's step batch (all its E envs), read where the worker
//! wrote it. Stacking several workers' batches into one pass would mean copying their
//! observations into one buffer; at E = 64–128 envs a batch already runs the model's matmuls
//! near their best rate (`liftrl bench policy`), so the actor answers workers one by one, in
//! arrival order, and a worker's physics overlaps the others' inference.
//!
//! The actor depends on `shared` only.

#![warn(missing_docs)]

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::sample::Sample;
use rand::SeedableRng;
use shared::config::RunConfig;
use shared::ipc::payload::{
    now_ns, weights_source, ActionHeader, ActionLayout, ActorStatus, CpuLap, IterationMetrics, StepHeader, StepLayout, Text256,
    WeightsHeader,
};
use shared::ipc::{event, stream_publisher, stream_subscriber, Backpressure, Doorbell, Ipc, IpcError, RunServices};
use shared::nn::{ActMode, ActorCritic, InferWorkspace};
use shared::rundir::RunDir;

/// What the actor needs to start.
#[derive(Clone, Debug)]
pub struct ActorOptions {
    /// The run directory (its `config.toml` is the config).
    pub run: RunDir,
    /// The resolved config.
    pub config: RunConfig,
    /// Restarts of the actor before this process.
    pub incarnation: u32,
    /// Start from this checkpoint instead of waiting for the learner's weights (serve mode).
    pub checkpoint: Option<PathBuf>,
    /// No learner in this run: use the checkpoint, publish the serve metrics yourself.
    pub no_learner: bool,
    /// Act with the mean action instead of sampling ("without sampling").
    pub mean_action: bool,
}

/// Why the actor stopped working.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// Transport failure.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// The start-up checkpoint could not be used.
    #[error("actor: {0}")]
    Checkpoint(String),
    /// A pass failed (buffers that do not fit the model: a bug).
    #[error("actor: {0}")]
    Model(shared::nn::NnError),
    /// No weights arrived in time.
    #[error("actor: no policy weights arrived within {0} s (is the learner running?)")]
    NoWeights(u64),
}

type StepSample = Sample<Ipc, [f32], StepHeader>;

/// Totals printed when the actor stops.
#[derive(Clone, Copy, Debug, Default)]
pub struct ActorSummary {
    /// Inference batches answered.
    pub batches: u64,
    /// Weights accepted.
    pub accepted: u64,
    /// Weights refused.
    pub refused: u64,
    /// Nanoseconds spent in inference.
    pub infer_ns: u64,
}

/// Serves inference until `stop` is set or a STOP arrives on the inbox.
pub fn run(opts: ActorOptions, stop: &AtomicBool) -> Result<ActorSummary, ActorError> {
    let cfg = &opts.config;
    let envs = cfg.pipeline.envs_per_worker;
    let k = cfg.model.chunk_len;
    let workers = cfg.pipeline.workers;
    let step_layout = StepLayout::new(envs);
    let action_layout = ActionLayout::new(envs, k);

    shared::ipc::init_logging();
    let svc = RunServices::new(opts.run.run_id(), cfg.transport_limits(), "actor")?;
    let inbox = svc.inbox("actor")?;
    let weights_sub = stream_subscriber(&svc.weights()?, 2)?;
    let status_pub = shared::ipc::status_publisher(&svc.actor_status()?)?;
    let steps_sub = stream_subscriber(&svc.steps()?, 2)?;
    let bp = Backpressure { stop: std::sync::Arc::new(AtomicBool::new(false)), ..Default::default() };
    let mut action_pubs: Vec<Publisher<Ipc, [f32], ActionHeader>> = Vec::with_capacity(workers);
    let mut worker_bells: Vec<Doorbell> = Vec::with_capacity(workers);
    for w in 0..workers {
        action_pubs.push(stream_publisher(&svc.actions(w)?, action_layout.len(), &bp)?);
        worker_bells.push(svc.doorbell(&format!("worker/{w}"))?);
    }
    let learner_bell = if opts.no_learner { None } else { Some(svc.doorbell("learner")?) };
    let launcher_bell = svc.doorbell("launcher")?;
    let metrics_pub = if opts.no_learner {
        Some(
            svc.metrics()?
                .publisher_builder()
                .initial_max_slice_len(1)
                .create()
                .map_err(|e| IpcError::new("create publisher", "metrics", e))?,
        )
    } else {
        None
    };

    // The model: from a checkpoint (serve) or fresh, to be overwritten by the learner's weights.
    let mut model = match &opts.checkpoint {
        Some(path) => shared::nn::checkpoint::load_model(path, Some(&cfg.model)).map_err(|e| ActorError::Checkpoint(e.to_string()))?,
        None => ActorCritic::new(cfg.model.clone(), cfg.run.seed).map_err(|e| ActorError::Checkpoint(e.to_string()))?,
    };
    let mut ws = InferWorkspace::new(&model, envs);
    let mut status = ActorStatus { actor_incarnation: opts.incarnation, ..Default::default() };

    // Wait for the learner's first weights (a restarted actor gets the latest from the
    // service's history, which the learner hands over when told we are here).
    if opts.checkpoint.is_none() {
        let t0 = Instant::now();
        let mut last_ring = None::<Instant>;
        const WAIT: u64 = 120;
        loop {
            if stop.load(Ordering::Relaxed) {
                return Ok(ActorSummary::default());
            }
            if let Handled::Accepted = take_newest_weights(&weights_sub, &mut model, &mut status)? {
                break;
            }
            if t0.elapsed() > Duration::from_secs(WAIT) {
                return Err(ActorError::NoWeights(WAIT));
            }
            if let (Some(b), true) = (&learner_bell, last_ring.is_none_or(|t| t.elapsed() > Duration::from_secs(1))) {
                b.ring(event::ACTOR_READY)?;
                last_ring = Some(Instant::now());
            }
            inbox.wait(Duration::from_millis(100))?;
        }
    }
    publish_status(&status_pub, &status)?;
    launcher_bell.ring(event::ACTOR_READY)?;
    if opts.incarnation > 0 {
        for b in &worker_bells {
            b.ring(event::ACTOR_RESTARTED)?;
        }
    }
    eprintln!("actor: ready (incarnation {}, policy version {})", opts.incarnation, status.version);

    let mut pending: VecDeque<StepSample> = VecDeque::with_capacity(2 * workers + 2);
    let mut summary = ActorSummary::default();
    let mut cpu = CpuLap::start();
    let mut serve = ServeTally::default();
    loop {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let ev = inbox.wait(Duration::from_millis(100))?;
        if ev.has(event::STOP) {
            break;
        }
        // A late subscriber of the status (a `liftrl swap`) gets the latest one from history
        // once the publisher sees it.
        status_pub.update_connections().map_err(|e| IpcError::new("connect", "actor_status", e))?;
        if ev.has(event::WORKER_READY) {
            // A (re)started worker: connect to its publisher, then tell it we listen.
            steps_sub.update_connections().map_err(|e| IpcError::new("connect", "steps", e))?;
            for b in &worker_bells {
                b.ring(event::ACTOR_READY)?;
            }
        }
        while let Some(s) = steps_sub.receive().map_err(|e| IpcError::new("receive", "steps", e))? {
            pending.push_back(s);
        }
        // Answer every batch the current policy may answer, oldest first.
        let mut i = 0;
        while i < pending.len() {
            // Weights change only here, between two batches.
            swap_in(&weights_sub, &mut model, &mut status, &status_pub, &launcher_bell, &opts)?;
            if pending[i].user_header().min_version > status.version {
                i += 1;
                continue;
            }
            let step = pending.remove(i).expect("index in range");
            let h = *step.user_header();
            let w = h.worker as usize;
            if w >= workers || h.envs as usize != envs {
                eprintln!(
                    "actor: ignoring a step batch from worker {} with {} envs (expected < {workers} workers, {envs} envs)",
                    h.worker, h.envs
                );
                continue;
            }
            let received_at_ns = now_ns();
            let view = step_layout.view(step.payload());
            if metrics_pub.is_some() {
                serve.add(&view, h.env_steps);
            }
            let mut out = action_pubs[w].loan_slice(action_layout.len()).map_err(|e| IpcError::new("loan", "actions", e))?;
            let t0 = Instant::now();
            {
                let a = action_layout.view_mut(out.payload_mut());
                // The sampling noise of a batch depends only on (seed, worker, incarnation,
                // seq), not on the order batches arrive in: a run is reproducible.
                let mut rng = batch_rng(cfg.run.seed, &h);
                let mode = if opts.mean_action { ActMode::Mean } else { ActMode::Sample(&mut rng) };
                model.act(&mut ws, view.obs, mode, a.actions, a.logp, a.value).map_err(ActorError::Model)?;
            }
            let infer_ns = t0.elapsed().as_nanos() as u64;
            *out.user_header_mut() = ActionHeader {
                worker: h.worker,
                incarnation: h.incarnation,
                seq: h.seq,
                version: status.version,
                actor_incarnation: opts.incarnation,
                envs: envs as u32,
                chunk_len: k as u32,
                _pad: 0,
                received_at_ns,
                infer_ns,
                sent_at_ns: now_ns(),
                step_sent_at_ns: h.sent_at_ns,
                // act() computes in its own buffers and copies actions, log π and V into the
                // loaned sample: those bytes are the actor's copies on the per-step path.
                payload_copied_bytes: ws.take_copied_bytes(),
                cpu_ns: cpu.lap(),
            };
            drop(step);
            out.send().map_err(|e| IpcError::new("send", "actions", e))?;
            worker_bells[w].ring(event::ACTIONS)?;
            if let Some(b) = &learner_bell {
                b.ring(event::ACTIONS)?;
            }
            summary.batches += 1;
            summary.infer_ns += infer_ns;
            status.batches += 1;
        }
        // Weights may also arrive while no batch is pending (e.g. a swap into an idle run).
        swap_in(&weights_sub, &mut model, &mut status, &status_pub, &launcher_bell, &opts)?;
        if let Some(p) = &metrics_pub {
            if let Some(m) = serve.flush(status.version) {
                let mut s = p.loan_slice(0).map_err(|e| IpcError::new("loan", "metrics", e))?;
                *s.user_header_mut() = m;
                s.send().map_err(|e| IpcError::new("send", "metrics", e))?;
                launcher_bell.ring(event::METRICS)?;
            }
        }
    }
    bp.stop.store(true, Ordering::Relaxed);
    summary.accepted = status.accepted;
    summary.refused = status.refused;
    eprintln!(
        "actor: stopped after {} batches ({:.1} ms mean inference), {} weights accepted, {} refused",
        summary.batches,
        summary.infer_ns as f64 / 1e6 / summary.batches.max(1) as f64,
        summary.accepted,
        summary.refused
    );
    Ok(summary)
}

/// Handles waiting weights between two batches and publishes the outcome. In a serve run, an
/// accepted swap is also written to the run directory, so a restarted actor keeps it.
fn swap_in(
    sub: &Subscriber<Ipc, [f32], WeightsHeader>,
    model: &mut ActorCritic,
    status: &mut ActorStatus,
    status_pub: &Publisher<Ipc, [u8], ActorStatus>,
    launcher_bell: &Doorbell,
    opts: &ActorOptions,
) -> Result<(), ActorError> {
    let handled = take_newest_weights(sub, model, status)?;
    if matches!(handled, Handled::Nothing) {
        return Ok(());
    }
    if let (Handled::Accepted, true) = (&handled, opts.no_learner) {
        shared::nn::checkpoint::save(&serving_checkpoint(&opts.run), model, None).map_err(|e| ActorError::Checkpoint(e.to_string()))?;
    }
    publish_status(status_pub, status)?;
    launcher_bell.ring(event::STATUS)?;
    Ok(())
}

/// The generator of one batch's sampling noise.
fn batch_rng(seed: u64, h: &StepHeader) -> rand_pcg::Pcg64Mcg {
    let mut bytes = [0u8; 32];
    for (chunk, k) in bytes.chunks_exact_mut(8).zip([seed, u64::from(h.worker), u64::from(h.incarnation), h.seq]) {
        chunk.copy_from_slice(&k.to_le_bytes());
    }
    rand_pcg::Pcg64Mcg::seed_from_u64(shared::ipc::fnv1a(&bytes))
}

fn publish_status(p: &Publisher<Ipc, [u8], ActorStatus>, status: &ActorStatus) -> Result<(), IpcError> {
    let mut s = p.loan_slice(0).map_err(|e| IpcError::new("loan", "actor_status", e))?;
    *s.user_header_mut() = *status;
    s.send().map_err(|e| IpcError::new("send", "actor_status", e))?;
    Ok(())
}

/// Takes the newest waiting weights sample (older ones are superseded), swaps it into `model`
/// if it fits (`load_flat` checks fingerprint, size and finiteness and leaves the model
/// untouched otherwise), records the outcome in `status`.
fn take_newest_weights(
    sub: &Subscriber<Ipc, [f32], WeightsHeader>,
    model: &mut ActorCritic,
    status: &mut ActorStatus,
) -> Result<Handled, IpcError> {
    let mut newest = None;
    while let Some(s) = sub.receive().map_err(|e| IpcError::new("receive", "weights", e))? {
        newest = Some(s);
    }
    let Some(s) = newest else { return Ok(Handled::Nothing) };
    let h = *s.user_header();
    status.last_handled_version = h.version;
    match model.load_flat(h.fingerprint, s.payload()) {
        Err(e) => {
            let why = format!("weights v{} from {}: {e}", h.version, origin_name(&h));
            eprintln!("actor: refused {why}; keeping policy version {}", status.version);
            status.refused += 1;
            status.last_refused = 1;
            status.last_refusal = Text256::new(&why);
            Ok(Handled::Refused)
        }
        Ok(()) => {
            status.version = h.version;
            status.accepted += 1;
            status.last_refused = 0;
            Ok(Handled::Accepted)
        }
    }
}

/// Outcome of [`take_newest_weights`].
enum Handled {
    Nothing,
    Accepted,
    Refused,
}

/// Where a serve run keeps the policy a swap installed, so that a restarted actor resumes it.
pub fn serving_checkpoint(run: &RunDir) -> PathBuf {
    run.root().join("serving.safetensors")
}

/// The policy a restarted serve actor should load, if a swap installed one.
pub fn latest_serving_checkpoint(run: &RunDir) -> Option<PathBuf> {
    let p = serving_checkpoint(run);
    p.exists().then_some(p)
}

fn origin_name(h: &WeightsHeader) -> String {
    match h.source {
        weights_source::LEARNER => "the learner".into(),
        _ => h.origin.as_str().to_string(),
    }
}

/// Episode statistics of a serve run (no learner), published about once a second.
#[derive(Default)]
struct ServeTally {
    since: Option<Instant>,
    env_steps_total: u64,
    env_steps: u64,
    episodes: u64,
    ret: f64,
    success: u64,
    lifted: u64,
    windows: u64,
}

impl ServeTally {
    fn add(&mut self, v: &shared::ipc::payload::StepView<'_>, env_steps: u64) {
        self.since.get_or_insert_with(Instant::now);
        self.env_steps += env_steps;
        self.env_steps_total += env_steps;
        for e in 0..v.reward.len() {
            if v.terminated[e] > 0.5 || v.truncated[e] > 0.5 {
                self.episodes += 1;
                self.ret += f64::from(v.ep_return[e]);
                self.success += u64::from(v.ep_success[e] > 0.5);
                self.lifted += u64::from(v.ep_lifted[e] > 0.5);
            }
        }
    }

    fn flush(&mut self, version: u64) -> Option<IterationMetrics> {
        let since = self.since?;
        let dt = since.elapsed().as_secs_f64();
        if dt < 1.0 {
            return None;
        }
        self.windows += 1;
        let n = self.episodes as f64;
        let rate = |x: u64| if self.episodes > 0 { (x as f64 / n) as f32 } else { f32::NAN };
        let m = IterationMetrics {
            iteration: self.windows,
            env_steps: self.env_steps_total,
            env_steps_per_s: (self.env_steps as f64 / dt) as f32,
            mean_return: if self.episodes > 0 { (self.ret / n) as f32 } else { f32::NAN },
            success_rate: rate(self.success),
            lift_rate: rate(self.lifted),
            policy_version: version,
            ..Default::default()
        };
        *self = Self { env_steps_total: self.env_steps_total, windows: self.windows, since: Some(Instant::now()), ..Default::default() };
        Some(m)
    }
}
