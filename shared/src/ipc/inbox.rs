//! Inboxes: one event listener per role, rung by everyone who sends that role something.

use std::time::Duration;

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::EventId;

use super::services::IpcError;
use super::{event, Ipc};

/// Set of event ids received by one wait (bit `i` = id `i`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct InboxEvents(pub u32);

impl InboxEvents {
    /// True if event `id` arrived.
    pub fn has(self, id: usize) -> bool {
        self.0 & (1 << id) != 0
    }

    /// True if nothing arrived (the wait timed out).
    pub fn is_empty(self) -> bool {
        self.0 == 0
    }
}

/// The receiving side of a role's inbox.
pub struct Inbox {
    listener: Listener<Ipc>,
    name: String,
}

impl Inbox {
    pub(super) fn new(listener: Listener<Ipc>, name: String) -> Self {
        Self { listener, name }
    }

    /// Collects what arrived without blocking.
    pub fn poll(&self) -> Result<InboxEvents, IpcError> {
        let mut ev = InboxEvents::default();
        self.listener.try_wait(|a| ev.0 |= 1 << (a.id.as_value() & 31)).map_err(|e| IpcError::new("poll inbox", &self.name, e))?;
        Ok(ev)
    }

    /// Sleeps until something arrives or `timeout` passes, then collects everything that
    /// arrived. An empty result means the timeout passed.
    pub fn wait(&self, timeout: Duration) -> Result<InboxEvents, IpcError> {
        let ev = self.poll()?;
        if !ev.is_empty() {
            return Ok(ev);
        }
        let mut ev = InboxEvents::default();
        match self.listener.timed_wait(|a| ev.0 |= 1 << (a.id.as_value() & 31), timeout) {
            Ok(_) => Ok(ev),
            // A signal (Ctrl-C, SIGTERM) cut the sleep short: the caller checks its stop flag.
            Err(ListenerWaitError::InterruptSignal) => Ok(ev),
            Err(e) => Err(IpcError::new("wait on inbox", &self.name, e)),
        }
    }
}

/// The sending side of a role's inbox.
pub struct Doorbell {
    notifier: Notifier<Ipc>,
    name: String,
}

impl Doorbell {
    pub(super) fn new(notifier: Notifier<Ipc>, name: String) -> Self {
        Self { notifier, name }
    }

    /// Rings with event `id` (one of [`event`]'s constants).
    pub fn ring(&self, id: usize) -> Result<(), IpcError> {
        debug_assert!(id <= event::MAX);
        self.notifier.notify_with_custom_event_id(EventId::new(id)).map(|_| ()).map_err(|e| IpcError::new("ring inbox", &self.name, e))
    }
}
