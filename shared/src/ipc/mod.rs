//! Shared-memory transport between the liftrl processes, on iceoryx2.
//!
//! # Services of one run
//!
//! Every service of a run is named `liftrl/<run id>/…`, so two runs on one machine never see
//! each other's data. [`RunServices`] opens each of them with one function, so that every
//! process builds a service with the same settings (iceoryx2 matches services on them).
//!
//! ```text
//!  simworker w ── steps ───────────────► actor ── actions/w ──► simworker w
//!       │          (obs + last chunk's      ▲          (k actions, log π, V,
//!       │           rewards, in place)      │           policy version)
//!       └────────────── steps, actions/w ───┼──────► learner (holds the samples of a
//!                                           │                 segment and trains on them
//!  liftrl swap ── weights ──────────────────┤                 in place)
//!  learner ────── weights (history 1) ──────┘
//!  actor ──────── actor_status (history 1) ─► launcher, liftrl swap
//!  learner ────── metrics ──────────────────► launcher
//! ```
//!
//! Payloads are in [`payload`]. Each role has an event *inbox* ([`Inbox`]): whoever sends
//! something a role must react to rings its [`Doorbell`] after `send()`. Roles sleep on their
//! inbox with a timeout (to notice a stop request); nobody spins.
//!
//! # Delivery
//!
//! `steps` and `actions/<w>` never overwrite: safe overflow is off and publishers use
//! `RetryUntilDelivered`, so a consumer that falls behind makes its producer wait (memory stays
//! bounded by the buffer sizes below). `weights`, `actor_status` and `metrics` keep only the
//! newest sample (safe overflow on, history 1): a late joiner gets the latest one at once.

mod inbox;
pub mod payload;
mod services;

pub use inbox::{Doorbell, Inbox, InboxEvents};
pub use services::{
    fnv1a, ipc_config, status_publisher, stream_publisher, stream_subscriber, ActionsPort, Backpressure, IpcError, MetricsPort,
    NodeLiveness, RunId, RunServices, StatusPort, StepsPort, TransportLimits, WeightsPort, IPC_DOMAIN_ENV,
};

/// The iceoryx2 service type every liftrl process uses (inter-process, single-threaded ports).
pub type Ipc = iceoryx2::service::ipc::Service;

/// Event ids rung on inboxes.
pub mod event {
    /// A step sample was sent (to the actor and the learner).
    pub const STEP: usize = 1;
    /// An action sample was sent (to a worker and the learner).
    pub const ACTIONS: usize = 2;
    /// A weights sample was published (to the actor).
    pub const WEIGHTS: usize = 3;
    /// The actor published a new status (to `liftrl swap`, the launcher).
    pub const STATUS: usize = 4;
    /// The learner published iteration metrics (to the launcher).
    pub const METRICS: usize = 5;
    /// Stop now (clean shutdown: the learner writes a final checkpoint).
    pub const STOP: usize = 6;
    /// A simworker created its publisher: consumers connect to it (then answer with their own
    /// READY). Start-up handshake: a subscriber that has not connected loses samples once its
    /// queue is full, so a worker sends nothing before every consumer answered.
    pub const WORKER_READY: usize = 7;
    /// The actor is up (to the launcher) or connected to a new worker (to workers).
    pub const ACTOR_READY: usize = 8;
    /// The learner is up (to the launcher) or connected to a new worker (to workers).
    pub const LEARNER_READY: usize = 9;
    /// A restarted actor is up (to workers): it never saw their last step sample, so they send
    /// their current observation again.
    pub const ACTOR_RESTARTED: usize = 10;
    /// An external learner (`liftrl train --learner external`) finished its iterations (to the
    /// launcher): the run stops.
    pub const LEARNER_DONE: usize = 11;
    /// Largest id in use.
    pub const MAX: usize = 15;
}

/// Quiets iceoryx2's start-up warning about a missing config file unless the user asked for
/// its logs with `IOX2_LOG_LEVEL`.
pub fn init_logging() {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
}
