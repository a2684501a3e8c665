//! Segment assembly over real iceoryx2 samples (one process stands in for worker, actor and
//! learner).

use std::time::Instant;

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use learner::rollout::{Pushed, WorkerStream};
use shared::ipc::payload::{ActionHeader, StepHeader};
use shared::ipc::{stream_publisher, stream_subscriber, Backpressure, Ipc, RunId, RunServices, TransportLimits};

const T: usize = 3;
const LIMITS: TransportLimits = TransportLimits { workers: 1, segment_len: T, max_policy_lag: 1 };

struct Rig {
    _svc: RunServices,
    step_pub: Publisher<Ipc, [f32], StepHeader>,
    act_pub: Publisher<Ipc, [f32], ActionHeader>,
    step_sub: Subscriber<Ipc, [f32], StepHeader>,
    act_sub: Subscriber<Ipc, [f32], ActionHeader>,
}

fn rig(tag: &str) -> Rig {
    shared::ipc::init_logging();
    let dir = std::env::temp_dir().join(format!("liftrl-rollout-{tag}-{}-{:?}", std::process::id(), Instant::now()));
    let svc = RunServices::new(RunId::for_run_dir(&dir), LIMITS, "all").unwrap();
    let steps = svc.steps().unwrap();
    let actions = svc.actions(0).unwrap();
    let step_sub = stream_subscriber(&steps, LIMITS.stream_buffer()).unwrap();
    let act_sub = stream_subscriber(&actions, LIMITS.stream_buffer()).unwrap();
    let bp = Backpressure::default();
    let step_pub = stream_publisher(&steps, 4, &bp).unwrap();
    let act_pub = stream_publisher(&actions, 4, &bp).unwrap();
    Rig { _svc: svc, step_pub, act_pub, step_sub, act_sub }
}

impl Rig {
    /// Worker sends step `seq` (segment, step), actor answers it with `version`; both land in
    /// the stream.
    fn exchange(&self, stream: &mut WorkerStream, incarnation: u32, seq: u64, segment: u64, step: u32, version: u64) -> (Pushed, Pushed) {
        self.exchange_as(stream, StepHeader { incarnation, seq, segment, step_in_segment: step, envs: 1, ..Default::default() }, version)
    }

    /// The same with the step header given whole.
    fn exchange_as(&self, stream: &mut WorkerStream, h: StepHeader, version: u64) -> (Pushed, Pushed) {
        let (incarnation, seq) = (h.incarnation, h.seq);
        let mut s = self.step_pub.loan_slice_uninit(4).unwrap().write_from_fn(|_| seq as f32);
        *s.user_header_mut() = h;
        s.send().unwrap();
        let mut a = self.act_pub.loan_slice_uninit(4).unwrap().write_from_fn(|_| seq as f32);
        *a.user_header_mut() = ActionHeader { incarnation, seq, version, envs: 1, ..Default::default() };
        a.send().unwrap();
        let ps = stream.push_step(self.step_sub.receive().unwrap().unwrap());
        let pa = stream.push_action(self.act_sub.receive().unwrap().unwrap());
        (ps, pa)
    }
}

#[test]
fn segments_come_out_whole_in_order_and_share_their_boundary() {
    let r = rig("order");
    let mut st = WorkerStream::new(0, T);
    let mut seq = 0;
    for segment in 0..3u64 {
        for step in 0..T as u32 {
            r.exchange(&mut st, 0, seq, segment, step, segment);
            seq += 1;
            // A segment is not complete before the next segment's first step arrives.
            if segment == 0 {
                assert!(st.ready().is_none());
            }
        }
    }
    // Steps of segments 0, 1, 2 are held; 0 and 1 are complete (2 lacks its boundary).
    let s0 = st.take().expect("segment 0");
    let s1 = st.take().expect("segment 1");
    assert!(st.take().is_none());
    assert_eq!((s0.index, s1.index), (0, 1));
    assert_eq!(s0.steps.len(), T + 1);
    assert_eq!(s0.actions.len(), T);
    for (t, a) in s0.actions.iter().enumerate() {
        assert_eq!(a.user_header().seq, t as u64);
        assert_eq!(s0.steps[t].user_header().seq, t as u64);
    }
    // The boundary of segment 0 is step 0 of segment 1, the very same sample.
    assert!(std::rc::Rc::ptr_eq(&s0.steps[T], &s1.steps[0]));
    assert_eq!(s1.versions(), (1, 1));
}

#[test]
fn a_restart_drops_and_counts_the_unfinished_segment_and_ignores_the_old_incarnation() {
    let r = rig("restart");
    let mut st = WorkerStream::new(0, T);
    r.exchange(&mut st, 0, 0, 0, 0, 0);
    r.exchange(&mut st, 0, 1, 0, 1, 0);
    // Worker 0 dies mid-segment; incarnation 1 starts over at segment 5 (the learner's version).
    let (p, _) = r.exchange(&mut st, 1, 0, 5, 0, 5);
    assert_eq!(p, Pushed::Restarted { lost: Some((0, 0)) });
    // A late answer to the dead incarnation is ignored.
    let (ps, pa) = r.exchange(&mut st, 0, 2, 0, 2, 0);
    assert_eq!((ps, pa), (Pushed::Stale, Pushed::Stale));
    for (seq, step) in [(1u64, 1u32), (2, 2)] {
        r.exchange(&mut st, 1, seq, 5, step, 5);
    }
    r.exchange(&mut st, 1, 3, 6, 0, 5);
    let s = st.take().expect("segment 5 of incarnation 1");
    assert_eq!(s.index, 5);
    assert_eq!(s.steps[0].user_header().incarnation, 1);
}

/// A re-send of a step the stream already holds is ignored; a re-send of one it never received
/// (lost in a bridge that died) resets the stream: the chunk before it has no rewards.
#[test]
fn a_resend_of_a_step_that_never_arrived_resets_the_stream() {
    let r = rig("resend");
    let mut st = WorkerStream::new(0, T);
    let h = |seq: u64, resend: u32| StepHeader {
        seq,
        segment: seq / T as u64,
        step_in_segment: (seq % T as u64) as u32,
        envs: 1,
        resend,
        ..Default::default()
    };
    for seq in 0..2 {
        assert_eq!(r.exchange_as(&mut st, h(seq, 0), 0).0, Pushed::Appended);
    }
    // seq 1 again, re-sent: already held.
    let mut s = r.step_pub.loan_slice_uninit(4).unwrap().write_from_fn(|_| 1.0);
    *s.user_header_mut() = h(1, 1);
    s.send().unwrap();
    assert_eq!(st.push_step(r.step_sub.receive().unwrap().unwrap()), Pushed::Stale);
    // seq 2 never arrived; its re-send does: a gap, not an append.
    assert_eq!(r.exchange_as(&mut st, h(2, 1), 0).0, Pushed::Gap { expected: 2, got: 2 });
    assert_eq!(st.held(), (1, 1), "the stream restarts from the re-sent step");
    // and goes on from there.
    assert_eq!(r.exchange_as(&mut st, h(3, 0), 0).0, Pushed::Appended);
}
