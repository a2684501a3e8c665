//! Workers on another host, with two "hosts" on one machine: host A is `liftrl train` with
//! remote worker slots in the default iceoryx2 domain, host B is `liftrl workers --connect` in a
//! domain of its own; the bridges talk zenoh over TCP on loopback. Every segment crosses once and
//! in order, a stalled consumer stalls B's workers, and killed bridges are restarted with what
//! was lost in flight counted.

mod util;

use std::path::Path;
use std::time::Duration;

use util::*;

const LONG: Duration = Duration::from_secs(240);

/// A free loopback port (bound and released; the bridge binds it a moment later).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Host A: `train` with 2 workers of which the last `remote` are on host B.
fn host_a_args(dir: &Path, iterations: &str, port: u16, remote: usize) -> Vec<String> {
    let mut a = small_train_args(dir, "run", iterations);
    a.extend(
        ["--set", &format!("pipeline.remote_workers={remote}"), "--set", &format!("pipeline.remote_listen=tcp/127.0.0.1:{port}")]
            .map(String::from),
    );
    a
}

/// Host B: `workers` in its own iceoryx2 domain and folder.
fn host_b(dir: &Path, port: u16, domain: &str) -> Proc {
    let b = dir.join("b");
    let connect = format!("tcp/127.0.0.1:{port}");
    Proc::start(dir, "b", &["workers", "--connect", &connect, "--run-dir", s(&b), "--ipc-domain", domain, "--connect-timeout", "120"])
}

#[test]
fn segments_from_another_host_arrive_once_in_order_and_a_silent_network_stalls_its_workers() {
    let dir = TempDir::new("remote-e2e");
    let port = free_port();
    let mut a = Proc::start(dir.path(), "a", &args(&host_a_args(dir.path(), "40", port, 1)));
    let mut b = host_b(dir.path(), port, "e2e_b");
    let (run_a, run_b) = (dir.path().join("run"), dir.path().join("b"));
    wait_for(LONG, || (iterations(&run_a) >= 3).then_some(())).unwrap_or_else(|| panic!("3 iterations\n{}\n{}", a.log(), b.log()));

    // Host B has the run's config and id, and runs the remote slot's worker and a bridge.
    let a_cfg = std::fs::read_to_string(run_a.join("config.toml")).unwrap();
    assert_eq!(std::fs::read_to_string(run_b.join("config.toml")).unwrap(), a_cfg);
    let run_id = std::fs::read_to_string(run_b.join("run_id")).unwrap();
    assert!(std::fs::read_to_string(run_a.join("logs/bridge.log")).unwrap().contains(&format!("of run {run_id}")));
    let procs_b = processes(&run_b);
    assert!(procs_b.contains_key("bridge") && procs_b.contains_key("worker-1") && !procs_b.contains_key("worker-0"), "{procs_b:?}");
    assert!(!processes(&run_a).contains_key("worker-1"), "host A started the remote slot's worker");
    // A second host asking for the same slots is refused.
    let connect = format!("tcp/127.0.0.1:{port}");
    let c = dir.path().join("c");
    let err = fails(&["workers", "--connect", &connect, "--run-dir", s(&c), "--ipc-domain", "e2e_c", "--connect-timeout", "30"]);
    assert!(err.contains("already served by a connected host"), "{err}");

    // The network stops answering (A's bridge is frozen): B's worker waits, without growing.
    let bridge_a = processes(&run_a)["bridge"].0;
    let worker_b = procs_b["worker-1"].0;
    signal(bridge_a, SIGSTOP);
    std::thread::sleep(Duration::from_secs(2));
    let (cpu1, rss1) = (cpu_ticks(worker_b), rss_kb(worker_b));
    std::thread::sleep(Duration::from_secs(3));
    let (cpu2, rss2) = (cpu_ticks(worker_b), rss_kb(worker_b));
    signal(bridge_a, SIGCONT);
    assert!(cpu2 - cpu1 < 60, "B's worker kept running while the network was silent: {cpu1} → {cpu2} ticks");
    assert!(rss2 <= rss1 + 1024, "B's worker grew while waiting: {rss1} → {rss2} kB");

    // The run finishes; B's `workers` ends with it.
    assert!(a.wait(LONG).expect("host A finishes").success(), "{}", a.log());
    assert!(b.wait(Duration::from_secs(60)).expect("host B ends with the run").success(), "{}", b.log());
    assert!(b.log().contains("the run on the learner's host ended"), "{}", b.log());
    let rows = segments(&run_a);
    // 2 workers × 40 iterations, none lost: a pause shorter than zenoh's lease loses nothing.
    assert_eq!(rows.iter().filter(|r| r["fate"] == "trained").count(), 80, "{rows:?}");
    assert!(rows.iter().all(|r| r["fate"] == "trained"), "{rows:?}");
    assert!(rows.iter().filter(|r| r["worker"] == "1").count() >= 39, "the remote worker's segments are trained on");
    assert_segments_once_in_order(&run_a);
    let metrics = read_csv(&run_a.join("metrics.csv"));
    // 40 × 8 control steps per env; the episodes time out at step 250, inside a chunk whose
    // last 2 steps are not played.
    assert_eq!(*column::<u64>(&metrics, "env_steps").last().unwrap(), 2 * 4 * (40 * 8 - 2));

    // Both bridges counted what crossed: B sent A one step sample per chunk step of its worker.
    let log_b = std::fs::read_to_string(run_b.join("logs/bridge.log")).unwrap();
    let sent: u64 = log_b.split(" messages / ").next().and_then(|l| l.rsplit(' ').next()).and_then(|n| n.parse().ok()).expect(&log_b);
    let chunks_b = 40 * 2 + 1; // 2 chunk steps per segment, plus the first observation
    assert!(sent >= chunks_b && sent <= chunks_b + 8, "B's bridge sent {sent} step samples for {chunks_b} chunk steps\n{log_b}");
    assert_no_process_left(&run_a, "host A");
    assert_no_process_left(&run_b, "host B");
}

#[test]
fn killed_bridges_on_either_host_are_restarted_and_what_was_in_flight_is_counted() {
    let dir = TempDir::new("remote-kill");
    let port = free_port();
    let mut a = Proc::start(dir.path(), "a", &args(&host_a_args(dir.path(), "200", port, 1)));
    let mut b = host_b(dir.path(), port, "kill_b");
    let (run_a, run_b) = (dir.path().join("run"), dir.path().join("b"));
    wait_for(LONG, || (iterations(&run_a) >= 3).then_some(())).unwrap_or_else(|| panic!("3 iterations\n{}\n{}", a.log(), b.log()));

    // A stopped learner stalls B's worker too (back-pressure across the bridge).
    let learner = processes(&run_a)["learner"].0;
    let worker_b = processes(&run_b)["worker-1"].0;
    signal(learner, SIGSTOP);
    std::thread::sleep(Duration::from_secs(3));
    let cpu1 = cpu_ticks(worker_b);
    std::thread::sleep(Duration::from_secs(3));
    let cpu2 = cpu_ticks(worker_b);
    signal(learner, SIGCONT);
    assert!(cpu2 - cpu1 < 60, "B's worker kept running while A's learner was stopped: {cpu1} → {cpu2} ticks");
    // A step on its way to A's bridge when it dies is lost: freeze B's worker until the answer
    // to its last step has reached it, freeze A's bridge, let the worker send its next step
    // (which the frozen bridge never passes on), kill the bridge. On a loaded machine the
    // answer can take longer than the freeze (the actor waits for the learner), and then the
    // bridge dies holding an answer, which is sent again, not lost: the cycle is repeated, on a
    // flowing pipeline each time, until the learner has counted a lost step (at most 4 times).
    let lost_so_far = || column::<u64>(&read_csv(&run_a.join("metrics.csv")), "data/lost_segments").last().copied().unwrap_or(0);
    let mut kills = 0;
    let mut resumed = iterations(&run_a);
    loop {
        wait_for(LONG, || (iterations(&run_a) >= resumed + 2).then_some(()))
            .unwrap_or_else(|| panic!("the run flows before a kill\n{}\n{}", a.log(), b.log()));
        let (bridge_a, inc) = processes(&run_a)["bridge"];
        assert_eq!(inc, kills);
        signal(worker_b, SIGSTOP);
        std::thread::sleep(Duration::from_secs(2));
        signal(bridge_a, SIGSTOP);
        signal(worker_b, SIGCONT);
        std::thread::sleep(Duration::from_secs(1));
        signal(bridge_a, SIGKILL);
        kills += 1;
        wait_for(Duration::from_secs(60), || (processes(&run_a).get("bridge")?.1 == kills).then_some(()))
            .unwrap_or_else(|| panic!("host A's bridge restarted ({kills})"));
        resumed = iterations(&run_a);
        wait_for(LONG, || (iterations(&run_a) >= resumed + 3).then_some(()))
            .unwrap_or_else(|| panic!("the run goes on\n{}\n{}", a.log(), b.log()));
        if lost_so_far() >= 1 || kills == 4 {
            break;
        }
    }

    // Killed again, unfrozen: the supervisor restarts it again.
    signal(processes(&run_a)["bridge"].0, SIGKILL);
    wait_for(Duration::from_secs(60), || (processes(&run_a).get("bridge")?.1 == kills + 1).then_some(()))
        .expect("host A's bridge restarted again");
    // B's bridge killed: B's supervisor restarts it and the run goes on.
    let (bridge_b, _) = processes(&run_b)["bridge"];
    signal(bridge_b, SIGKILL);
    wait_for(Duration::from_secs(60), || (processes(&run_b).get("bridge")?.1 == 1).then_some(())).expect("host B's bridge restarted");

    assert!(a.wait(LONG).expect("host A finishes").success(), "{}\n{}", a.log(), b.log());
    assert!(b.wait(Duration::from_secs(60)).expect("host B ends with the run").success(), "{}", b.log());
    assert!(a.log().contains("bridge process died"), "{}", a.log());
    assert!(b.log().contains("bridge process died"), "{}", b.log());
    let metrics = read_csv(&run_a.join("metrics.csv"));
    assert_eq!(column::<u64>(&metrics, "iteration").last(), Some(&200));
    // Whatever was in flight when a bridge died (a step or an answer: the lock-step leaves one
    // or the other) is either re-sent (an answer) or counted (a step): every hole in the remote
    // worker's segments is a lost segment the learner counted.
    let lost: u64 = *column::<u64>(&metrics, "data/lost_segments").last().unwrap();
    let rows = segments(&run_a);
    let remote: std::collections::BTreeSet<u64> =
        rows.iter().filter(|r| r["worker"] == "1").map(|r| r["segment"].parse().unwrap()).collect();
    let (lo, hi) = (*remote.first().unwrap(), *remote.last().unwrap());
    let holes = (lo..=hi).filter(|i| !remote.contains(i)).count() as u64;
    assert!(holes <= lost, "{holes} segments of the remote worker are missing, {lost} counted lost");
    assert!(lost >= 1, "no step lost with {kills} killed bridges was counted");
    // The learner does not wait for the lost segment until the worker timeout: the stream shows
    // the worker has moved on.
    let learner_log = std::fs::read_to_string(run_a.join("logs/learner.log")).unwrap();
    assert!(!learner_log.contains("silent for"), "{learner_log}");
    let late =
        rows.iter().filter(|r| r["worker"] == "1" && r["fate"] == "trained" && r["iteration"].parse::<u64>().unwrap() > resumed as u64);
    assert!(late.count() >= 3, "the remote worker's data is trained on after the restarts");
    assert_segments_once_in_order_gaps(&run_a, true);
    assert_no_process_left(&run_a, "host A");
    assert_no_process_left(&run_b, "host B");
}

#[test]
fn a_host_that_cannot_join_is_told_why() {
    let dir = TempDir::new("remote-refuse");
    // Nobody listens: the error names the address.
    let port = free_port();
    let connect = format!("tcp/127.0.0.1:{port}");
    let b = dir.path().join("b");
    let out = run(&["workers", "--connect", &connect, "--run-dir", s(&b), "--ipc-domain", "refuse_b", "--connect-timeout", "2"], LONG);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains(&format!("no liftrl bridge answered at {connect} within 2 s")), "{err}");
    // A malformed endpoint is refused before anything starts.
    let err = fails(&["workers", "--connect", "127.0.0.1:7447"]);
    assert!(err.contains("--connect") && err.contains("tcp/HOST:PORT"), "{err}");

    // A run that is there, but not the one asked for: refused, naming both.
    let mut a = Proc::start(dir.path(), "a", &args(&host_a_args(dir.path(), "100000", port, 1)));
    let out = run(
        &[
            "workers",
            "--connect",
            &connect,
            "--run-dir",
            s(&b),
            "--ipc-domain",
            "refuse_b",
            "--connect-timeout",
            "60",
            "--run-id",
            "someone-else",
        ],
        LONG,
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("refused this host") && err.contains("run someone-else") && err.contains("this host runs run-"), "{err}");
    assert!(!b.join("config.toml").exists(), "a refused host wrote the run's config");
    signal(a.pid(), SIGINT);
    assert!(a.wait(LONG).expect("host A stops").success(), "{}", a.log());
    // More remote workers than workers is a config error naming the field.
    let mut bad = host_a_args(dir.path(), "1", port, 3);
    bad[4] = "bad".into();
    let err = fails(&args(&bad));
    assert!(err.contains("pipeline.remote_workers") && err.contains("at most pipeline.workers = 2"), "{err}");
}
