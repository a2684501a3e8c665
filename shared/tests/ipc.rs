//! The transport's contract, in one process: several nodes stand in for several processes.

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use shared::ipc::payload::{StepHeader, StepLayout, WeightsHeader};
use shared::ipc::{event, stream_publisher, stream_subscriber, Backpressure, RunId, RunServices, TransportLimits};

fn unique_run(tag: &str) -> RunId {
    let dir = std::env::temp_dir().join(format!("liftrl-ipc-test-{tag}-{}-{:?}", std::process::id(), Instant::now()));
    RunId::for_run_dir(&dir)
}

const LIMITS: TransportLimits = TransportLimits { workers: 2, segment_len: 3, max_policy_lag: 1 };

#[test]
fn run_ids_differ_by_folder_and_repeat_for_one_folder() {
    let a = RunId::for_run_dir(std::path::Path::new("/tmp/x/runs/demo"));
    let b = RunId::for_run_dir(std::path::Path::new("/tmp/y/runs/demo"));
    assert_ne!(a, b);
    assert_eq!(a, RunId::for_run_dir(std::path::Path::new("/tmp/x/runs/demo")));
    assert!(a.as_str().starts_with("demo-"));
}

#[test]
fn one_step_sample_reaches_both_consumers_in_place() {
    shared::ipc::init_logging();
    let run = unique_run("multicast");
    let worker = RunServices::new(run.clone(), LIMITS, "worker-0").unwrap();
    let actor = RunServices::new(run.clone(), LIMITS, "actor").unwrap();
    let learner = RunServices::new(run.clone(), LIMITS, "learner").unwrap();

    let layout = StepLayout::new(4);
    let sub_a = stream_subscriber(&actor.steps().unwrap(), 2).unwrap();
    let sub_l = stream_subscriber(&learner.steps().unwrap(), LIMITS.stream_buffer()).unwrap();
    let inbox = actor.inbox("actor").unwrap();
    let publ = stream_publisher(&worker.steps().unwrap(), layout.len(), &Backpressure::default()).unwrap();
    let bell = worker.doorbell("actor").unwrap();

    let mut s = publ.loan_slice_uninit(layout.len()).unwrap().write_from_fn(|i| i as f32);
    *s.user_header_mut() = StepHeader { worker: 0, seq: 7, envs: 4, ..Default::default() };
    s.send().unwrap();
    bell.ring(event::STEP).unwrap();

    let ev = inbox.wait(Duration::from_secs(5)).unwrap();
    assert!(ev.has(event::STEP));
    for sub in [&sub_a, &sub_l] {
        let got = sub.receive().unwrap().expect("sample delivered");
        assert_eq!(got.user_header().seq, 7);
        let v = layout.view(got.payload());
        assert_eq!(v.obs[5], 5.0);
        assert_eq!(v.ep_raised[3], (layout.len() - 1) as f32);
    }
}

#[test]
fn a_consumer_that_stops_receiving_makes_the_producer_wait() {
    shared::ipc::init_logging();
    let run = unique_run("backpressure");
    let learner = RunServices::new(run.clone(), LIMITS, "learner").unwrap();
    let sub = stream_subscriber(&learner.steps().unwrap(), LIMITS.stream_buffer()).unwrap();

    let inbox = learner.inbox("learner").unwrap();
    let bp = Backpressure::default();
    let bp2 = bp.clone();
    let run2 = run.clone();
    let producer = std::thread::spawn(move || {
        let worker = RunServices::new(run2, LIMITS, "worker-0").unwrap();
        let publ = stream_publisher(&worker.steps().unwrap(), 8, &bp2).unwrap();
        // Start-up handshake: a subscriber that has not seen this publisher yet would lose
        // samples once its queue is full, so the producer announces itself and waits.
        let acks = worker.inbox("worker/0").unwrap();
        worker.doorbell("learner").unwrap().ring(event::WORKER_READY).unwrap();
        assert!(acks.wait(Duration::from_secs(10)).unwrap().has(event::LEARNER_READY));
        let mut delivered = 0usize;
        for seq in 0..100u64 {
            let mut s = publ.loan_slice_uninit(8).unwrap().write_from_fn(|_| 0.0);
            s.user_header_mut().seq = seq;
            if s.send().unwrap() == 1 {
                delivered += 1;
            }
            if bp2.stop.load(Ordering::Relaxed) {
                break;
            }
        }
        delivered
    });
    use iceoryx2::port::update_connections::UpdateConnections;
    assert!(inbox.wait(Duration::from_secs(10)).unwrap().has(event::WORKER_READY));
    sub.update_connections().unwrap();
    learner.doorbell("worker/0").unwrap().ring(event::LEARNER_READY).unwrap();
    // The producer fills the queue, then waits inside send(): nothing is overwritten.
    let t0 = Instant::now();
    while bp.waited_ns.load(Ordering::Relaxed) == 0 && t0.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(bp.waited_ns.load(Ordering::Relaxed) > 0, "the producer never waited");
    assert!(!producer.is_finished(), "the producer ran through a full queue");
    // Draining lets it go on; the samples arrive in order, none lost.
    let mut next = 0u64;
    while next < 100 && t0.elapsed() < Duration::from_secs(20) {
        if let Some(s) = sub.receive().unwrap() {
            assert_eq!(s.user_header().seq, next, "lost or reordered sample");
            next += 1;
        } else {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    assert_eq!(next, 100);
    assert_eq!(producer.join().unwrap(), 100);
}

#[test]
fn a_late_joiner_gets_the_latest_weights() {
    shared::ipc::init_logging();
    let run = unique_run("weights");
    let learner = RunServices::new(run.clone(), LIMITS, "learner").unwrap();
    let port = learner.weights().unwrap();
    let publ = port.publisher_builder().initial_max_slice_len(16).create().unwrap();
    for version in 1..=3u64 {
        let mut s = publ.loan_slice_uninit(16).unwrap().write_from_fn(|_| version as f32);
        *s.user_header_mut() = WeightsHeader { version, n_floats: 16, ..Default::default() };
        s.send().unwrap();
    }
    let actor = RunServices::new(run, LIMITS, "actor").unwrap();
    let sub = stream_subscriber(&actor.weights().unwrap(), 2).unwrap();
    // History reaches a new subscriber when the publisher next updates its connections (the
    // learner does so every time it wakes).
    use iceoryx2::port::update_connections::UpdateConnections;
    publ.update_connections().unwrap();
    let mut newest = None;
    while let Some(s) = sub.receive().unwrap() {
        newest = Some((s.user_header().version, s.payload()[0]));
    }
    assert_eq!(newest, Some((3, 3.0)));
}
