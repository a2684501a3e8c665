//! What crosses the network: key expressions, the connect handshake, and samples as bytes.
//!
//! A sample on the wire is its `#[repr(C)]` header's bytes followed by its payload's bytes
//! (native endianness: both hosts must agree, which the handshake's layout fingerprint checks
//! along with the header sizes). One zenoh message carries one whole sample, so a sample never
//! arrives without its header, and the doorbell the receiving bridge rings follows the sample it
//! announces.

use serde::{Deserialize, Serialize};
use shared::ipc::payload::{ActionHeader, ActorStatus, StepHeader};
use shared::layout::{ACT_DIM, OBS_DIM, REWARD_TERMS};

/// Bump when the messages change meaning.
pub const PROTOCOL: u32 = 1;

/// Where host B asks to join (a zenoh queryable of host A's bridge).
pub const HELLO_KEY: &str = "liftrl/hello";

/// A fingerprint of everything both hosts must agree on byte for byte: the protocol, the
/// observation and action sizes, the reward terms and the header layouts.
pub fn layout_fingerprint() -> u64 {
    let text = format!(
        "{PROTOCOL}/{OBS_DIM}/{ACT_DIM}/{REWARD_TERMS:?}/{}/{}/{}/{}",
        size_of::<StepHeader>(),
        size_of::<ActionHeader>(),
        size_of::<ActorStatus>(),
        if cfg!(target_endian = "little") { "le" } else { "be" }
    );
    shared::ipc::fnv1a(text.as_bytes())
}

/// Host B's request to serve a run's remote worker slots.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Hello {
    /// liftrl's version on B.
    pub version: String,
    /// [`layout_fingerprint`] on B.
    pub layout: u64,
    /// The run id B expects (`liftrl workers --run-id`), if it was given one.
    pub run_id: Option<String>,
}

impl Hello {
    /// This build's hello.
    pub fn new(run_id: Option<String>) -> Self {
        Self { version: env!("CARGO_PKG_VERSION").to_string(), layout: layout_fingerprint(), run_id }
    }
}

/// Host A's answer.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub enum Welcome {
    /// B may serve the slots: the run's id and its resolved `config.toml`.
    Accepted {
        /// The run id every service is named under, on both hosts.
        run_id: String,
        /// The run's `config.toml` as A wrote it.
        config_toml: String,
        /// The first remote worker slot; the slots are `first_slot..workers`.
        first_slot: usize,
    },
    /// B may not: why, in a sentence for the user.
    Refused(String),
}

/// Checks a hello against this host: `None` if it fits, else why not.
pub fn refusal(hello: &Hello, run_id: &str) -> Option<String> {
    let here = Hello::new(None);
    if hello.version != here.version || hello.layout != here.layout {
        return Some(format!(
            "version or layout mismatch: this host runs liftrl {} (wire layout {:016x}), the connecting host liftrl {} (wire layout {:016x}); run the same liftrl build on both",
            here.version, here.layout, hello.version, hello.layout
        ));
    }
    if let Some(id) = hello.run_id.as_deref().filter(|id| *id != run_id) {
        return Some(format!("the connecting host asked for run {id}, this host runs {run_id}"));
    }
    None
}

/// The key expressions of one run.
#[derive(Clone, Debug)]
pub struct Keys {
    root: String,
}

impl Keys {
    /// Keys of run `run_id`.
    pub fn new(run_id: &str) -> Self {
        Self { root: format!("liftrl/{run_id}") }
    }

    /// B → A: every remote worker's step samples, in one stream (one publisher: order kept).
    pub fn steps(&self) -> String {
        format!("{}/b2a/steps", self.root)
    }

    /// A → B, everything: `actions/<w>`, `event/<w>`, `status`, `stop`.
    pub fn a2b_all(&self) -> String {
        format!("{}/a2b/**", self.root)
    }

    /// A → B: the actor's answers to worker `w`.
    pub fn actions(&self, w: usize) -> String {
        format!("{}/a2b/actions/{w}", self.root)
    }

    /// A → B: an event for worker `w`'s inbox (one byte: the event id).
    pub fn event(&self, w: usize) -> String {
        format!("{}/a2b/event/{w}", self.root)
    }

    /// A → B: the actor's latest status.
    pub fn status(&self) -> String {
        format!("{}/a2b/status", self.root)
    }

    /// A → B: the run ended.
    pub fn stop(&self) -> String {
        format!("{}/a2b/stop", self.root)
    }

    /// Liveliness token of A's bridge, declared once A's actor and learner are connected to it.
    pub fn token_a(&self) -> String {
        format!("{}/bridge/a", self.root)
    }

    /// Liveliness token of B's bridge.
    pub fn token_b(&self) -> String {
        format!("{}/bridge/b", self.root)
    }

    /// What `key` is on the A → B side.
    pub fn parse_a2b<'k>(&self, key: &'k str) -> Option<A2b> {
        let rest = key.strip_prefix(self.root.as_str())?.strip_prefix("/a2b/")?;
        let slot = |r: &'k str| r.parse::<usize>().ok();
        match rest.split_once('/') {
            Some(("actions", w)) => slot(w).map(A2b::Actions),
            Some(("event", w)) => slot(w).map(A2b::Event),
            None if rest == "status" => Some(A2b::Status),
            None if rest == "stop" => Some(A2b::Stop),
            _ => None,
        }
    }
}

/// An A → B message kind.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum A2b {
    /// Actions for worker slot `w`.
    Actions(usize),
    /// An event for worker slot `w`.
    Event(usize),
    /// The actor's status.
    Status,
    /// The run ended.
    Stop,
}

/// Appends `header` and `payload` as bytes to `out` (cleared first).
pub fn encode<H: bytemuck::Pod, T: bytemuck::Pod>(header: &H, payload: &[T], out: &mut Vec<u8>) {
    out.clear();
    out.extend_from_slice(bytemuck::bytes_of(header));
    out.extend_from_slice(bytemuck::cast_slice(payload));
}

/// Splits a message into its header and payload bytes; `None` if it is shorter than the header
/// or its payload is not a whole number of `T`.
pub fn decode<H: bytemuck::Pod, T: bytemuck::Pod>(bytes: &[u8]) -> Option<(H, &[u8])> {
    let n = size_of::<H>();
    if bytes.len() < n || !(bytes.len() - n).is_multiple_of(size_of::<T>().max(1)) {
        return None;
    }
    Some((bytemuck::pod_read_unaligned(&bytes[..n]), &bytes[n..]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sample_survives_the_round_trip() {
        let h = StepHeader { worker: 3, seq: 41, segment: 7, resend: 1, reward_terms: [1.5; REWARD_TERMS.len()], ..Default::default() };
        let payload = [1.0f32, -2.5, f32::MAX, 0.0];
        let mut buf = Vec::new();
        encode(&h, &payload, &mut buf);
        assert_eq!(buf.len(), size_of::<StepHeader>() + 16);
        // Unaligned on purpose: a received buffer promises no alignment.
        let mut shifted = vec![0u8];
        shifted.extend_from_slice(&buf);
        let (back, rest) = decode::<StepHeader, f32>(&shifted[1..]).unwrap();
        assert_eq!(bytemuck::bytes_of(&back), bytemuck::bytes_of(&h));
        let floats: Vec<f32> = rest.chunks_exact(4).map(|c| f32::from_ne_bytes(c.try_into().unwrap())).collect();
        assert_eq!(floats, payload);
        assert!(decode::<StepHeader, f32>(&buf[..10]).is_none(), "shorter than the header");
        assert!(decode::<StepHeader, f32>(&buf[..buf.len() - 1]).is_none(), "a torn float");
    }

    /// The sizes the README quotes for the bytes on the wire.
    #[test]
    fn header_sizes_are_the_documented_ones() {
        assert_eq!(size_of::<StepHeader>(), 176);
        assert_eq!(size_of::<ActionHeader>(), 88);
        assert_eq!(shared::ipc::payload::StepLayout::new(1).len(), 45);
        assert_eq!(shared::ipc::payload::ActionLayout::new(1, 4).len(), 34);
    }

    #[test]
    fn keys_parse_back() {
        let k = Keys::new("run-00ff");
        assert_eq!(k.parse_a2b(&k.actions(12)), Some(A2b::Actions(12)));
        assert_eq!(k.parse_a2b(&k.event(0)), Some(A2b::Event(0)));
        assert_eq!(k.parse_a2b(&k.status()), Some(A2b::Status));
        assert_eq!(k.parse_a2b(&k.stop()), Some(A2b::Stop));
        assert_eq!(k.parse_a2b(&k.steps()), None);
        assert_eq!(Keys::new("other").parse_a2b(&k.status()), None, "another run's key");
    }

    #[test]
    fn a_mismatched_host_is_refused_naming_both_versions() {
        assert!(refusal(&Hello::new(None), "r").is_none());
        let old = Hello { version: "0.0.9".into(), ..Hello::new(None) };
        let why = refusal(&old, "r").unwrap();
        assert!(why.contains("0.0.9") && why.contains(env!("CARGO_PKG_VERSION")), "{why}");
        let other_layout = Hello { layout: 1, ..Hello::new(None) };
        assert!(refusal(&other_layout, "r").unwrap().contains("layout"));
        let other_run = Hello::new(Some("x".into()));
        assert!(refusal(&other_run, "r").unwrap().contains("run x"));
    }
}
