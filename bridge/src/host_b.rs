//! Bridge B, on the workers' host: the actor's and the learner's stand-in.
//!
//! - the `out` thread owns the inbox `actor` (B's workers ring it with every step and with their
//!   READY), subscribes `steps` and puts every step sample on the network; it answers a
//!   worker's handshake once A's bridge is up.
//! - the `in` thread publishes the actions, status and events from A into this host's services
//!   and rings the workers; when A's bridge (re)appears it rings READY and `ACTOR_RESTARTED`, so
//!   that a worker whose last step was lost in flight sends it again.
//! - the main thread waits for a stop (SIGTERM, or A saying the run ended).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::Duration;

use iceoryx2::port::update_connections::UpdateConnections;
use shared::ipc::payload::{ActionHeader, ActionLayout, ActorStatus};
use shared::ipc::{event, stream_publisher, stream_subscriber, Backpressure, Doorbell, IpcError, RunServices};
use zenoh::sample::SampleKind;
use zenoh::Wait;

use crate::wire::{self, A2b};
use crate::{open, zenoh_config, BridgeError, BridgeOptions, Ctx, Threads};

/// The doorbells of the remote slots' workers.
fn bells(c: &Ctx, svc: &RunServices) -> Result<Vec<Doorbell>, BridgeError> {
    Ok(c.slots.clone().map(|w| svc.doorbell(&format!("worker/{w}"))).collect::<Result<_, _>>()?)
}

fn ring_all(bells: &[Doorbell], ids: &[usize]) -> Result<(), BridgeError> {
    for b in bells {
        for &id in ids {
            b.ring(id)?;
        }
    }
    Ok(())
}

/// Runs bridge B until `stop` is set or A says the run ended (then `Ok`, and the workers were
/// told to stop).
pub fn run(opts: BridgeOptions, stop: &AtomicBool) -> Result<(), BridgeError> {
    shared::ipc::init_logging();
    let cfg = &opts.config;
    let Some(endpoint) = opts.connect.clone() else {
        return Err(BridgeError::zenoh("start bridge B", "no --connect endpoint"));
    };
    let session = open(zenoh_config(None, Some(&endpoint))?, &format!("connect to {endpoint}"))?;
    let ctx = Ctx::new(&opts, &session);
    let ended = Arc::new(AtomicBool::new(false));
    let mut threads = Threads::default();
    // The out thread's subscriber exists before anyone is told to (re)send.
    let (up_tx, up_rx) = mpsc::channel::<()>();
    threads.spawn("out", &ctx, move |c| out_thread(c, &up_tx))?;
    let _ = up_rx.recv_timeout(Duration::from_secs(30));
    let (e, k, envs, incarnation) = (ended.clone(), cfg.model.chunk_len, cfg.pipeline.envs_per_worker, opts.incarnation);
    threads.spawn("in", &ctx, move |c| in_thread(c, envs, k, incarnation, &e))?;
    let _token = session
        .liveliness()
        .declare_token(ctx.keys.token_b())
        .wait()
        .map_err(|e| BridgeError::zenoh("declare this bridge's liveliness token", e))?;
    eprintln!(
        "bridge B (incarnation {}): connecting to {endpoint} for worker slots {}..{} of run {}",
        opts.incarnation, ctx.slots.start, ctx.slots.end, ctx.run
    );
    while !stop.load(Ordering::Relaxed) && !ended.load(Ordering::Relaxed) && !threads.any_finished() {
        std::thread::park_timeout(Duration::from_millis(200));
    }
    let result = threads.stop(&ctx.quit);
    if ended.load(Ordering::Relaxed) {
        eprintln!("bridge B: the run on the other host ended");
    }
    eprintln!("bridge B: {}", ctx.counters.line());
    let _ = session.close().wait();
    result
}

/// This host's steps, out to A.
fn out_thread(c: &Ctx, up: &mpsc::Sender<()>) -> Result<(), BridgeError> {
    let svc = RunServices::new(c.run.clone(), c.limits, "bridge")?;
    let inbox = svc.inbox("actor")?;
    let steps = stream_subscriber(&svc.steps()?, c.limits.stream_buffer())?;
    let bells = bells(c, &svc)?;
    let publisher = c.publisher(c.keys.steps())?;
    let _ = up.send(());
    while !c.quit.load(Ordering::Relaxed) {
        let ev = inbox.wait(Duration::from_millis(100))?;
        // A worker that started (or restarted) announced its publisher.
        steps.update_connections().map_err(|e| IpcError::new("connect", "steps", e))?;
        if ev.has(event::WORKER_READY) && c.peer_up.load(Ordering::Relaxed) {
            ring_all(&bells, &[event::ACTOR_READY, event::LEARNER_READY])?;
        }
        while let Some(s) = steps.receive().map_err(|e| IpcError::new("receive", "steps", e))? {
            let mut msg = Vec::with_capacity(size_of_val(s.user_header()) + size_of_val(s.payload()));
            wire::encode(s.user_header(), s.payload(), &mut msg);
            // Blocks while the network or A is slow: the worker's sample stays held meanwhile.
            c.put(&publisher, msg)?;
        }
    }
    Ok(())
}

enum Msg {
    Data(zenoh::sample::Sample),
    ALive(bool),
}

/// A's actions, status and events, into this host's services.
fn in_thread(c: &Ctx, envs: usize, chunk_len: usize, incarnation: u32, ended: &AtomicBool) -> Result<(), BridgeError> {
    let svc = RunServices::new(c.run.clone(), c.limits, "bridge-in")?;
    let bp = Backpressure { stop: c.quit.clone(), ..Default::default() };
    let layout = ActionLayout::new(envs, chunk_len);
    let action_pubs = c.slots.clone().map(|w| stream_publisher(&svc.actions(w)?, layout.len(), &bp)).collect::<Result<Vec<_>, _>>()?;
    let status_pub = shared::ipc::status_publisher(&svc.actor_status()?)?;
    let bells = bells(c, &svc)?;
    let (tx, rx) = mpsc::sync_channel::<Msg>(64);
    let tx2 = tx.clone();
    let _sub = c
        .session
        .declare_subscriber(c.keys.a2b_all())
        .callback(move |s| {
            let _ = tx.send(Msg::Data(s));
        })
        .wait()
        .map_err(|e| BridgeError::zenoh(format!("subscribe {}", c.keys.a2b_all()), e))?;
    let _live = c
        .session
        .liveliness()
        .declare_subscriber(c.keys.token_a())
        .history(true)
        .callback(move |s| {
            let _ = tx2.send(Msg::ALive(s.kind() == SampleKind::Put));
        })
        .wait()
        .map_err(|e| BridgeError::zenoh("watch the other host's bridge", e))?;

    // Whether A was up before in this process's life; a restarted bridge B may have lost a
    // step in flight with its predecessor.
    let mut seen_a = incarnation > 0;
    let expected = layout.len() * size_of::<f32>();
    while !c.quit.load(Ordering::Relaxed) {
        let msg = match rx.recv_timeout(Duration::from_millis(200)) {
            Ok(m) => m,
            Err(mpsc::RecvTimeoutError::Timeout) => continue,
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        };
        let sample = match msg {
            Msg::ALive(true) => {
                c.peer_up.store(true, Ordering::Relaxed);
                let mut ids = vec![event::ACTOR_READY, event::LEARNER_READY];
                if seen_a {
                    // The link or A's bridge came back: what was in flight is lost; the workers
                    // send their current observation again.
                    ids.push(event::ACTOR_RESTARTED);
                    eprintln!("bridge B: the other host's bridge is back; the workers send their last observation again");
                } else {
                    eprintln!("bridge B: connected; the other host's actor and learner are up");
                }
                seen_a = true;
                ring_all(&bells, &ids)?;
                continue;
            }
            Msg::ALive(false) => {
                c.peer_up.store(false, Ordering::Relaxed);
                eprintln!("bridge B: the other host's bridge is gone; the workers wait for it");
                continue;
            }
            Msg::Data(s) => s,
        };
        let key = sample.key_expr().as_str();
        let bytes = sample.payload().to_bytes();
        c.counters.received(bytes.len());
        let malformed = |what| BridgeError::Malformed { what, len: bytes.len(), key: key.to_string() };
        match c.keys.parse_a2b(key) {
            Some(A2b::Actions(w)) if c.slots.contains(&w) => {
                let (header, payload) = wire::decode::<ActionHeader, f32>(&bytes).ok_or_else(|| malformed("actions"))?;
                if payload.len() != expected {
                    return Err(malformed("actions"));
                }
                let p = &action_pubs[w - c.slots.start];
                let mut s = p.loan_slice(layout.len()).map_err(|e| IpcError::new("loan", "actions", e))?;
                bytemuck::cast_slice_mut::<f32, u8>(s.payload_mut()).copy_from_slice(payload);
                *s.user_header_mut() = header;
                s.send().map_err(|e| IpcError::new("send", "actions", e))?;
                bells[w - c.slots.start].ring(event::ACTIONS)?;
            }
            Some(A2b::Event(w)) if c.slots.contains(&w) => {
                let id = *bytes.first().ok_or_else(|| malformed("event"))? as usize;
                if id > event::MAX {
                    return Err(malformed("event"));
                }
                bells[w - c.slots.start].ring(id)?;
            }
            Some(A2b::Status) => {
                let (header, _) = wire::decode::<ActorStatus, u8>(&bytes).ok_or_else(|| malformed("status"))?;
                // A worker that just started reads the status from the history: connect it.
                status_pub.update_connections().map_err(|e| IpcError::new("connect", "actor_status", e))?;
                let mut s = status_pub.loan_slice(0).map_err(|e| IpcError::new("loan", "actor_status", e))?;
                *s.user_header_mut() = header;
                s.send().map_err(|e| IpcError::new("send", "actor_status", e))?;
            }
            Some(A2b::Stop) => {
                ended.store(true, Ordering::Relaxed);
                ring_all(&bells, &[event::STOP])?;
                break;
            }
            // Another slot's (a host serving other slots), or a newer protocol's key.
            Some(A2b::Actions(_) | A2b::Event(_)) | None => {}
        }
    }
    Ok(())
}
