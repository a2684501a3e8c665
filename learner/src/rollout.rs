//! Rollout storage: the step and action samples of every worker, cut into segments, held in
//! shared memory (never copied) until the update that trains on them is done.
//!
//! A worker's stream is a sequence of step samples (seq 0, 1, …) and the actor's answers (action
//! samples with the same seq). Step sample `n` carries the observation the chunk `n` starts
//! from, and the rewards of chunk `n − 1`. Segment `s` of a worker is the T chunk steps whose
//! observations are tagged `(segment s, step 0..T)`; it is complete when the learner holds
//!
//! - the T step samples `(s, 0..T)` and their T action samples, and
//! - the next step sample `(s + 1, 0)`: the rewards of the last chunk and the bootstrap
//!   observation. The same sample is step 0 of segment `s + 1`; both segments share it.
//!
//! A worker that was restarted sends a new incarnation, from seq 0; what the old incarnation
//! left unfinished is dropped and counted as a lost segment.

use std::collections::VecDeque;
use std::rc::Rc;

use iceoryx2::sample::Sample;
use shared::ipc::payload::{ActionHeader, StepHeader};
use shared::ipc::Ipc;

/// A step sample held in place.
pub type StepSample = Sample<Ipc, [f32], StepHeader>;
/// An action sample held in place.
pub type ActionSample = Sample<Ipc, [f32], ActionHeader>;

/// One complete segment of one worker: T chunk steps.
pub struct Segment {
    /// Worker slot.
    pub worker: usize,
    /// Segment index.
    pub index: u64,
    /// T + 1 step samples: `steps[t]` has the observation of chunk t, `steps[t + 1]` its rewards.
    pub steps: Vec<Rc<StepSample>>,
    /// T action samples: `actions[t]` drove chunk t.
    pub actions: Vec<ActionSample>,
}

impl Segment {
    /// Chunk steps (T).
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// True if the segment has no chunk steps.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Oldest and newest policy version that produced this segment's actions.
    pub fn versions(&self) -> (u64, u64) {
        let it = self.actions.iter().map(|a| a.user_header().version);
        (it.clone().min().unwrap_or(0), it.max().unwrap_or(0))
    }
}

/// What a pushed sample did to the stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pushed {
    /// Appended in order.
    Appended,
    /// A new incarnation of the worker began; the old one's unfinished segment, if any, was
    /// dropped.
    Restarted {
        /// The old incarnation and the index of the segment it had started and not finished.
        lost: Option<(u32, u64)>,
    },
    /// From an older incarnation than the one in progress, or a re-send of a sample already
    /// held: ignored.
    Stale,
    /// Out of order, or the re-send of a step that never arrived (it can happen only when a
    /// bridge to another host died with samples in flight): the stream was reset.
    Gap {
        /// Seq expected.
        expected: u64,
        /// Seq received.
        got: u64,
    },
}

/// One worker's samples, in seq order.
pub struct WorkerStream {
    worker: usize,
    segment_len: usize,
    incarnation: Option<u32>,
    /// Step samples from seq `steps_base` on.
    steps: VecDeque<Rc<StepSample>>,
    steps_base: u64,
    /// Action samples from seq `actions_base` on.
    actions: VecDeque<ActionSample>,
    actions_base: u64,
    /// Last time this stream received anything.
    pub last_seen: std::time::Instant,
}

impl WorkerStream {
    /// An empty stream for worker slot `worker`, segments of `segment_len` chunk steps.
    pub fn new(worker: usize, segment_len: usize) -> Self {
        Self {
            worker,
            segment_len,
            incarnation: None,
            steps: VecDeque::new(),
            steps_base: 0,
            actions: VecDeque::new(),
            actions_base: 0,
            last_seen: std::time::Instant::now(),
        }
    }

    /// Samples of this stream currently held.
    pub fn held(&self) -> (usize, usize) {
        (self.steps.len(), self.actions.len())
    }

    /// Switches to `incarnation` if it is newer; returns `None` if the sample is stale.
    fn enter(&mut self, incarnation: u32) -> Option<Pushed> {
        match self.incarnation {
            Some(cur) if incarnation < cur => None,
            Some(cur) if incarnation == cur => Some(Pushed::Appended),
            old => {
                let lost = self.unfinished_segment().zip(old).map(|(s, inc)| (inc, s));
                self.reset(Some(incarnation));
                Some(if old.is_some() { Pushed::Restarted { lost } } else { Pushed::Appended })
            }
        }
    }

    /// Index of the segment started (more than its first step sample held) but not complete.
    fn unfinished_segment(&self) -> Option<u64> {
        let s = self.steps.front()?.user_header();
        let only_boundary = self.steps.len() == 1 && s.step_in_segment == 0 && self.actions.is_empty();
        (!only_boundary).then_some(s.segment)
    }

    fn reset(&mut self, incarnation: Option<u32>) {
        self.incarnation = incarnation;
        self.steps.clear();
        self.actions.clear();
        self.steps_base = 0;
        self.actions_base = 0;
    }

    /// Adds a step sample.
    pub fn push_step(&mut self, s: StepSample) -> Pushed {
        self.last_seen = std::time::Instant::now();
        let h = *s.user_header();
        let Some(mut result) = self.enter(h.incarnation) else { return Pushed::Stale };
        let expected = self.steps_base + self.steps.len() as u64;
        if self.steps.is_empty() && self.actions.is_empty() {
            self.steps_base = h.seq;
            self.actions_base = h.seq;
        } else if h.seq < expected {
            return Pushed::Stale; // a re-send (to a restarted actor) of a step already held
        } else if h.seq != expected || h.resend != 0 {
            // A re-send of a step this stream never received (it was lost on its way, in a
            // bridge to another host that died): its observation is good, but the rewards of
            // the chunk before it are gone, so the stream starts again from it.
            self.reset(Some(h.incarnation));
            self.steps_base = h.seq;
            self.actions_base = h.seq;
            result = Pushed::Gap { expected, got: h.seq };
        }
        self.steps.push_back(Rc::new(s));
        result
    }

    /// Adds an action sample.
    pub fn push_action(&mut self, a: ActionSample) -> Pushed {
        self.last_seen = std::time::Instant::now();
        let h = *a.user_header();
        let Some(result) = self.enter(h.incarnation) else { return Pushed::Stale };
        let expected = self.actions_base + self.actions.len() as u64;
        if h.seq < expected {
            return Pushed::Stale; // an answer to a step that was already dropped
        }
        if self.actions.is_empty() && h.seq >= self.actions_base {
            // Actions before the first held step (the stream was trimmed) are skipped.
            self.actions_base = h.seq;
        } else if h.seq != expected {
            let got = h.seq;
            self.reset(Some(h.incarnation));
            return Pushed::Gap { expected, got };
        }
        self.actions.push_back(a);
        result
    }

    /// Index of the oldest segment that starts at the front of the stream, if complete.
    fn front_segment(&self) -> Option<u64> {
        let first = self.steps.front()?.user_header();
        if first.step_in_segment != 0 || self.actions_base != self.steps_base {
            return None;
        }
        let t = self.segment_len;
        (self.steps.len() > t && self.actions.len() >= t).then_some(first.segment)
    }

    /// Drops samples at the front until the stream starts at step 0 of a segment (a restarted
    /// or late-joined stream may begin mid-segment only after a gap).
    fn align(&mut self) {
        while let Some(s) = self.steps.front() {
            if s.user_header().step_in_segment == 0 {
                break;
            }
            self.steps.pop_front();
            self.steps_base += 1;
        }
        while self.actions_base < self.steps_base && !self.actions.is_empty() {
            self.actions.pop_front();
            self.actions_base += 1;
        }
        if self.actions.is_empty() {
            self.actions_base = self.actions_base.max(self.steps_base);
        }
    }

    /// The oldest complete segment's index, if any.
    pub fn ready(&mut self) -> Option<u64> {
        self.align();
        self.front_segment()
    }

    /// The segment of the oldest sample held (after dropping a partial segment at the front):
    /// when it is past the one a learner waits for, that one will never come from this stream
    /// (it was lost in a gap, or the worker joined later).
    pub fn first_segment(&mut self) -> Option<u64> {
        self.align();
        Some(self.steps.front()?.user_header().segment)
    }

    /// Takes the oldest complete segment out of the stream (its boundary sample stays, as step
    /// 0 of the next segment).
    pub fn take(&mut self) -> Option<Segment> {
        let index = self.ready()?;
        let t = self.segment_len;
        let mut steps: Vec<Rc<StepSample>> = self.steps.drain(..t).collect();
        steps.push(self.steps.front().expect("boundary sample held").clone());
        let actions: Vec<ActionSample> = self.actions.drain(..t).collect();
        self.steps_base += t as u64;
        self.actions_base += t as u64;
        Some(Segment { worker: self.worker, index, steps, actions })
    }
}

// ---------------------------------------------------------------------------------------------
// What the algorithm reads: the `Rollout` trait, over shared memory or plain buffers
// ---------------------------------------------------------------------------------------------

/// One iteration's data as [`crate::ppo::Ppo::update`] reads it: `segments()` segments of
/// `chunk_steps()` chunk steps, each a step payload and an action payload in the layouts of
/// [`shared::ipc::payload::StepLayout`] and [`ActionLayout`](shared::ipc::payload::ActionLayout).
///
/// ```text
/// step(s, 0)   action(s, 0)   step(s, 1)   action(s, 1)   …   action(s, T−1)   step(s, T)
/// obs₀         chunk 0        rewards of   chunk 1            chunk T−1        rewards of
///                             chunk 0, obs₁                                    chunk T−1, obs_T
/// ```
///
/// The learner's [`Segment`]s implement it over the samples held in shared memory; tests and
/// `liftrl bench policy` use [`RolloutBuf`], the same layout in plain memory.
pub trait Rollout {
    /// Segments S.
    fn segments(&self) -> usize;
    /// Chunk steps T of every segment.
    fn chunk_steps(&self) -> usize;
    /// Step payload `t ∈ 0..=T` of segment `s`.
    fn step(&self, s: usize, t: usize) -> &[f32];
    /// Action payload `t ∈ 0..T` of segment `s`.
    fn action(&self, s: usize, t: usize) -> &[f32];
    /// (worker, segment index) of segment `s`, for error messages.
    fn origin(&self, s: usize) -> (usize, u64);
}

impl Rollout for [Segment] {
    fn segments(&self) -> usize {
        self.len()
    }
    fn chunk_steps(&self) -> usize {
        self.first().map_or(0, Segment::len)
    }
    fn step(&self, s: usize, t: usize) -> &[f32] {
        self[s].steps[t].payload()
    }
    fn action(&self, s: usize, t: usize) -> &[f32] {
        self[s].actions[t].payload()
    }
    fn origin(&self, s: usize) -> (usize, u64) {
        (self[s].worker, self[s].index)
    }
}

/// A [`Rollout`] in plain memory: S segments × (T + 1) step payloads and S × T action payloads.
#[derive(Clone, Debug)]
pub struct RolloutBuf {
    /// Step layout (envs).
    pub step_layout: shared::ipc::payload::StepLayout,
    /// Action layout (envs, k).
    pub action_layout: shared::ipc::payload::ActionLayout,
    segments: usize,
    chunk_steps: usize,
    steps: Vec<f32>,
    actions: Vec<f32>,
}

impl RolloutBuf {
    /// Zeroed storage for `segments` segments of `chunk_steps` chunk steps of `envs` envs.
    pub fn new(segments: usize, chunk_steps: usize, envs: usize, chunk_len: usize) -> Self {
        let step_layout = shared::ipc::payload::StepLayout::new(envs);
        let action_layout = shared::ipc::payload::ActionLayout::new(envs, chunk_len);
        Self {
            steps: vec![0.0; segments * (chunk_steps + 1) * step_layout.len()],
            actions: vec![0.0; segments * chunk_steps * action_layout.len()],
            step_layout,
            action_layout,
            segments,
            chunk_steps,
        }
    }

    /// Mutable step payload `t ∈ 0..=T` of segment `s`.
    pub fn step_mut(&mut self, s: usize, t: usize) -> shared::ipc::payload::StepViewMut<'_> {
        let n = self.step_layout.len();
        let i = s * (self.chunk_steps + 1) + t;
        self.step_layout.view_mut(&mut self.steps[i * n..(i + 1) * n])
    }

    /// Mutable action payload `t ∈ 0..T` of segment `s`.
    pub fn action_mut(&mut self, s: usize, t: usize) -> shared::ipc::payload::ActionViewMut<'_> {
        let n = self.action_layout.len();
        let i = s * self.chunk_steps + t;
        self.action_layout.view_mut(&mut self.actions[i * n..(i + 1) * n])
    }
}

impl Rollout for RolloutBuf {
    fn segments(&self) -> usize {
        self.segments
    }
    fn chunk_steps(&self) -> usize {
        self.chunk_steps
    }
    fn step(&self, s: usize, t: usize) -> &[f32] {
        let n = self.step_layout.len();
        let i = s * (self.chunk_steps + 1) + t;
        &self.steps[i * n..(i + 1) * n]
    }
    fn action(&self, s: usize, t: usize) -> &[f32] {
        let n = self.action_layout.len();
        let i = s * self.chunk_steps + t;
        &self.actions[i * n..(i + 1) * n]
    }
    fn origin(&self, s: usize) -> (usize, u64) {
        (s, 0)
    }
}
