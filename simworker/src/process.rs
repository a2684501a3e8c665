//! The simworker process: E envs of one worker slot, driven chunk by chunk by the actor.
//!
//! The loop, top to bottom:
//!
//! 1. **handshake** — announce the step publisher (WORKER_READY) and wait until the actor and
//!    the learner answered that they are connected to it; before that, a sample could be lost.
//! 2. **start** — the first segment is the policy version in use (from `actor_status`), so a
//!    restarted worker joins the iteration the learner is collecting; the curriculum counter
//!    follows the same number.
//! 3. **step** — send the observation (with the previous chunk's rewards) as a step sample,
//!    sleep until the actor's action sample for it arrives, play the k actions of every env
//!    open-loop (an episode that ends inside the chunk ends that env's chunk) reading them in
//!    place, the envs writing their outcome straight into the next loaned step sample
//!    ([`BatchEnv::step_chunk_into`]), repeat. A restarted actor gets the current observation
//!    again.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::port::update_connections::UpdateConnections;
use shared::config::RunConfig;
use shared::ipc::payload::{now_ns, ActionLayout, CpuLap, StepHeader, StepLayout};
use shared::ipc::{event, stream_publisher, stream_subscriber, Backpressure, IpcError, RunServices};
use shared::rundir::RunDir;

use crate::batch::BatchEnv;
use crate::error::EnvError;

/// What a simworker needs to start.
#[derive(Clone, Debug)]
pub struct WorkerOptions {
    /// The run directory.
    pub run: RunDir,
    /// The resolved config.
    pub config: RunConfig,
    /// Worker slot.
    pub worker: usize,
    /// Restarts of this slot before this process.
    pub incarnation: u32,
    /// No learner in this run (serve): no lag bound, no learner handshake.
    pub no_learner: bool,
}

/// Why a simworker stopped working.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// Transport failure.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// The envs could not be built.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The thread pool could not be built.
    #[error("simworker: cannot start its threads: {0}")]
    Threads(String),
    /// The consumers never answered the handshake.
    #[error("simworker {worker}: the {missing} did not connect within {secs} s")]
    Handshake {
        /// Worker slot.
        worker: usize,
        /// Who is missing.
        missing: &'static str,
        /// How long we waited.
        secs: u64,
    },
}

/// Totals when the worker stops.
#[derive(Clone, Copy, Debug, Default)]
pub struct WorkerSummary {
    /// Chunks played (per env).
    pub chunks: u64,
    /// Control steps played, all envs.
    pub env_steps: u64,
    /// Nanoseconds in physics.
    pub sim_ns: u64,
    /// Nanoseconds waiting for actions.
    pub wait_ns: u64,
}

const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(120);
/// How long a starting worker waits for the actor's status (its policy version).
const STATUS_TIMEOUT: Duration = Duration::from_secs(30);

/// Runs worker slot `opts.worker` until `stop` is set or a STOP arrives.
///
/// The whole loop runs inside the worker's rayon pool, so stepping the envs does not hand work
/// to another thread and back on every chunk (two wake-ups, ~40 µs each here).
pub fn run(opts: WorkerOptions, stop: &AtomicBool) -> Result<WorkerSummary, WorkerError> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.config.pipeline.threads_per_worker)
        .build()
        .map_err(|e| WorkerError::Threads(e.to_string()))?;
    pool.install(|| run_in_pool(opts, stop))
}

fn run_in_pool(opts: WorkerOptions, stop: &AtomicBool) -> Result<WorkerSummary, WorkerError> {
    let cfg = &opts.config;
    let w = opts.worker;
    let envs = cfg.pipeline.envs_per_worker;
    let k = cfg.model.chunk_len;
    let t_len = cfg.segment_len() as u32;
    let lag = cfg.pipeline.lag_bound();
    let gamma = cfg.ppo.gamma;
    let step_layout = StepLayout::new(envs);
    let action_layout = ActionLayout::new(envs, k);

    shared::ipc::init_logging();
    let svc = RunServices::new(opts.run.run_id(), cfg.transport_limits(), &format!("worker-{w}"))?;
    let inbox = svc.inbox(&format!("worker/{w}"))?;
    let bp = Backpressure::default();
    let steps_pub = stream_publisher(&svc.steps()?, step_layout.len(), &bp)?;
    let actions_sub = stream_subscriber(&svc.actions(w)?, 2)?;
    let status_sub = stream_subscriber(&svc.actor_status()?, 1)?;
    let actor_bell = svc.doorbell("actor")?;
    let learner_bell = if opts.no_learner { None } else { Some(svc.doorbell("learner")?) };

    // 1. handshake
    handshake(&inbox, &actor_bell, learner_bell.as_ref(), w, stop)?;
    // 2. start where the run is: the actor's policy version, from its status's history. The
    // history reaches this subscriber only once the actor has updated its connections, which
    // an ACTOR_READY rung for another worker does not promise, so wait for it (the actor
    // updates them on every wake-up, at least every 100 ms); a worker that started at 0 in a
    // run at iteration N would collect N stale segments before its data counted.
    let mut segment = None;
    let t0 = Instant::now();
    actor_bell.ring(event::WORKER_READY)?; // wake the actor now
    while segment.is_none() && t0.elapsed() < STATUS_TIMEOUT && !stop.load(Ordering::Relaxed) {
        while let Some(s) = status_sub.receive().map_err(|e| IpcError::new("receive", "actor_status", e))? {
            segment = Some(s.user_header().version);
        }
        if segment.is_none() {
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    let mut segment = segment.unwrap_or_else(|| {
        eprintln!("simworker {w}: no actor status within {} s; starting at segment 0", STATUS_TIMEOUT.as_secs());
        0
    });
    drop(status_sub);
    // The envs' randomness depends on where this process joins the run, so a restarted or
    // resumed worker does not replay the episodes its predecessor began with.
    let seed = shared::ipc::fnv1a(format!("{}/worker/{w}/{}/{segment}", cfg.run.seed, opts.incarnation).as_bytes());
    let mut env = BatchEnv::new(&cfg.env, envs, seed)?;
    if cfg.pipeline.spread_episode_ends {
        env.spread_episode_ends(seed);
    }
    if !opts.no_learner {
        env.set_common_step_counter(segment * cfg.ppo.steps_per_env as u64);
    }
    let mut step_in_segment = 0u32;
    let mut seq = 0u64;
    let min_version = |segment: u64| if opts.no_learner { 0 } else { segment.saturating_sub(lag) };

    // 3. step
    let mut summary = WorkerSummary::default();
    let mut header = StepHeader {
        worker: w as u32,
        incarnation: opts.incarnation,
        envs: envs as u32,
        chunk_len: k as u32,
        segment,
        min_version: min_version(segment),
        ..Default::default()
    };
    let mut sample = steps_pub.loan_slice(step_layout.len()).map_err(|e| IpcError::new("loan", "steps", e))?;
    env.observe_into(step_layout.view_mut(sample.payload_mut()).obs);
    let ring = |id| -> Result<(), IpcError> {
        actor_bell.ring(id)?;
        if let Some(b) = &learner_bell {
            b.ring(id)?;
        }
        Ok(())
    };
    let mut cpu = CpuLap::start();
    'outer: loop {
        header.cpu_ns = cpu.lap();
        header.sent_at_ns = now_ns();
        *sample.user_header_mut() = header;
        sample.send().map_err(|e| IpcError::new("send", "steps", e))?;
        ring(event::STEP)?;
        let sent = Instant::now();

        // Wait for the answer to `seq`.
        let actions = loop {
            if stop.load(Ordering::Relaxed) {
                break 'outer;
            }
            let ev = inbox.wait(Duration::from_millis(100))?;
            if ev.has(event::STOP) {
                break 'outer;
            }
            let mut answer = None;
            while let Some(a) = actions_sub.receive().map_err(|e| IpcError::new("receive", "actions", e))? {
                let h = a.user_header();
                if h.seq == seq && h.incarnation == opts.incarnation {
                    answer = Some(a);
                }
            }
            if let Some(a) = answer {
                break a;
            }
            if ev.has(event::ACTOR_RESTARTED) {
                // A restarted actor never saw our last sample: send the observation again.
                actions_sub.update_connections().map_err(|e| IpcError::new("connect", "actions", e))?;
                let mut again = steps_pub.loan_slice(step_layout.len()).map_err(|e| IpcError::new("loan", "steps", e))?;
                env.observe_into(step_layout.view_mut(again.payload_mut()).obs);
                *again.user_header_mut() =
                    StepHeader { resend: 1, has_reward: 0, reward_terms: Default::default(), sent_at_ns: now_ns(), ..header };
                again.send().map_err(|e| IpcError::new("send", "steps", e))?;
                ring(event::STEP)?;
            }
        };
        let received_at = now_ns();
        let wait_ns = sent.elapsed().as_nanos() as u64;

        // Play the chunk, writing the outcome straight into the next sample.
        sample = steps_pub.loan_slice(step_layout.len()).map_err(|e| IpcError::new("loan", "steps", e))?;
        let t0 = Instant::now();
        let env_steps =
            env.step_chunk_into(action_layout.view(actions.payload()).actions, k, gamma, step_layout.view_mut(sample.payload_mut()));
        let sim_ns = t0.elapsed().as_nanos() as u64;
        let actions_sent_at = actions.user_header().sent_at_ns;
        drop(actions);

        seq += 1;
        step_in_segment += 1;
        if step_in_segment == t_len {
            step_in_segment = 0;
            segment += 1;
        }
        header = StepHeader {
            seq,
            segment,
            step_in_segment,
            has_reward: 1,
            min_version: min_version(segment),
            env_steps,
            sim_ns,
            wait_ns,
            nonfinite_resets: env.bad_action_resets() + env.bad_state_resets(),
            actions_received_at_ns: received_at,
            actions_sent_at_ns: actions_sent_at,
            resend: 0,
            // The envs write the observation and the outcome straight into the loaned sample;
            // what they copy unchanged from their own state is counted here.
            payload_copied_bytes: env.take_copied_bytes(),
            reward_terms: env.chunk_reward_terms(),
            ..header
        };
        summary.chunks += 1;
        summary.env_steps += env_steps;
        summary.sim_ns += sim_ns;
        summary.wait_ns += wait_ns;
    }
    bp.stop.store(true, Ordering::Relaxed);
    eprintln!(
        "simworker {w}: stopped after {} chunks, {} env steps ({:.1} µs physics per env step, {:.0}% of the time waiting)",
        summary.chunks,
        summary.env_steps,
        summary.sim_ns as f64 / 1e3 / summary.env_steps.max(1) as f64,
        100.0 * summary.wait_ns as f64 / (summary.wait_ns + summary.sim_ns).max(1) as f64
    );
    Ok(summary)
}

/// Announces the step publisher and waits for the consumers' answers, announcing again every
/// second (a consumer may still be starting).
fn handshake(
    inbox: &shared::ipc::Inbox,
    actor: &shared::ipc::Doorbell,
    learner: Option<&shared::ipc::Doorbell>,
    worker: usize,
    stop: &AtomicBool,
) -> Result<(), WorkerError> {
    let (mut actor_ok, mut learner_ok) = (false, learner.is_none());
    let t0 = Instant::now();
    let mut last_ring = None::<Instant>;
    while !(actor_ok && learner_ok) {
        if stop.load(Ordering::Relaxed) {
            return Ok(());
        }
        if last_ring.is_none_or(|t| t.elapsed() > Duration::from_secs(1)) {
            actor.ring(event::WORKER_READY)?;
            if let Some(l) = learner {
                l.ring(event::WORKER_READY)?;
            }
            last_ring = Some(Instant::now());
        }
        let ev = inbox.wait(Duration::from_millis(100))?;
        actor_ok |= ev.has(event::ACTOR_READY);
        learner_ok |= ev.has(event::LEARNER_READY);
        if t0.elapsed() > HANDSHAKE_TIMEOUT {
            let missing = if !actor_ok { "actor" } else { "learner" };
            return Err(WorkerError::Handshake { worker, missing, secs: HANDSHAKE_TIMEOUT.as_secs() });
        }
    }
    Ok(())
}
