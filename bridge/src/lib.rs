//! The bridge role: one run's workers on another host, over zenoh.
//!
//! ```text
//!   host A (learner, actor, local workers)            host B (`liftrl workers --connect`)
//!
//!   actor ── actions/w ──► bridge A ══ zenoh/TCP ══► bridge B ── actions/w ──► simworker w
//!   actor, learner ◄── steps ── bridge A ◄═══════════ bridge B ◄── steps ───── simworker w
//!   actor_status ──────────► bridge A ═════════════► bridge B ── actor_status (history 1)
//! ```
//!
//! Only `steps`, `actions/<w>`, the actor's status and the inbox events a worker reacts to
//! cross the network; weights stay on A. Each bridge stands in, on its own host, for the
//! processes of the other: bridge A is the remote slots' simworkers to the actor and the learner
//! (it owns their inboxes and publishes their steps), bridge B is the actor and the learner to
//! B's simworkers. Workers, actor and learner do not know a bridge is there.
//!
//! # Delivery
//!
//! - **Lossless and in order** while the link holds: one TCP link, zenoh publishers with
//!   blocking congestion control (never drop), all of B's steps through one publisher, one
//!   zenoh message per sample. The doorbell for a sample is rung by the receiving bridge after
//!   it published that sample, so an event never overtakes its data.
//! - **Back-pressure end to end**: a bridge publishes into its host's iceoryx2 services with the
//!   same waiting publishers as the workers and the actor, and the workers' lock-step (a worker
//!   sends its next step only after the actions for the last one) bounds what is in flight to
//!   one step and one action sample per worker. A stalled learner stalls bridge A, then the
//!   actor's answers, then B's workers; nothing queues without bound.
//! - **When a link or a bridge dies** samples in flight are lost. The bridge that comes back
//!   (restarted by its supervisor, or the link re-established) rings `ACTOR_RESTARTED` on B's
//!   workers, which send their current observation again; the learner sees the gap in their
//!   step sequence and counts the segment as lost, as it does for a dead worker.
//!
//! Both sides run zenoh in peer mode with scouting off: A listens on
//! `pipeline.remote_listen`, B connects to the address it was given; nothing else is
//! discovered or routed.

pub mod wire;

mod host_a;
mod host_b;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use shared::config::RunConfig;
use shared::rundir::RunDir;
use zenoh::Wait;

pub use host_a::run as run_host_a;
pub use host_b::run as run_host_b;

/// What can go wrong in a bridge.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// A zenoh operation failed.
    #[error("bridge: cannot {op}: {cause}")]
    Zenoh {
        /// What was attempted.
        op: String,
        /// zenoh's error, as text.
        cause: String,
    },
    /// An iceoryx2 operation failed.
    #[error(transparent)]
    Ipc(#[from] shared::ipc::IpcError),
    /// Host A refused this host.
    #[error("{endpoint} refused this host: {reason}")]
    Refused {
        /// Where A is.
        endpoint: String,
        /// A's reason.
        reason: String,
    },
    /// Nobody answered.
    #[error("no liftrl bridge answered at {endpoint} within {secs} s: is `liftrl train` with pipeline.remote_workers > 0 running there, listening on that address, and is the port reachable from here?")]
    NoAnswer {
        /// Where A should be.
        endpoint: String,
        /// How long we tried.
        secs: u64,
    },
    /// A message that does not fit this run's layout.
    #[error("bridge: a malformed {what} message ({len} bytes) on {key}")]
    Malformed {
        /// Which message.
        what: &'static str,
        /// Its size.
        len: usize,
        /// Its key.
        key: String,
    },
    /// A worker thread of the bridge panicked or failed.
    #[error("bridge: the {0} thread failed: {1}")]
    Thread(String, String),
}

impl BridgeError {
    fn zenoh(op: impl Into<String>, cause: impl core::fmt::Display) -> Self {
        Self::Zenoh { op: op.into(), cause: cause.to_string() }
    }
}

/// Which side of the bridge a process is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    /// The learner's host: listens.
    A,
    /// The workers' host: connects.
    B,
}

/// Options of one bridge process.
#[derive(Clone, Debug)]
pub struct BridgeOptions {
    /// The run directory on this host (its `config.toml`, and on B its `run_id`).
    pub run: RunDir,
    /// The run's resolved config.
    pub config: RunConfig,
    /// Restarts of this bridge before this process.
    pub incarnation: u32,
    /// B: where A listens.
    pub connect: Option<String>,
    /// The run has no learner (serve): nobody else waits for a learner's READY.
    pub no_learner: bool,
}

/// Bytes this bridge sent and received on the network (payloads of its zenoh messages).
#[derive(Debug, Default)]
pub struct WireCounters {
    /// Bytes put on the network.
    pub sent: AtomicU64,
    /// Bytes taken from it.
    pub received: AtomicU64,
    /// Samples put.
    pub sent_messages: AtomicU64,
    /// Samples taken.
    pub received_messages: AtomicU64,
    /// Env steps of the step samples that crossed (their `env_steps`, summed).
    pub env_steps: AtomicU64,
}

impl WireCounters {
    fn sent(&self, bytes: usize) {
        self.sent.fetch_add(bytes as u64, Ordering::Relaxed);
        self.sent_messages.fetch_add(1, Ordering::Relaxed);
    }

    fn received(&self, bytes: usize) {
        self.received.fetch_add(bytes as u64, Ordering::Relaxed);
        self.received_messages.fetch_add(1, Ordering::Relaxed);
    }

    /// The counters as JSON (`liftrl bench pipeline --remote` reads the file bridge A writes).
    pub fn json(&self) -> serde_json::Value {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        serde_json::json!({
            "sent_bytes": g(&self.sent),
            "received_bytes": g(&self.received),
            "sent_messages": g(&self.sent_messages),
            "received_messages": g(&self.received_messages),
            "env_steps": g(&self.env_steps),
        })
    }

    /// One line for the log.
    pub fn line(&self) -> String {
        format!(
            "{} messages / {} bytes sent, {} messages / {} bytes received",
            self.sent_messages.load(Ordering::Relaxed),
            self.sent.load(Ordering::Relaxed),
            self.received_messages.load(Ordering::Relaxed),
            self.received.load(Ordering::Relaxed)
        )
    }
}

/// A zenoh peer that only listens on `listen` or only connects to `connect`, TCP only, no
/// scouting, and with a blocked link kept open however long it is blocked (zenoh's default
/// closes it after 5 s, which would lose what is in flight every time a learner pauses).
pub fn zenoh_config(listen: Option<&str>, connect: Option<&str>) -> Result<zenoh::Config, BridgeError> {
    let mut c = zenoh::Config::default();
    let list = |e: Option<&str>| serde_json::to_string(&e.into_iter().collect::<Vec<_>>()).unwrap_or_else(|_| "[]".into());
    let settings = [
        ("mode", "\"peer\"".to_string()),
        ("listen/endpoints", list(listen)),
        ("connect/endpoints", list(connect)),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/gossip/enabled", "false".into()),
        ("transport/link/tx/queue/congestion_control/block/wait_before_close", "3600000000".into()),
    ];
    for (key, value) in settings {
        c.insert_json5(key, &value).map_err(|e| BridgeError::zenoh(format!("set zenoh's {key} to {value}"), e))?;
    }
    Ok(c)
}

/// Where bridge A leaves its counters when it stops: `<run>/logs/bridge-a.json` (one object per
/// incarnation would overwrite; the file holds the last bridge's).
pub fn counters_file(run: &RunDir) -> std::path::PathBuf {
    run.logs().join("bridge-a.json")
}

/// Opens a zenoh session.
pub fn open(config: zenoh::Config, what: &str) -> Result<zenoh::Session, BridgeError> {
    zenoh::open(config).wait().map_err(|e| BridgeError::zenoh(what.to_string(), e))
}

/// Host B's side of the handshake: asks the bridge at `endpoint` to serve its remote slots,
/// retrying until it answers or `timeout` passes.
pub fn hello(endpoint: &str, hello: &wire::Hello, timeout: Duration) -> Result<(String, String, usize), BridgeError> {
    let session = open(zenoh_config(None, Some(endpoint))?, &format!("open a zenoh session towards {endpoint}"))?;
    let body = serde_json::to_vec(hello).unwrap_or_default();
    let t0 = Instant::now();
    let answer = loop {
        let replies = session
            .get(wire::HELLO_KEY)
            .payload(body.clone())
            .timeout(Duration::from_secs(2))
            .wait()
            .map_err(|e| BridgeError::zenoh(format!("ask {endpoint} to join"), e))?;
        let mut got = None;
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                got = serde_json::from_slice::<wire::Welcome>(&sample.payload().to_bytes()).ok();
                break;
            }
        }
        if let Some(w) = got {
            break w;
        }
        if t0.elapsed() >= timeout {
            let _ = session.close().wait();
            return Err(BridgeError::NoAnswer { endpoint: endpoint.to_string(), secs: timeout.as_secs() });
        }
        std::thread::sleep(Duration::from_millis(500));
    };
    let _ = session.close().wait();
    match answer {
        wire::Welcome::Accepted { run_id, config_toml, first_slot } => Ok((run_id, config_toml, first_slot)),
        wire::Welcome::Refused(reason) => Err(BridgeError::Refused { endpoint: endpoint.to_string(), reason }),
    }
}

/// The remote worker slots of a run.
pub fn remote_slots(cfg: &RunConfig) -> std::ops::Range<usize> {
    let p = &cfg.pipeline;
    p.workers - p.remote_workers.min(p.workers)..p.workers
}

/// Runs a bridge process until `stop` is set (or, on B, until A says the run ended).
pub fn run(opts: BridgeOptions, side: Side, stop: &std::sync::atomic::AtomicBool) -> Result<(), BridgeError> {
    match side {
        Side::A => run_host_a(opts, stop),
        Side::B => run_host_b(opts, stop),
    }
}

/// What a bridge's threads share (each thread opens its own iceoryx2 node: the ports are not
/// `Send`).
struct Ctx {
    run: shared::ipc::RunId,
    limits: shared::ipc::TransportLimits,
    session: zenoh::Session,
    keys: wire::Keys,
    counters: Arc<WireCounters>,
    /// Set when the bridge stops: every thread ends, a blocked send gives up.
    quit: Arc<AtomicBool>,
    /// The remote worker slots.
    slots: std::ops::Range<usize>,
    /// The other side's bridge is there (its liveliness token).
    peer_up: Arc<AtomicBool>,
}

impl Ctx {
    fn new(opts: &BridgeOptions, session: &zenoh::Session) -> Self {
        let run = opts.run.run_id();
        Self {
            keys: wire::Keys::new(run.as_str()),
            run,
            limits: opts.config.transport_limits(),
            session: session.clone(),
            counters: Arc::default(),
            quit: Arc::default(),
            slots: remote_slots(&opts.config),
            peer_up: Arc::default(),
        }
    }

    fn for_thread(&self) -> Self {
        Self {
            run: self.run.clone(),
            limits: self.limits,
            session: self.session.clone(),
            keys: self.keys.clone(),
            counters: self.counters.clone(),
            quit: self.quit.clone(),
            slots: self.slots.clone(),
            peer_up: self.peer_up.clone(),
        }
    }

    /// A zenoh publisher that waits rather than drops.
    fn publisher(&self, key: String) -> Result<zenoh::pubsub::Publisher<'static>, BridgeError> {
        self.session
            .declare_publisher(key.clone())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| BridgeError::zenoh(format!("declare a publisher on {key}"), e))
    }

    /// Puts `msg` with `p`, counted.
    fn put(&self, p: &zenoh::pubsub::Publisher<'static>, msg: Vec<u8>) -> Result<(), BridgeError> {
        self.counters.sent(msg.len());
        p.put(msg).wait().map_err(|e| BridgeError::zenoh(format!("send on {}", p.key_expr()), e))
    }
}

/// A bridge's threads.
#[derive(Default)]
struct Threads(Vec<(String, std::thread::JoinHandle<Result<(), BridgeError>>)>);

impl Threads {
    /// Runs `f` on a thread of its own, with a copy of `ctx`.
    fn spawn(
        &mut self,
        name: &str,
        ctx: &Ctx,
        f: impl FnOnce(&Ctx) -> Result<(), BridgeError> + Send + 'static,
    ) -> Result<(), BridgeError> {
        let c = ctx.for_thread();
        let h = std::thread::Builder::new().name(format!("bridge-{name}")).spawn(move || f(&c));
        self.0.push((name.to_string(), h.map_err(|e| BridgeError::Thread(name.to_string(), e.to_string()))?));
        Ok(())
    }

    /// Whether one of them ended (an error, or the run's end).
    fn any_finished(&self) -> bool {
        self.0.iter().any(|(_, h)| h.is_finished())
    }

    /// Tells them to stop and joins them; the first error (or panic) is the result.
    fn stop(self, quit: &AtomicBool) -> Result<(), BridgeError> {
        quit.store(true, Ordering::Relaxed);
        let mut result = Ok(());
        for (name, h) in self.0 {
            let r = h.join().unwrap_or_else(|p| {
                let msg =
                    p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string())).unwrap_or_default();
                Err(BridgeError::Thread(name.clone(), msg))
            });
            if result.is_ok() {
                result = r;
            }
        }
        result
    }
}
