//! The payloads: `#[repr(C)]` headers plus flat `f32` slices in struct-of-arrays layout.
//!
//! A payload is written once, in place, by its producer into a loaned shared-memory sample and
//! read in place by every consumer; nothing here is serialised. Counts and flags travel as `f32`
//! (exact for integers below 2^24) so that one slice type serves every field.
//!
//! | service            | header             | slice layout                        | producer → consumers          |
//! |--------------------|--------------------|-------------------------------------|-------------------------------|
//! | `steps`            | [`StepHeader`]     | [`StepLayout`] (E envs)             | each simworker → actor, learner |
//! | `actions/<w>`      | [`ActionHeader`]   | [`ActionLayout`] (E envs × k)       | actor → simworker w, learner  |
//! | `weights`          | [`WeightsHeader`]  | the model's flat parameter slab     | learner, `liftrl swap` → actor |
//! | `actor_status`     | [`ActorStatus`]    | empty                               | actor → launcher, `swap`      |
//! | `metrics`          | [`IterationMetrics`]| empty                              | learner → launcher            |

use core::ops::Range;

use iceoryx2::prelude::ZeroCopySend;

use crate::layout::{ACT_DIM, OBS_DIM};

/// Wall-clock nanoseconds since the Unix epoch: comparable between processes on one machine,
/// used to time the transport stage.
pub fn now_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

/// CPU time this process has used so far, all its threads, in nanoseconds
/// (`CLOCK_PROCESS_CPUTIME_ID`; 0 where the clock is unavailable). Differences of it are what a
/// stage cost in CPU, unlike wall-clock stage times, which grow when the stage shares a core.
pub fn process_cpu_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid, writable timespec; the call only writes it.
    if unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) } != 0 {
        return 0;
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// This process's CPU time in laps: each [`lap`](Self::lap) returns the CPU nanoseconds since
/// the previous one (or since [`start`](Self::start)). What the `cpu_ns` header fields and the
/// learner's `perf/learner_cpu_s` are made of.
#[derive(Clone, Copy, Debug)]
pub struct CpuLap(u64);

impl CpuLap {
    /// A lap that begins now.
    pub fn start() -> Self {
        Self(process_cpu_ns())
    }

    /// CPU nanoseconds since the last lap; the next lap begins now.
    pub fn lap(&mut self) -> u64 {
        let now = process_cpu_ns();
        let ns = now.saturating_sub(self.0);
        self.0 = now;
        ns
    }
}

/// Fixed-size, NUL-padded UTF-8 text for headers (a refusal reason, a checkpoint name).
#[repr(C)]
#[derive(Clone, Copy, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("liftrl::Text256")]
pub struct Text256 {
    bytes: [u8; 256],
}

impl Text256 {
    /// Empty text.
    pub const EMPTY: Text256 = Text256 { bytes: [0; 256] };

    /// Copies `s`, cut at a character boundary to fit 255 bytes.
    pub fn new(s: &str) -> Self {
        let mut t = Self::EMPTY;
        let mut end = s.len().min(255);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        t.bytes[..end].copy_from_slice(&s.as_bytes()[..end]);
        t
    }

    /// The text up to the first NUL.
    pub fn as_str(&self) -> &str {
        let end = self.bytes.iter().position(|&b| b == 0).unwrap_or(self.bytes.len());
        core::str::from_utf8(&self.bytes[..end]).unwrap_or("<invalid utf-8>")
    }
}

impl Default for Text256 {
    fn default() -> Self {
        Self::EMPTY
    }
}

impl core::fmt::Debug for Text256 {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{:?}", self.as_str())
    }
}

// ---------------------------------------------------------------------------------------------
// steps: simworker → actor, learner
// ---------------------------------------------------------------------------------------------

/// Header of one step batch: the state of a worker's E envs after it played a chunk, plus what
/// that chunk earned. Sample `seq` carries the observation the actor answers with action
/// sample `seq`; the reward fields describe the chunk driven by action sample `seq − 1`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("liftrl::StepHeader")]
pub struct StepHeader {
    /// Worker slot, `0..workers`.
    pub worker: u32,
    /// How many times this worker slot was (re)started before this process; a consumer that
    /// sees a new incarnation knows the previous one's unfinished segment is lost.
    pub incarnation: u32,
    /// Step counter of this incarnation, from 0, +1 per sample.
    pub seq: u64,
    /// Rollout segment this sample's observation starts a chunk of (= the learner iteration
    /// that will train on it).
    pub segment: u64,
    /// Position inside the segment, `0..=segment_len`. The sample at `segment_len` only closes
    /// the segment (rewards + bootstrap observation); the same physical state is step 0 of the
    /// next segment, which is sent as its own sample.
    pub step_in_segment: u32,
    /// Envs in this batch (E).
    pub envs: u32,
    /// Chunk length k the worker plays open-loop.
    pub chunk_len: u32,
    /// 1 if the reward fields are valid (every sample but the first of an incarnation).
    pub has_reward: u32,
    /// The actor must answer with a policy version at least this new (the policy-lag bound).
    pub min_version: u64,
    /// Control steps played for this sample's reward fields, summed over envs.
    pub env_steps: u64,
    /// Nanoseconds of physics (apply actions, step, observe, reward, reset) for that chunk.
    pub sim_ns: u64,
    /// Nanoseconds the worker waited for the actions of that chunk.
    pub wait_ns: u64,
    /// Envs reset because their state or actions were not finite (cumulative, this incarnation).
    pub nonfinite_resets: u64,
    /// [`now_ns`] just before `send()`.
    pub sent_at_ns: u64,
    /// [`now_ns`] when the worker took the action sample that drove the chunk whose rewards
    /// this sample carries (0 if none): with that sample's `sent_at_ns` it times the
    /// actor → worker leg of the transport.
    pub actions_received_at_ns: u64,
    /// `sent_at_ns` of that action sample.
    pub actions_sent_at_ns: u64,
    /// 1 if this re-sends the previous sample's observation (to a restarted actor); consumers
    /// that already have this seq ignore it.
    pub resend: u32,
    /// Padding.
    pub _pad: u32,
    /// Payload bytes the worker copied into this sample unchanged from memory of its own: per
    /// env, the 27 observation floats taken from the env's state as they are (velocities,
    /// cube, goal, orientation, last action) and the 9 scalars of the chunk's outcome; the
    /// joint positions are computed into the sample.
    pub payload_copied_bytes: u64,
    /// CPU time of the worker process, all its threads ([`process_cpu_ns`]), since it sent its
    /// previous sample: the physics of the chunk this sample closes and everything else the
    /// worker did for it (waiting on events, loaning, sending). 0 in an incarnation's first
    /// sample.
    pub cpu_ns: u64,
    /// Each weighted reward term (`scale · weight · term`, in [`REWARD_TERMS`] order) summed
    /// over the envs and the control steps of the chunk this sample closes, undiscounted: the
    /// six add up to the chunk's undiscounted reward. Zero where `has_reward` is 0.
    ///
    /// [`REWARD_TERMS`]: crate::layout::REWARD_TERMS
    pub reward_terms: [f64; crate::layout::REWARD_TERMS.len()],
}

/// Slice layout of a step batch with E envs (struct of arrays, each field E × width floats).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StepLayout {
    /// Envs in the batch.
    pub envs: usize,
}

/// Read-only view of a step batch's slice.
#[derive(Debug)]
pub struct StepView<'a> {
    /// (E, 36) observation after the chunk (first observation of a new episode where one ended).
    pub obs: &'a [f32],
    /// (E,) Σⱼ γʲ rⱼ over the control steps the chunk played.
    pub reward: &'a [f32],
    /// (E,) control steps actually played (1..=k; fewer when the episode ended inside the chunk).
    pub steps: &'a [f32],
    /// (E,) 1 if the episode ended by failure (cube dropped): no bootstrap.
    pub terminated: &'a [f32],
    /// (E,) 1 if the episode ended by time-out: bootstrap the value.
    pub truncated: &'a [f32],
    /// (E,) return of the episode that just ended (valid where terminated or truncated).
    pub ep_return: &'a [f32],
    /// (E,) length in control steps of the episode that just ended.
    pub ep_length: &'a [f32],
    /// (E,) 1 if the episode that just ended succeeded.
    pub ep_success: &'a [f32],
    /// (E,) 1 if the cube was held up (`env.lift_hold_steps` in a row) in the episode that
    /// just ended.
    pub ep_lifted: &'a [f32],
    /// (E,) 1 if the cube rose above the lift height at some step of that episode.
    pub ep_raised: &'a [f32],
}

/// Mutable view of a step batch's slice; field meanings as in [`StepView`].
#[derive(Debug)]
#[allow(missing_docs)]
pub struct StepViewMut<'a> {
    pub obs: &'a mut [f32],
    pub reward: &'a mut [f32],
    pub steps: &'a mut [f32],
    pub terminated: &'a mut [f32],
    pub truncated: &'a mut [f32],
    pub ep_return: &'a mut [f32],
    pub ep_length: &'a mut [f32],
    pub ep_success: &'a mut [f32],
    pub ep_lifted: &'a mut [f32],
    pub ep_raised: &'a mut [f32],
}

impl StepLayout {
    /// Floats per env: observation plus nine scalars.
    pub const PER_ENV: usize = OBS_DIM + 9;

    /// Layout for `envs` envs.
    pub fn new(envs: usize) -> Self {
        Self { envs }
    }

    /// Total floats in the slice.
    pub fn len(&self) -> usize {
        self.envs * Self::PER_ENV
    }

    /// True for a zero-env layout.
    pub fn is_empty(&self) -> bool {
        self.envs == 0
    }

    /// Range of the observation block.
    pub fn obs(&self) -> Range<usize> {
        0..self.envs * OBS_DIM
    }

    /// Splits a slice of [`len`](Self::len) floats into its fields.
    ///
    /// # Panics
    /// If `p.len() != self.len()` (a programming error: the slice was loaned with this layout).
    pub fn view<'a>(&self, p: &'a [f32]) -> StepView<'a> {
        assert_eq!(p.len(), self.len(), "step slice length does not match its layout");
        let (obs, rest) = p.split_at(self.envs * OBS_DIM);
        let mut it = rest.chunks_exact(self.envs);
        let mut next = || it.next().unwrap_or(&[]);
        StepView {
            obs,
            reward: next(),
            steps: next(),
            terminated: next(),
            truncated: next(),
            ep_return: next(),
            ep_length: next(),
            ep_success: next(),
            ep_lifted: next(),
            ep_raised: next(),
        }
    }

    /// Mutable counterpart of [`view`](Self::view).
    ///
    /// # Panics
    /// If `p.len() != self.len()`.
    pub fn view_mut<'a>(&self, p: &'a mut [f32]) -> StepViewMut<'a> {
        assert_eq!(p.len(), self.len(), "step slice length does not match its layout");
        let e = self.envs;
        let (obs, rest) = p.split_at_mut(e * OBS_DIM);
        let (reward, rest) = rest.split_at_mut(e);
        let (steps, rest) = rest.split_at_mut(e);
        let (terminated, rest) = rest.split_at_mut(e);
        let (truncated, rest) = rest.split_at_mut(e);
        let (ep_return, rest) = rest.split_at_mut(e);
        let (ep_length, rest) = rest.split_at_mut(e);
        let (ep_success, rest) = rest.split_at_mut(e);
        let (ep_lifted, ep_raised) = rest.split_at_mut(e);
        debug_assert_eq!(ep_raised.len(), e);
        StepViewMut { obs, reward, steps, terminated, truncated, ep_return, ep_length, ep_success, ep_lifted, ep_raised }
    }
}

// ---------------------------------------------------------------------------------------------
// actions/<w>: actor → simworker w, learner
// ---------------------------------------------------------------------------------------------

/// Header of one action batch: the actor's answer to step sample `seq` of worker `worker`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("liftrl::ActionHeader")]
pub struct ActionHeader {
    /// Worker slot the actions are for.
    pub worker: u32,
    /// Incarnation of the worker whose step sample this answers.
    pub incarnation: u32,
    /// `seq` of the step sample this answers.
    pub seq: u64,
    /// Policy version that produced every action in this batch.
    pub version: u64,
    /// Actor process incarnation (restarts).
    pub actor_incarnation: u32,
    /// Envs (E).
    pub envs: u32,
    /// Chunk length k.
    pub chunk_len: u32,
    /// Padding.
    pub _pad: u32,
    /// [`now_ns`] when the actor took the step sample from its queue.
    pub received_at_ns: u64,
    /// Nanoseconds of inference (normalise, encode, decode k actions, log-prob, value).
    pub infer_ns: u64,
    /// [`now_ns`] just before `send()`.
    pub sent_at_ns: u64,
    /// `sent_at_ns` of the step sample this answers (for the worker's transport timing).
    pub step_sent_at_ns: u64,
    /// Payload bytes the actor copied into this sample from memory of its own: inference
    /// computes actions, log π and V in its workspace and copies them in (k·8 + 2 floats per
    /// env).
    pub payload_copied_bytes: u64,
    /// CPU time of the actor process, all its threads ([`process_cpu_ns`]), since it sent its
    /// previous action sample (to any worker): this batch's inference and whatever else the
    /// actor did in between (receiving, weight swaps).
    pub cpu_ns: u64,
}

/// Slice layout of an action batch: E envs, chunk length k.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ActionLayout {
    /// Envs.
    pub envs: usize,
    /// Chunk length k.
    pub chunk_len: usize,
}

/// Read-only view of an action batch.
#[derive(Debug)]
pub struct ActionView<'a> {
    /// (E, k, 8) actions, env-major then step.
    pub actions: &'a [f32],
    /// (E,) log π(chunk | s) of these actions under the producing policy.
    pub logp: &'a [f32],
    /// (E,) V(s) of the observation.
    pub value: &'a [f32],
}

/// Mutable view of an action batch; fields as in [`ActionView`].
#[derive(Debug)]
#[allow(missing_docs)]
pub struct ActionViewMut<'a> {
    pub actions: &'a mut [f32],
    pub logp: &'a mut [f32],
    pub value: &'a mut [f32],
}

impl ActionLayout {
    /// Layout for `envs` envs and chunk length `chunk_len`.
    pub fn new(envs: usize, chunk_len: usize) -> Self {
        Self { envs, chunk_len }
    }

    /// Total floats.
    pub fn len(&self) -> usize {
        self.envs * (self.chunk_len * ACT_DIM + 2)
    }

    /// True for a zero-env layout.
    pub fn is_empty(&self) -> bool {
        self.envs == 0
    }

    /// Splits a slice into its fields.
    ///
    /// # Panics
    /// If `p.len() != self.len()`.
    pub fn view<'a>(&self, p: &'a [f32]) -> ActionView<'a> {
        assert_eq!(p.len(), self.len(), "action slice length does not match its layout");
        let (actions, rest) = p.split_at(self.envs * self.chunk_len * ACT_DIM);
        let (logp, value) = rest.split_at(self.envs);
        ActionView { actions, logp, value }
    }

    /// Mutable counterpart of [`view`](Self::view).
    ///
    /// # Panics
    /// If `p.len() != self.len()`.
    pub fn view_mut<'a>(&self, p: &'a mut [f32]) -> ActionViewMut<'a> {
        assert_eq!(p.len(), self.len(), "action slice length does not match its layout");
        let (actions, rest) = p.split_at_mut(self.envs * self.chunk_len * ACT_DIM);
        let (logp, value) = rest.split_at_mut(self.envs);
        ActionViewMut { actions, logp, value }
    }
}

// ---------------------------------------------------------------------------------------------
// weights: learner / swap → actor
// ---------------------------------------------------------------------------------------------

/// Who published a weights sample.
pub mod weights_source {
    /// The learner, after an update.
    pub const LEARNER: u32 = 0;
    /// `liftrl swap`, from a checkpoint file.
    pub const SWAP: u32 = 1;
}

/// Header of a weights sample; the slice is the model's flat parameter slab (its layout is the
/// model's, identified by `fingerprint`).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("liftrl::WeightsHeader")]
pub struct WeightsHeader {
    /// Policy version: the learner's update count; a swap uses the newest version it saw + 1.
    pub version: u64,
    /// Fingerprint of the model configuration (architecture + parameter layout). The actor
    /// refuses a sample whose fingerprint differs from its own model's.
    pub fingerprint: u64,
    /// Floats in the slice.
    pub n_floats: u64,
    /// [`weights_source`] constant.
    pub source: u32,
    /// Padding.
    pub _pad: u32,
    /// [`now_ns`] at publication.
    pub published_at_ns: u64,
    /// Human-readable origin (checkpoint path for swaps), for messages.
    pub origin: Text256,
}

// ---------------------------------------------------------------------------------------------
// actor_status: actor → anyone (history 1)
// ---------------------------------------------------------------------------------------------

/// The actor's state, republished after every weights sample it handles (accepted or refused)
/// and whenever it (re)starts.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("liftrl::ActorStatus")]
pub struct ActorStatus {
    /// Version of the policy in use.
    pub version: u64,
    /// Weights samples accepted so far by this actor process.
    pub accepted: u64,
    /// Weights samples refused so far.
    pub refused: u64,
    /// Inference batches run so far.
    pub batches: u64,
    /// Actor process incarnation.
    pub actor_incarnation: u32,
    /// 1 if the last weights sample handled was refused.
    pub last_refused: u32,
    /// Version carried by the last weights sample handled.
    pub last_handled_version: u64,
    /// Why the last refused sample was refused.
    pub last_refusal: Text256,
}

// ---------------------------------------------------------------------------------------------
// metrics: learner → launcher
// ---------------------------------------------------------------------------------------------

/// One learner iteration's summary, for the live display (the metrics CSV has more columns).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("liftrl::IterationMetrics")]
pub struct IterationMetrics {
    /// Iteration just finished (1-based).
    pub iteration: u64,
    /// Control steps collected so far, all envs.
    pub env_steps: u64,
    /// Env-steps/s over the last iteration (wall clock).
    pub env_steps_per_s: f32,
    /// Env-steps/s the iteration's work would run at with every core busy (its CPU cost:
    /// workers, actor and learner; NaN if unmeasured).
    pub bound_env_steps_per_s: f32,
    /// Mean return of episodes finished in the iteration's data (NaN if none).
    pub mean_return: f32,
    /// Success rate of those episodes (NaN if none).
    pub success_rate: f32,
    /// Lift rate of those episodes (NaN if none).
    pub lift_rate: f32,
    /// Policy lag (learner version − producing version) over the trained chunks: min, mean, max.
    pub lag_min: f32,
    /// See `lag_min`.
    pub lag_mean: f32,
    /// See `lag_min`.
    pub lag_max: f32,
    /// Segments lost (worker died mid-segment) so far.
    pub lost_segments: u64,
    /// Segments dropped for exceeding the policy-lag bound so far.
    pub dropped_segments: u64,
    /// Policy version in use after this iteration.
    pub policy_version: u64,
    /// The critic's explained variance on this iteration's returns (NaN before any update).
    pub explained_variance: f32,
    /// Closed-form chunk KL between the weights before and after the update.
    pub update_kl: f32,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn process_cpu_clock_advances_with_work() {
        let t0 = process_cpu_ns();
        assert!(t0 > 0, "CLOCK_PROCESS_CPUTIME_ID unavailable");
        // Busy work advances it (the loop ends once it has, or fails after 20 s of wall time).
        let (start, t1) = (std::time::Instant::now(), t0);
        let mut x = 1u64;
        while process_cpu_ns() - t1 < 20_000_000 {
            for _ in 0..10_000 {
                x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
            }
            assert!(start.elapsed().as_secs() < 20, "20 ms of busy work never showed on the CPU clock");
        }
    }

    #[test]
    fn step_views_tile_the_slice() {
        let l = StepLayout::new(3);
        let mut p: Vec<f32> = (0..l.len()).map(|i| i as f32).collect();
        {
            let v = l.view_mut(&mut p);
            v.ep_raised[2] = -1.0;
            v.obs[0] = -2.0;
            v.reward[0] = -3.0;
        }
        assert_eq!(p[l.len() - 1], -1.0);
        assert_eq!(p[0], -2.0);
        assert_eq!(p[3 * OBS_DIM], -3.0);
        let v = l.view(&p);
        assert_eq!(v.obs.len(), 3 * OBS_DIM);
        for f in [v.reward, v.steps, v.terminated, v.truncated, v.ep_return, v.ep_length, v.ep_success, v.ep_lifted, v.ep_raised] {
            assert_eq!(f.len(), 3);
        }
        assert_eq!(v.steps[0], (3 * OBS_DIM + 3) as f32);
    }

    #[test]
    fn action_views_tile_the_slice() {
        let l = ActionLayout::new(2, 4);
        let p: Vec<f32> = (0..l.len()).map(|i| i as f32).collect();
        let v = l.view(&p);
        assert_eq!(v.actions.len(), 2 * 4 * ACT_DIM);
        assert_eq!(v.logp, &[64.0, 65.0]);
        assert_eq!(v.value, &[66.0, 67.0]);
    }

    #[test]
    fn text_is_cut_at_a_char_boundary() {
        let long = "é".repeat(200); // 400 bytes
        let t = Text256::new(&long);
        assert!(t.as_str().len() <= 255);
        assert!(t.as_str().chars().all(|c| c == 'é'));
        assert_eq!(Text256::new("refused: shape").as_str(), "refused: shape");
    }
}
