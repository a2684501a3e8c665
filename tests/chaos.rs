//! The chaos run: one training run attacked at random moments for a while, then finished.
//!
//! Faults, drawn from a seeded generator: SIGKILL of a simworker or the actor (the launcher
//! starts them again), SIGSTOP then SIGCONT of a worker, the actor or the learner (0.2–2 s),
//! SIGKILL of the learner (the run stops with an error) and SIGKILL of the launcher (its
//! children get SIGTERM and stop); after those two the run is continued with `--resume`, as a
//! user would. Kills of one role are kept within the launcher's restart budget (5 a minute).
//!
//! Afterwards the run is finished to its iteration count, and: iterations and env steps never
//! go back in `metrics.csv`; every checkpoint seen during the run still exists and loads
//! (checkpoints lost: 0); `segments.csv` accounts for every segment each worker process sent —
//! per worker process the segments are consecutive, each trained, stale, too old or lost, the
//! trained ones with contiguous steps, none trained twice, every iteration trained on some —
//! and iceoryx2 holds no node or service of the run. The figures are printed.
//!
//! CI runs the short form (60 s). `LIFTRL_CHAOS_SECS=1800` is the long form;
//! `LIFTRL_CHAOS_SEED` picks another fault sequence.

mod util;

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use shared::rundir::RunDir;
use util::*;

const LONG: Duration = Duration::from_secs(240);
const SIGSTOP: i32 = libc::SIGSTOP;
const SIGCONT: i32 = libc::SIGCONT;

fn env_u64(key: &str, default: u64) -> u64 {
    std::env::var(key).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// Waits until no process listed in the run's `processes.json` is alive.
fn wait_all_gone(run: &Path) {
    let pids: Vec<u32> = processes(run).values().map(|p| p.0).collect();
    wait_for(LONG, || pids.iter().all(|&p| !alive(p)).then_some(())).expect("the run's processes end after their launcher");
}

/// The complete checkpoints in the run (a learner killed mid-write may leave a temp file).
fn checkpoints(run: &Path) -> Vec<PathBuf> {
    checkpoint_files(run).into_iter().filter(|p| p.extension().is_some_and(|x| x == "safetensors")).collect()
}

#[test]
fn a_run_under_random_kills_stops_and_resumes_loses_nothing() {
    let secs = env_u64("LIFTRL_CHAOS_SECS", 60);
    let mut rng = rand::rngs::StdRng::seed_from_u64(env_u64("LIFTRL_CHAOS_SEED", 1));
    let dir = TempDir::new("chaos");
    let run_dir = dir.path().join("run");
    let mut first = small_train_args(dir.path(), "run", "1000000");
    first.extend(["--set".into(), "run.checkpoint_every=3".into()]);
    let resume = |iterations: &str| {
        vec!["train".to_string(), "--resume".into(), run_dir.display().to_string(), "--iterations".into(), iterations.into()]
    };

    let mut faults: BTreeMap<&str, u64> = BTreeMap::new();
    let mut kills: HashMap<String, Vec<Instant>> = HashMap::new();
    let mut seen_checkpoints: HashSet<PathBuf> = HashSet::new();
    let (mut launches, mut restarts) = (1u64, 0u64);
    let mut launcher = Proc::start(dir.path(), "launch1", &args(&first));
    let t0 = Instant::now();
    // Waits until the run makes progress (a relaunched one is up), failing if it ended.
    let wait_up = |launcher: &mut Proc| {
        let at = iterations(&run_dir);
        let up = wait_for(LONG, || (iterations(&run_dir) > at || launcher.wait(Duration::ZERO).is_some()).then_some(()));
        assert!(up.is_some(), "the run made no progress: {}", launcher.log());
        if let Some(status) = launcher.wait(Duration::ZERO) {
            panic!("the run ended without a fault that ends it ({status}): {}", launcher.log());
        }
    };
    while t0.elapsed() < Duration::from_secs(secs) {
        // Let the run get going (and be up) before the next fault.
        wait_up(&mut launcher);
        std::thread::sleep(Duration::from_millis(rng.random_range(100..1500)));
        let procs = processes(&run_dir);
        let workers: Vec<String> = procs.keys().filter(|r| r.starts_with("worker-")).cloned().collect();
        let budget_ok = |role: &str, kills: &HashMap<String, Vec<Instant>>| {
            kills.get(role).is_none_or(|v| v.iter().filter(|t| t.elapsed() < Duration::from_secs(65)).count() < 4)
        };
        let pick = rng.random_range(0..10);
        let (kind, role) = match pick {
            0..=2 => ("SIGKILL worker", workers[rng.random_range(0..workers.len())].clone()),
            3..=4 => ("SIGKILL actor", "actor".to_string()),
            5..=7 => ("SIGSTOP/SIGCONT", ["actor", "learner", "worker-0", "worker-1"][rng.random_range(0..4)].to_string()),
            8 => ("SIGKILL learner", "learner".to_string()),
            _ => ("SIGKILL launcher", "launcher".to_string()),
        };
        let pid = match procs.get(&role) {
            _ if role == "launcher" => launcher.pid(),
            Some(&(pid, _)) => pid,
            None => continue,
        };
        match kind {
            "SIGKILL worker" | "SIGKILL actor" => {
                if !budget_ok(&role, &kills) {
                    continue;
                }
                kills.entry(role.clone()).or_default().push(Instant::now());
                signal(pid, libc::SIGKILL);
                restarts += 1;
            }
            "SIGSTOP/SIGCONT" => {
                signal(pid, SIGSTOP);
                std::thread::sleep(Duration::from_millis(rng.random_range(200..2000)));
                signal(pid, SIGCONT);
            }
            _ => {
                // The learner or the launcher: the run ends; continue it as a user would.
                signal(pid, libc::SIGKILL);
                let status = launcher.wait(LONG).expect("the launcher ends after the fault");
                if role == "learner" {
                    assert_eq!(status.code(), Some(1), "a killed learner fails the run: {}", launcher.log());
                }
                wait_all_gone(&run_dir);
                seen_checkpoints.extend(checkpoints(&run_dir));
                launches += 1;
                launcher = Proc::start(dir.path(), &format!("launch{launches}"), &args(&resume("1000000")));
            }
        }
        *faults.entry(kind).or_default() += 1;
    }

    // Stop the chaos: a clean stop (of a run that is up: a signal before the launcher has
    // installed its handler just terminates it, as for any program), then finish the run to
    // its iteration count.
    wait_up(&mut launcher);
    signal(launcher.pid(), libc::SIGINT);
    let status = launcher.wait(LONG).expect("the last launch stops");
    assert!(status.success(), "the clean stop after the chaos failed: {}", launcher.log());
    wait_all_gone(&run_dir);
    seen_checkpoints.extend(checkpoints(&run_dir));
    let target = iterations(&run_dir) + 3;
    launches += 1;
    let out = run(&args(&resume(&target.to_string())), LONG);
    assert!(out.status.success(), "the run does not finish after the chaos: {}", String::from_utf8_lossy(&out.stderr));
    seen_checkpoints.extend(checkpoints(&run_dir));

    // Iterations and env steps never go back; the run reached its count.
    let metrics = read_csv(&run_dir.join("metrics.csv"));
    let its: Vec<u64> = column(&metrics, "iteration");
    assert_eq!(its, (1..=target as u64).collect::<Vec<_>>(), "metrics.csv iterations");
    let steps: Vec<u64> = column(&metrics, "env_steps");
    assert!(steps.windows(2).all(|w| w[1] > w[0]), "env steps go back: {steps:?}");

    // Checkpoints lost: one seen during the run that is gone or does not load.
    let lost_checkpoints: Vec<String> = seen_checkpoints
        .iter()
        .filter(|p| shared::nn::checkpoint::load(p, None).is_err())
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert!(lost_checkpoints.is_empty(), "checkpoints lost: {lost_checkpoints:?}");

    // Segments: per worker process (learner start, worker, incarnation) consecutive from its
    // first to its last, each once, every one with a fate; their steps contiguous; no
    // (iteration, worker) trained twice; every iteration trained on something.
    let rows = segments(&run_dir);
    // (learner start, worker, incarnation) → its rows.
    type Rows<'a> = Vec<&'a HashMap<String, String>>;
    let mut by_process: BTreeMap<(u64, u64, u64), Rows> = BTreeMap::new();
    let num = |r: &HashMap<String, String>, c: &str| -> u64 { r[c].parse().unwrap_or_else(|_| panic!("segments.csv {c}: {r:?}")) };
    for r in &rows {
        by_process.entry((num(r, "learner_start"), num(r, "worker"), num(r, "incarnation"))).or_default().push(r);
    }
    let mut trained_at: HashSet<(u64, u64)> = HashSet::new();
    let mut fates: BTreeMap<String, u64> = BTreeMap::new();
    for (key, rs) in by_process.iter_mut() {
        rs.sort_by_key(|r| num(r, "segment"));
        let segs: Vec<u64> = rs.iter().map(|r| num(r, "segment")).collect();
        assert!(segs.windows(2).all(|w| w[1] == w[0] + 1), "worker process {key:?}: segments missing or twice: {segs:?}");
        // A restarted worker may re-collect the one segment the learner already had; a worker
        // that joined far behind the run would deliver many (each of them wasted work).
        let stale = rs.iter().filter(|r| r["fate"] == "stale").count();
        assert!(stale <= 2, "worker process {key:?} delivered {stale} stale segments: it did not start where the run was");
        // A lost segment has no steps on record; every other one continues where the last ended.
        let mut last_seq: Option<u64> = None;
        for r in rs.iter() {
            *fates.entry(r["fate"].clone()).or_default() += 1;
            if r["fate"] == "trained" {
                assert!(
                    trained_at.insert((num(r, "iteration"), num(r, "worker"))),
                    "iteration {} trained worker {} twice",
                    r["iteration"],
                    r["worker"]
                );
            }
            if r["fate"] != "lost" {
                if let Some(prev) = last_seq {
                    assert_eq!(num(r, "first_seq"), prev + 1, "worker process {key:?}: steps not contiguous at segment {}", r["segment"]);
                }
                last_seq = Some(num(r, "last_seq"));
            }
        }
    }
    let iterations_trained: HashSet<u64> = trained_at.iter().map(|t| t.0).collect();
    assert_eq!(iterations_trained.len() as u64, target as u64, "an iteration trained on nothing");

    // Nothing of the run is left in iceoryx2.
    let left = shared::ipc::RunServices::leftovers(&RunDir::new(&run_dir).run_id());
    assert!(left.is_empty(), "left behind: {left:?}");

    let total: u64 = faults.values().sum();
    eprintln!(
        "chaos run, {secs} s: {total} faults {faults:?}; {launches} launches ({} resumes); {restarts} process restarts by the launcher; \
         {} iterations; segments {fates:?}; checkpoints seen {}, lost 0; iceoryx2 leftovers 0",
        launches - 1,
        target,
        seen_checkpoints.len()
    );
}
