//! Bridge A, on the learner's host: the remote worker slots' stand-in.
//!
//! - `out-<w>` threads, one per remote slot `w`: own the inbox `worker/<w>`, subscribe
//!   `actions/<w>` (and, for the first slot, `actor_status`) and put them on the network.
//! - the `in` thread: publishes the steps that arrive from B into `steps` and rings the actor
//!   and the learner, after a start-up handshake with both (as a simworker does).
//! - the main thread answers B's hello and logs B's comings and goings.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use shared::ipc::payload::{ActorStatus, StepHeader, StepLayout};
use shared::ipc::{event, stream_publisher, stream_subscriber, Backpressure, IpcError, RunServices};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use crate::wire;
use crate::{open, zenoh_config, BridgeError, BridgeOptions, Ctx, Threads};

/// How long the actor and the learner may take to answer the handshake.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(120);
/// The actor's status is sent again at least this often (B's workers read it when they start).
const STATUS_EVERY: Duration = Duration::from_millis(250);

/// Runs bridge A until `stop` is set; then tells B the run ended.
pub fn run(opts: BridgeOptions, stop: &AtomicBool) -> Result<(), BridgeError> {
    shared::ipc::init_logging();
    let cfg = &opts.config;
    let listen = cfg.pipeline.remote_listen.clone();
    let session = open(zenoh_config(Some(&listen), None)?, &format!("listen on {listen} (pipeline.remote_listen)"))?;
    let ctx = Ctx::new(&opts, &session);
    let (run, slots) = (ctx.run.clone(), ctx.slots.clone());
    let (ready_tx, ready_rx) = mpsc::channel::<usize>();
    let mut threads = Threads::default();
    for w in slots.clone() {
        let tx = ready_tx.clone();
        threads.spawn(&format!("out-{w}"), &ctx, move |c| out_thread(c, w, w == c.slots.start, &tx))?;
    }
    drop(ready_tx);
    let (envs, no_learner) = (cfg.pipeline.envs_per_worker, opts.no_learner);
    threads.spawn("in", &ctx, move |c| in_thread(c, envs, no_learner, &ready_rx))?;

    let config_toml = std::fs::read_to_string(opts.run.config()).unwrap_or_default();
    let queryable =
        session.declare_queryable(wire::HELLO_KEY).wait().map_err(|e| BridgeError::zenoh(format!("declare {}", wire::HELLO_KEY), e))?;
    let peer_up = ctx.peer_up.clone();
    let _watch_b = session
        .liveliness()
        .declare_subscriber(ctx.keys.token_b())
        .callback(move |s| {
            let up = s.kind() == zenoh::sample::SampleKind::Put;
            peer_up.store(up, Ordering::Relaxed);
            if up {
                eprintln!("bridge A: the other host's bridge is connected");
            } else {
                eprintln!(
                    "bridge A: the other host's bridge is gone (a step it had in flight will be counted lost; an answer is sent again)"
                );
            }
        })
        .wait()
        .map_err(|e| BridgeError::zenoh("watch the other host's bridge", e))?;
    eprintln!(
        "bridge A (incarnation {}): listening on {listen} for worker slots {}..{} of run {run}",
        opts.incarnation, slots.start, slots.end
    );
    while !stop.load(Ordering::Relaxed) && !threads.any_finished() {
        match queryable.recv_timeout(Duration::from_millis(200)) {
            Ok(Some(q)) => {
                let hello: Option<wire::Hello> = q.payload().and_then(|p| serde_json::from_slice(&p.to_bytes()).ok());
                let served = ctx.peer_up.load(Ordering::Relaxed);
                let welcome = match hello.map(|h| wire::refusal(&h, run.as_str())) {
                    None => wire::Welcome::Refused("the request is not a liftrl hello".into()),
                    Some(None) if served => {
                        let why = format!("worker slots {}..{} are already served by a connected host", slots.start, slots.end);
                        eprintln!("bridge A: refused a host: {why}");
                        wire::Welcome::Refused(why)
                    }
                    Some(Some(why)) => {
                        eprintln!("bridge A: refused a host: {why}");
                        wire::Welcome::Refused(why)
                    }
                    Some(None) => {
                        eprintln!("bridge A: a host asked to serve slots {}..{}: accepted", slots.start, slots.end);
                        wire::Welcome::Accepted { run_id: run.to_string(), config_toml: config_toml.clone(), first_slot: slots.start }
                    }
                };
                let body = serde_json::to_vec(&welcome).unwrap_or_default();
                if let Err(e) = q.reply(wire::HELLO_KEY, body).wait() {
                    eprintln!("bridge A: cannot answer a hello: {e}");
                }
            }
            Ok(None) => {}
            Err(e) => return Err(BridgeError::zenoh("receive hellos", e)),
        }
    }
    let asked_to_stop = stop.load(Ordering::Relaxed);
    if asked_to_stop {
        // The run ends: B's workers stop too.
        let _ = session.put(ctx.keys.stop(), Vec::<u8>::new()).congestion_control(CongestionControl::Block).wait();
    }
    let result = threads.stop(&ctx.quit);
    eprintln!("bridge A: {}", ctx.counters.line());
    let _ = shared::fsutil::write_atomic(&crate::counters_file(&opts.run), ctx.counters.json().to_string().as_bytes());
    let _ = session.close().wait();
    result
}

/// Remote slot `w`: its inbox on this host, the actor's answers to it, out to B.
fn out_thread(c: &Ctx, w: usize, forward_status: bool, ready: &mpsc::Sender<usize>) -> Result<(), BridgeError> {
    let svc = RunServices::new(c.run.clone(), c.limits, &format!("bridge-out-{w}"))?;
    let inbox = svc.inbox(&format!("worker/{w}"))?;
    let actions = stream_subscriber(&svc.actions(w)?, 2)?;
    let status = if forward_status { Some(stream_subscriber(&svc.actor_status()?, 1)?) } else { None };
    let pub_actions = c.publisher(c.keys.actions(w))?;
    let pub_events = c.publisher(c.keys.event(w))?;
    let pub_status = if forward_status { Some(c.publisher(c.keys.status())?) } else { None };
    let mut latest: Option<ActorStatus> = None;
    let mut status_sent = Instant::now() - STATUS_EVERY;
    while !c.quit.load(Ordering::Relaxed) {
        let ev = inbox.wait(Duration::from_millis(100))?;
        for id in [event::ACTOR_READY, event::LEARNER_READY] {
            if ev.has(id) {
                let _ = ready.send(id);
            }
        }
        if ev.has(event::ACTOR_RESTARTED) {
            use iceoryx2::port::update_connections::UpdateConnections;
            actions.update_connections().map_err(|e| IpcError::new("connect", "actions", e))?;
            c.put(&pub_events, vec![event::ACTOR_RESTARTED as u8])?;
        }
        while let Some(a) = actions.receive().map_err(|e| IpcError::new("receive", "actions", e))? {
            let mut msg = Vec::with_capacity(size_of_val(a.user_header()) + size_of_val(a.payload()));
            wire::encode(a.user_header(), a.payload(), &mut msg);
            c.put(&pub_actions, msg)?;
        }
        if let (Some(sub), Some(p)) = (&status, &pub_status) {
            let mut changed = false;
            while let Some(s) = sub.receive().map_err(|e| IpcError::new("receive", "actor_status", e))? {
                latest = Some(*s.user_header());
                changed = true;
            }
            if let Some(s) = latest.filter(|_| changed || status_sent.elapsed() >= STATUS_EVERY) {
                let mut msg = Vec::new();
                wire::encode(&s, &[] as &[u8], &mut msg);
                c.put(p, msg)?;
                status_sent = Instant::now();
            }
        }
    }
    Ok(())
}

/// B's steps, into this host's `steps`; rings the actor and the learner for each.
fn in_thread(c: &Ctx, envs: usize, no_learner: bool, ready: &mpsc::Receiver<usize>) -> Result<(), BridgeError> {
    let svc = RunServices::new(c.run.clone(), c.limits, "bridge-in")?;
    // A blocked send gives up when the bridge is asked to stop.
    let bp = Backpressure { stop: c.quit.clone(), ..Default::default() };
    let layout = StepLayout::new(envs);
    let steps_pub = stream_publisher(&svc.steps()?, layout.len(), &bp)?;
    let actor = svc.doorbell("actor")?;
    let learner = if no_learner { None } else { Some(svc.doorbell("learner")?) };
    let ring = |id| -> Result<(), BridgeError> {
        actor.ring(id)?;
        if let Some(l) = &learner {
            l.ring(id)?;
        }
        Ok(())
    };
    // The steps wait in a short queue while the handshake runs (B sends none before it).
    let (tx, rx) = mpsc::sync_channel::<zenoh::sample::Sample>(64);
    let _sub = c
        .session
        .declare_subscriber(c.keys.steps())
        .callback(move |s| {
            let _ = tx.send(s);
        })
        .wait()
        .map_err(|e| BridgeError::zenoh(format!("subscribe {}", c.keys.steps()), e))?;

    // Handshake: the actor and the learner connect to this publisher before B may send.
    let (mut actor_ok, mut learner_ok) = (false, no_learner);
    let t0 = Instant::now();
    while !(actor_ok && learner_ok) {
        if c.quit.load(Ordering::Relaxed) {
            return Ok(());
        }
        if t0.elapsed() > HANDSHAKE_TIMEOUT {
            let missing = if actor_ok { "learner" } else { "actor" };
            return Err(BridgeError::Thread(
                "in".into(),
                format!("the {missing} did not answer the bridge within {} s", HANDSHAKE_TIMEOUT.as_secs()),
            ));
        }
        ring(event::WORKER_READY)?;
        let until = Instant::now() + Duration::from_secs(1);
        while let Ok(id) = ready.recv_timeout(until.saturating_duration_since(Instant::now())) {
            actor_ok |= id == event::ACTOR_READY;
            learner_ok |= id == event::LEARNER_READY;
            if actor_ok && learner_ok {
                break;
            }
        }
    }
    let _token = c
        .session
        .liveliness()
        .declare_token(c.keys.token_a())
        .wait()
        .map_err(|e| BridgeError::zenoh("declare this bridge's liveliness token", e))?;
    eprintln!("bridge A: the actor{} connected; the other host may send", if no_learner { " is" } else { " and the learner are" });

    let expected = layout.len() * size_of::<f32>();
    while !c.quit.load(Ordering::Relaxed) {
        while ready.try_recv().is_ok() {} // READYs after the handshake (an actor restart) need nothing
        let sample = match rx.recv_timeout(Duration::from_millis(200)) {
            Ok(s) => s,
            Err(mpsc::RecvTimeoutError::Timeout) => continue,
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        };
        let bytes = sample.payload().to_bytes();
        c.counters.received(bytes.len());
        let malformed = || BridgeError::Malformed { what: "steps", len: bytes.len(), key: sample.key_expr().to_string() };
        let (header, payload) = wire::decode::<StepHeader, f32>(&bytes).ok_or_else(malformed)?;
        if payload.len() != expected {
            return Err(malformed());
        }
        let mut s = steps_pub.loan_slice(layout.len()).map_err(|e| IpcError::new("loan", "steps", e))?;
        bytemuck::cast_slice_mut::<f32, u8>(s.payload_mut()).copy_from_slice(payload);
        *s.user_header_mut() = header;
        s.send().map_err(|e| IpcError::new("send", "steps", e))?;
        ring(event::STEP)?;
        c.counters.env_steps.fetch_add(header.env_steps, Ordering::Relaxed);
    }
    Ok(())
}
