//! Opening a run's services, with the settings every process must agree on.

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;

use super::inbox::{Doorbell, Inbox};
use super::payload::{ActionHeader, ActorStatus, IterationMetrics, StepHeader, WeightsHeader};
use super::Ipc;

/// A failed iceoryx2 operation: what was attempted, on which service, and why.
#[derive(Debug, thiserror::Error)]
#[error("ipc: cannot {op} `{service}`: {cause}")]
pub struct IpcError {
    /// The operation ("open service", "loan", "send", …).
    pub op: &'static str,
    /// The service or port name.
    pub service: String,
    /// iceoryx2's error, as text.
    pub cause: String,
}

impl IpcError {
    /// Wraps any iceoryx2 error.
    pub fn new(op: &'static str, service: &str, cause: impl core::fmt::Debug) -> Self {
        Self { op, service: service.to_string(), cause: format!("{cause:?}") }
    }
}

/// Identifier of one run; every service of the run is named under it.
///
/// Derived from the run directory: its file name plus a hash of its absolute path, so two runs
/// with the same name in different folders (two test temp dirs, say) never collide, and every
/// process that is given the same run directory finds the same services.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct RunId(String);

impl RunId {
    /// The id of the run living in `dir` (which need not exist yet).
    pub fn for_run_dir(dir: &Path) -> Self {
        let abs = std::path::absolute(dir).unwrap_or_else(|_| dir.to_path_buf());
        let name: String = abs
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "run".into())
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' })
            .take(48)
            .collect();
        Self(format!("{name}-{:016x}", fnv1a(abs.to_string_lossy().as_bytes())))
    }

    /// A run id given as text (another host's, `liftrl workers --run-id`): 1–80 characters of
    /// `A–Z a–z 0–9 - _`.
    pub fn parse(text: &str) -> Result<Self, String> {
        if text.is_empty() || text.len() > 80 || !text.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
            return Err(format!("run id {text:?}: expected 1-80 characters of A-Z a-z 0-9 - _"));
        }
        Ok(Self(text.to_string()))
    }

    /// The id as text.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl core::fmt::Display for RunId {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(&self.0)
    }
}

/// The environment variable that names this process's iceoryx2 *domain*: the prefix of every
/// shared-memory file and service entry it creates. Processes of different domains never see
/// each other, which is how two "hosts" share one machine in the tests (`liftrl workers
/// --ipc-domain`). Unset or empty: iceoryx2's default prefix. Children inherit it.
pub const IPC_DOMAIN_ENV: &str = "LIFTRL_IPC_DOMAIN";

/// The iceoryx2 config of this process's domain ([`IPC_DOMAIN_ENV`]).
pub fn ipc_config() -> Result<iceoryx2::config::Config, IpcError> {
    let mut config = iceoryx2::config::Config::global_config().clone();
    if let Some(domain) = std::env::var(IPC_DOMAIN_ENV).ok().filter(|d| !d.is_empty()) {
        if domain.len() > 32 || !domain.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            return Err(IpcError::new("use domain", &domain, format!("{IPC_DOMAIN_ENV}: expected 1-32 characters of A-Z a-z 0-9 _")));
        }
        let prefix = format!("iox2_{domain}_");
        config.global.prefix = prefix.as_str().try_into().map_err(|e| IpcError::new("use domain", &domain, e))?;
    }
    Ok(config)
}

/// FNV-1a, 64 bit: a stable hash for ids and fingerprints (std's hasher is not stable across
/// builds, and these values cross process and version boundaries).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The sizes that fix every service's settings; derived from the run's resolved config, so all
/// processes of a run (and `liftrl swap`, which reads the same config) compute the same values.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TransportLimits {
    /// Simworker processes.
    pub workers: usize,
    /// Chunk steps per rollout segment (T).
    pub segment_len: usize,
    /// Bound on the policy lag (L), in versions.
    pub max_policy_lag: usize,
}

impl TransportLimits {
    /// Queue depth of each producer→consumer connection on `steps` and `actions/<w>`: the
    /// learner may fall behind by one whole segment before its producers wait.
    pub fn stream_buffer(&self) -> usize {
        self.segment_len + 2
    }

    /// Samples of one connection a consumer may hold: the learner holds the segment it trains
    /// on, up to `L` newer ones it already received, and the boundary sample.
    pub fn stream_borrowed(&self) -> usize {
        (self.max_policy_lag + 2) * (self.segment_len + 1) + 2
    }

    /// Maximum nodes on one service: every role plus restarts in flight and tools.
    fn max_nodes(&self) -> usize {
        self.workers + 12
    }
}

/// What [`RunServices::node_liveness`] found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NodeLiveness {
    /// A live process holds the node.
    Alive,
    /// The node is there but its process is gone (it was killed).
    Dead,
    /// No such node.
    Absent,
}

/// `steps` port factory.
pub type StepsPort = PortFactory<Ipc, [f32], StepHeader>;
/// `actions/<w>` port factory.
pub type ActionsPort = PortFactory<Ipc, [f32], ActionHeader>;
/// `weights` port factory.
pub type WeightsPort = PortFactory<Ipc, [f32], WeightsHeader>;
/// `actor_status` port factory.
pub type StatusPort = PortFactory<Ipc, [u8], ActorStatus>;
/// `metrics` port factory.
pub type MetricsPort = PortFactory<Ipc, [u8], IterationMetrics>;

/// One process's handle on a run's services: its iceoryx2 node plus the run id and limits.
pub struct RunServices {
    node: Node<Ipc>,
    run: RunId,
    limits: TransportLimits,
}

impl RunServices {
    /// Creates this process's node (`role` names it, e.g. `worker-0`). Creating a node also
    /// removes the resources of dead nodes (iceoryx2's default `cleanup_dead_nodes_on_creation`),
    /// so a restarted process starts clean.
    pub fn new(run: RunId, limits: TransportLimits, role: &str) -> Result<Self, IpcError> {
        let node_name = format!("liftrl/{run}/{role}");
        let name: NodeName = node_name.as_str().try_into().map_err(|e| IpcError::new("name node", &node_name, e))?;
        let config = ipc_config()?;
        let node = NodeBuilder::new()
            .config(&config)
            .name(&name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(|e| IpcError::new("create node", &node_name, e))?;
        Ok(Self { node, run, limits })
    }

    /// Removes what dead nodes of any run left behind (shared-memory segments, service
    /// entries): processes that were SIGKILLed cannot clean up after themselves. Returns how
    /// many nodes were cleaned. (Creating a node already does this by iceoryx2's default; the
    /// launcher calls it explicitly to report it.)
    pub fn cleanup_dead_nodes(&self) -> usize {
        let mut cleaned = 0;
        let _ = Node::<Ipc>::list(self.node.config(), |state| {
            if let NodeState::Dead(view) = state {
                if view.try_remove_stale_resources().is_ok() {
                    cleaned += 1;
                }
            }
            CallbackProgression::Continue
        });
        cleaned
    }

    /// What of run `run` is still registered with iceoryx2: the names of its nodes (alive or
    /// dead) and services. Empty once every process of the run ended and their leftovers were
    /// cleaned (a stopped run leaves nothing; a SIGKILLed process's node is dead until the next
    /// node creation, or [`cleanup_dead_nodes`](Self::cleanup_dead_nodes), removes it).
    pub fn leftovers(run: &RunId) -> Vec<String> {
        let prefix = format!("liftrl/{run}/");
        let Ok(config) = ipc_config() else { return Vec::new() };
        let config = &config;
        let mut found = Vec::new();
        let _ = Node::<Ipc>::list(config, |state| {
            let details = match &state {
                NodeState::Alive(v) => iceoryx2::node::NodeView::details(v).clone(),
                NodeState::Dead(v) => iceoryx2::node::NodeView::details(v).clone(),
                NodeState::Inaccessible(_) | NodeState::Undefined(_) => None,
            };
            if let Some(name) = details.map(|d| d.name().to_string()).filter(|n| n.starts_with(&prefix)) {
                found.push(format!("node {name}"));
            }
            CallbackProgression::Continue
        });
        let _ = <Ipc as iceoryx2::service::Service>::list(config, |s| {
            let name = s.static_details.name().to_string();
            if name.starts_with(&prefix) {
                found.push(format!("service {name}"));
            }
            CallbackProgression::Continue
        });
        found
    }

    /// Whether a process of this run has a node named `role` (as given to
    /// [`new`](Self::new)): [`NodeLiveness::Alive`], [`NodeLiveness::Dead`] (the process is gone
    /// without removing its node: killed), or [`NodeLiveness::Absent`] (never there, or it ended
    /// cleanly). How the launcher watches a learner it did not start.
    pub fn node_liveness(&self, role: &str) -> NodeLiveness {
        let wanted = format!("liftrl/{}/{role}", self.run);
        let mut found = NodeLiveness::Absent;
        let _ = Node::<Ipc>::list(self.node.config(), |state| {
            let (details, here) = match &state {
                NodeState::Alive(v) => (iceoryx2::node::NodeView::details(v).clone(), NodeLiveness::Alive),
                NodeState::Dead(v) => (iceoryx2::node::NodeView::details(v).clone(), NodeLiveness::Dead),
                NodeState::Inaccessible(_) | NodeState::Undefined(_) => (None, NodeLiveness::Absent),
            };
            if details.is_some_and(|d| d.name().as_str() == wanted) {
                // One alive node is enough; a dead one may sit beside a newer live one.
                if found != NodeLiveness::Alive {
                    found = here;
                }
            }
            CallbackProgression::Continue
        });
        found
    }

    /// The run id.
    pub fn run(&self) -> &RunId {
        &self.run
    }

    /// The transport limits.
    pub fn limits(&self) -> TransportLimits {
        self.limits
    }

    /// The iceoryx2 node.
    pub fn node(&self) -> &Node<Ipc> {
        &self.node
    }

    fn name(&self, what: &str) -> Result<(ServiceName, String), IpcError> {
        let full = format!("liftrl/{}/{what}", self.run);
        let name = full.as_str().try_into().map_err(|e| IpcError::new("name service", &full, e))?;
        Ok((name, full))
    }

    /// `steps`: every worker publishes, the actor and the learner subscribe. Lossless.
    pub fn steps(&self) -> Result<StepsPort, IpcError> {
        self.stream("steps", self.limits.workers + 4)
    }

    /// `actions/<worker>`: the actor publishes; the worker and the learner subscribe. Lossless.
    pub fn actions(&self, worker: usize) -> Result<ActionsPort, IpcError> {
        self.stream(&format!("actions/{worker}"), 4)
    }

    /// A lossless stream service: no history, no overwriting, queues and borrows sized by the
    /// [`TransportLimits`].
    fn stream<H: core::fmt::Debug + ZeroCopySend>(
        &self,
        what: &str,
        max_publishers: usize,
    ) -> Result<PortFactory<Ipc, [f32], H>, IpcError> {
        let (name, full) = self.name(what)?;
        let l = self.limits;
        self.node
            .service_builder(&name)
            .publish_subscribe::<[f32]>()
            .user_header::<H>()
            .max_publishers(max_publishers)
            .max_subscribers(6)
            .max_nodes(l.max_nodes())
            .history_size(0)
            .subscriber_max_buffer_size(l.stream_buffer())
            .subscriber_max_borrowed_samples(l.stream_borrowed())
            .enable_safe_overflow(false)
            .open_or_create()
            .map_err(|e| IpcError::new("open service", &full, e))
    }

    /// `weights`: the learner and `liftrl swap` publish, the actor subscribes. Newest wins; a
    /// late joiner receives the latest sample (history 1).
    pub fn weights(&self) -> Result<WeightsPort, IpcError> {
        let (name, full) = self.name("weights")?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<[f32]>()
            .user_header::<WeightsHeader>()
            .max_publishers(6)
            .max_subscribers(self.limits.workers + 6)
            .max_nodes(self.limits.max_nodes())
            .history_size(1)
            .subscriber_max_buffer_size(2)
            .subscriber_max_borrowed_samples(2)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| IpcError::new("open service", &full, e))
    }

    /// `actor_status`: the actor publishes its policy version and swap results (history 1).
    pub fn actor_status(&self) -> Result<StatusPort, IpcError> {
        self.latest_only::<ActorStatus>("actor_status")
    }

    /// `metrics`: the learner publishes one summary per iteration (history 1).
    pub fn metrics(&self) -> Result<MetricsPort, IpcError> {
        self.latest_only::<IterationMetrics>("metrics")
    }

    fn latest_only<H: core::fmt::Debug + ZeroCopySend>(&self, what: &str) -> Result<PortFactory<Ipc, [u8], H>, IpcError> {
        let (name, full) = self.name(what)?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<[u8]>()
            .user_header::<H>()
            .max_publishers(4)
            .max_subscribers(16)
            .max_nodes(self.limits.max_nodes())
            .history_size(1)
            .subscriber_max_buffer_size(4)
            .subscriber_max_borrowed_samples(2)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| IpcError::new("open service", &full, e))
    }

    fn inbox_service(&self, role: &str) -> Result<(iceoryx2::service::port_factory::event::PortFactory<Ipc>, String), IpcError> {
        let (name, full) = self.name(&format!("inbox/{role}"))?;
        let svc = self
            .node
            .service_builder(&name)
            .event()
            .max_notifiers(2 * self.limits.workers + 16)
            .max_listeners(4)
            .max_nodes(self.limits.max_nodes())
            .event_id_max_value(super::event::MAX)
            .open_or_create()
            .map_err(|e| IpcError::new("open service", &full, e))?;
        Ok((svc, full))
    }

    /// The inbox of `role` (`actor`, `learner`, `worker/<w>`, `launcher`, …), to wait on.
    pub fn inbox(&self, role: &str) -> Result<Inbox, IpcError> {
        let (svc, full) = self.inbox_service(role)?;
        let listener = svc.listener_builder().create().map_err(|e| IpcError::new("create listener", &full, e))?;
        Ok(Inbox::new(listener, full))
    }

    /// A doorbell for `role`'s inbox, to ring after sending it something.
    pub fn doorbell(&self, role: &str) -> Result<Doorbell, IpcError> {
        let (svc, full) = self.inbox_service(role)?;
        let notifier = svc.notifier_builder().create().map_err(|e| IpcError::new("create notifier", &full, e))?;
        Ok(Doorbell::new(notifier, full))
    }
}

/// Shared counters of a lossless publisher's back-pressure: how long `send()` waited for slow
/// consumers. `stop` makes a blocked send give up (data to the slow consumer is discarded) so
/// that a process asked to stop never hangs on a consumer that is gone.
#[derive(Clone, Debug, Default)]
pub struct Backpressure {
    /// Nanoseconds spent waiting in `send()` so far.
    pub waited_ns: Arc<AtomicU64>,
    /// Set to stop waiting.
    pub stop: Arc<AtomicBool>,
}

impl Backpressure {
    /// The handler iceoryx2 calls while a consumer's queue is full: sleeps (1 µs … 1 ms,
    /// doubling) and retries, so a blocked producer does not take a core from the consumer.
    fn handler(&self) -> impl Fn(&BackpressureInfo) -> BackpressureAction + Send + 'static {
        let waited = self.waited_ns.clone();
        let stop = self.stop.clone();
        move |info: &BackpressureInfo| {
            if stop.load(Ordering::Relaxed) {
                return BackpressureAction::DiscardData;
            }
            let nap = Duration::from_micros(1u64 << info.retries.min(10));
            std::thread::sleep(nap);
            waited.fetch_add(nap.as_nanos() as u64, Ordering::Relaxed);
            BackpressureAction::Retry
        }
    }
}

/// Creates a lossless stream publisher (`steps`, `actions/<w>`) for slices of up to
/// `max_len` floats.
pub fn stream_publisher<H: core::fmt::Debug + Default + ZeroCopySend>(
    port: &PortFactory<Ipc, [f32], H>,
    max_len: usize,
    bp: &Backpressure,
) -> Result<Publisher<Ipc, [f32], H>, IpcError> {
    port.publisher_builder()
        .initial_max_slice_len(max_len)
        .max_loaned_samples(2)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .set_backpressure_handler(bp.handler())
        .create()
        .map_err(|e| IpcError::new("create publisher", &format!("{:?}", port.name()), e))
}

/// Creates a publisher of the actor's status (a header, no payload; history 1): the actor's
/// own, and bridge B's stand-in on another host.
pub fn status_publisher(port: &StatusPort) -> Result<Publisher<Ipc, [u8], ActorStatus>, IpcError> {
    port.publisher_builder().initial_max_slice_len(1).create().map_err(|e| IpcError::new("create publisher", "actor_status", e))
}

/// Creates a subscriber with the deepest queue the service allows and connects it at once (a
/// subscriber that has not connected yet loses samples once its queue is full).
pub fn stream_subscriber<T: core::fmt::Debug + ZeroCopySend, H: core::fmt::Debug + ZeroCopySend>(
    port: &PortFactory<Ipc, [T], H>,
    buffer: usize,
) -> Result<Subscriber<Ipc, [T], H>, IpcError> {
    use iceoryx2::port::update_connections::UpdateConnections;
    let sub = port
        .subscriber_builder()
        .buffer_size(buffer)
        .create()
        .map_err(|e| IpcError::new("create subscriber", &format!("{:?}", port.name()), e))?;
    sub.update_connections().map_err(|e| IpcError::new("connect subscriber", &format!("{:?}", port.name()), e))?;
    Ok(sub)
}
