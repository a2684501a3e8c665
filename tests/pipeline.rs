//! The multi-process pipeline with real processes: `liftrl train` (learner + actor +
//! simworkers over iceoryx2), its failure handling, stopping and resuming, isolation between
//! runs, and back-pressure. Every test runs in its own temp dir under a deadline.

mod util;

use std::time::Duration;

use util::*;

const LONG: Duration = Duration::from_secs(240);

#[test]
fn train_runs_end_to_end_and_every_segment_arrives_once_in_order() {
    let dir = TempDir::new("e2e");
    let a = small_train_args(dir.path(), "run", "12");
    let out = run(&args(&a), LONG);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "train failed: {stderr}");
    let run_dir = dir.path().join("run");
    let metrics = read_csv(&run_dir.join("metrics.csv"));
    assert_eq!(column::<u64>(&metrics, "iteration"), (1..=12).collect::<Vec<_>>());
    // Two workers, 12 iterations: 24 segments trained, none lost or dropped.
    let rows = segments(&run_dir);
    assert_eq!(rows.iter().filter(|r| r["fate"] == "trained").count(), 24, "{rows:?}");
    assert!(rows.iter().all(|r| r["fate"] == "trained"));
    assert_segments_once_in_order(&run_dir);
    // The policy lag is measured and bounded (default bound 1).
    let lag_max: Vec<f64> = column(&metrics, "lag/max");
    assert!(lag_max.iter().all(|&l| l <= 1.0), "{lag_max:?}");
    // 2 workers × 4 envs × 8 control steps per iteration.
    let steps: Vec<u64> = column(&metrics, "env_steps");
    assert_eq!(*steps.last().unwrap(), 12 * 2 * 4 * 8);
    assert!(run_dir.join("checkpoints/final.safetensors").exists());

    // Copies on the per-step path, counted where they happen: per env and chunk, the worker
    // copies 27 observation floats and 9 outcome scalars into its sample, the actor k·8
    // actions + log π + V into its own. 2 workers × 2 chunks × 4 envs per iteration; the first
    // observation's copy (written before any chunk) arrives with iteration 1.
    let copied: Vec<u64> = column(&metrics, "data/payload_copied_bytes");
    let per_iteration = 2 * 2 * 4 * ((27 + 9) * 4 + (4 * 8 + 2) * 4);
    assert_eq!(copied.len(), metrics.len());
    assert!(copied[1..].iter().all(|&c| c == per_iteration), "{copied:?} vs {per_iteration} per iteration");
    assert_eq!(copied[0], per_iteration + 2 * 4 * 27 * 4, "{copied:?}");
    // The learner's copies out of the samples: 6 GAE scalars per chunk sample, and every
    // gathered row's observation and actions (5 epochs + the 16-sample update-KL probe twice).
    let learner: Vec<u64> = column(&metrics, "data/learner_copied_bytes");
    let samples = 2 * 2 * 4;
    assert!(learner.iter().all(|&c| c == (samples * 6 * 4 + (5 * samples + 2 * samples) * (36 + 32) * 4) as u64), "{learner:?}");

    // CPU accounting: every stage's CPU is measured, and the processes together cannot have
    // used more CPU than the cores give in the run's wall-clock (the bound is at least the
    // rate). Iteration 1 is left out of the sum: its data's CPU started before the learner's
    // clock did.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
    let cpu: Vec<f64> = ["perf/worker_cpu_s", "perf/actor_cpu_s", "perf/learner_cpu_s"]
        .iter()
        .map(|col| {
            let v: Vec<f64> = column(&metrics, col);
            assert!(v.iter().all(|&x| x > 0.0), "{col}: {v:?}");
            v[1..].iter().sum()
        })
        .collect();
    let wall: Vec<f64> = column(&metrics, "wall_s");
    let (used, available) = (cpu.iter().sum::<f64>(), cores * (wall[wall.len() - 1] - wall[0]));
    assert!(used <= 1.05 * available + 0.05, "{cpu:?} CPU-s used in {available:.3} core-s");
    let of_bound: Vec<f64> = column(&metrics, "perf/of_bound");
    assert!(of_bound.iter().all(|&f| f > 0.0 && f.is_finite()), "{of_bound:?}");

    // The critic diagnostics are logged every iteration.
    for col in ["loss/explained_variance", "loss/value_rel", "critic/return_abs_mean", "loss/update_kl", "ratio/first_mean"] {
        let v: Vec<f64> = column(&metrics, col);
        assert!(v.len() == metrics.len() && v.iter().all(|x| x.is_finite()), "{col}: {v:?}");
    }

    // Its learning curves draw from the metrics: three charts of the documented size that differ.
    let out = run(&["plot", "--run", run_dir.to_str().unwrap()], LONG);
    assert!(out.status.success(), "plot failed: {}", String::from_utf8_lossy(&out.stderr));
    let (w, h, rates) = read_png(&run_dir.join("curves.png"));
    let (w2, h2, ret) = read_png(&run_dir.join("curves_return.png"));
    let (w3, h3, critic) = read_png(&run_dir.join("curves_critic.png"));
    assert_eq!((w, h, w2, h2, w3, h3), (960, 560, 960, 560, 960, 560));
    assert_ne!(rates, ret, "the rate and return charts are the same picture");
    assert_ne!(critic, ret, "the critic and return charts are the same picture");
    let mean = rates.iter().map(|&v| f64::from(v)).sum::<f64>() / rates.len() as f64;
    assert!(mean < 254.0, "the chart is blank");
    // A folder that is not a run is refused, naming what is missing.
    let out = run(&["plot", "--run", dir.path().to_str().unwrap()], LONG);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("metrics.csv"), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn sync_mode_trains_strictly_on_policy() {
    let dir = TempDir::new("sync");
    let mut a = small_train_args(dir.path(), "run", "6");
    a.push("--sync".into());
    let out = run(&args(&a), LONG);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let metrics = read_csv(&dir.path().join("run/metrics.csv"));
    let lag_max: Vec<f64> = column(&metrics, "lag/max");
    assert_eq!(lag_max, vec![0.0; 6]);
}

#[test]
fn ctrl_c_writes_a_final_checkpoint_and_resume_continues_from_it() {
    let dir = TempDir::new("resume");
    let a = small_train_args(dir.path(), "run", "100000");
    let mut p = Proc::start(dir.path(), "train", &args(&a));
    let run_dir = dir.path().join("run");
    wait_for(LONG, || (iterations(&run_dir) >= 3).then_some(())).expect("3 iterations");
    // While it runs, a second launch of the same run is refused and leaves the first going.
    let out = run(&["train", "--resume", run_dir.to_str().unwrap(), "--quiet"], LONG);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("in use by another liftrl process"), "{stderr}");
    let before = iterations(&run_dir);
    wait_for(LONG, || (iterations(&run_dir) > before).then_some(())).expect("the first run goes on");
    signal(p.pid(), SIGINT);
    let status = p.wait(Duration::from_secs(60)).expect("train stops after Ctrl-C");
    assert!(status.success(), "{}", p.log());
    assert!(p.log().contains("--resume"), "the stop message says how to resume: {}", p.log());
    let final_ckpt = run_dir.join("checkpoints/final.safetensors");
    assert!(final_ckpt.exists());
    let done = iterations(&run_dir) as u64;
    assert!(done >= 3);

    let target = (done + 2).to_string();
    let out = run(&["train", "--resume", run_dir.to_str().unwrap(), "--iterations", &target, "--quiet"], LONG);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let metrics = read_csv(&run_dir.join("metrics.csv"));
    let its: Vec<u64> = column(&metrics, "iteration");
    assert_eq!(its, (1..=done + 2).collect::<Vec<_>>(), "the resumed run continues the iteration count");
    let steps: Vec<u64> = column(&metrics, "env_steps");
    assert!(steps.windows(2).all(|w| w[1] > w[0]), "env steps continue: {steps:?}");
    let wall: Vec<f64> = column(&metrics, "wall_s");
    assert!(wall.windows(2).all(|w| w[1] > w[0]), "the training's wall-clock continues across the resume: {wall:?}");

    // Provenance: one entry per launch, with the build and the command line; the final
    // checkpoint names the same build and the run; `eval` reports it.
    let prov: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(run_dir.join("provenance.json")).unwrap()).unwrap();
    let launches = prov["launches"].as_array().unwrap();
    assert_eq!(launches.len(), 2, "{prov}");
    let commit = launches[0]["git_commit"].as_str().unwrap();
    assert!(commit == "unknown" || (commit.len() == 40 && commit.chars().all(|c| c.is_ascii_hexdigit())), "{commit}");
    assert_eq!(launches[0]["cargo_lock_sha256"].as_str().unwrap().len(), 64);
    assert!(launches[0]["cores"].as_u64().unwrap() > 0);
    assert!(launches[0]["cpu"]["simd"].is_string(), "{prov}");
    let cmd: Vec<&str> = launches[1]["command_line"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    assert!(cmd.contains(&"--resume") && cmd.contains(&"train"), "{cmd:?}");
    if launches[0]["git_dirty"] == true {
        let diff = run_dir.join(launches[0]["git_diff"].as_str().unwrap());
        assert!(std::fs::metadata(&diff).unwrap().len() > 0, "a dirty build's diff is kept");
    }
    let ck = run_dir.join("checkpoints/final.safetensors");
    let out = run(&["eval", "--checkpoint", ck.to_str().unwrap(), "--envs", "2", "--episodes-per-env", "1", "--quiet", "--json"], LONG);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let p = &report["checkpoint_provenance"];
    assert_eq!((p["git_commit"].as_str(), p["run"].as_str()), (Some(commit), Some("run")), "{report}");
    assert_eq!(report["evaluated_by"]["git_commit"].as_str(), Some(commit));
}

/// SIGINT or SIGTERM to the launcher alone, to its whole process group (what a terminal's
/// Ctrl-C, `timeout` or a job scheduler send) or to one child alone (which then exits 0 before
/// the launcher knows of any stop — the order a group signal can also produce), at chosen and
/// at random moments of a run, once or twice: always exit 0 with "stopped", and every
/// checkpoint written loads.
#[test]
fn signals_to_the_launcher_or_its_group_are_clean_stops() {
    let dir = TempDir::new("signals");
    // (signal, to whom, after how many iterations (0: during start-up, as soon as the learner
    // is spawned), a second one how many ms after the first (a second Ctrl-C while the final
    // checkpoint is written; it does not cut the stop short)).
    let trials = [
        (SIGINT, "group", 0, None),
        (SIGTERM, "launcher", 0, None),
        (SIGINT, "group", 1, None),
        (SIGTERM, "group", 2, None),
        (SIGINT, "launcher", 2, None),
        (SIGTERM, "launcher", 1, None),
        (SIGTERM, "actor", 1, None),
        (SIGINT, "worker-0", 2, None),
        (SIGINT, "group", 3, None),
        (SIGINT, "group", 2, Some(0)),
        (SIGINT, "group", 1, Some(150)),
        (SIGTERM, "launcher", 2, Some(50)),
    ];
    // Then at random moments (seeded): 0–2.5 s after the learner is spawned, which falls in
    // start-up, collection, updates or one of the checkpoint writes (every 2 iterations here).
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let random: Vec<_> = (0..12)
        .map(|_| {
            let sig = if rng.random_bool(0.5) { SIGINT } else { SIGTERM };
            let to = if rng.random_bool(0.5) { "group" } else { "launcher" };
            (sig, to, rng.random_range(0..2500u64), rng.random_bool(0.3).then(|| rng.random_range(0..300u64)))
        })
        .collect();
    let trials = trials
        .into_iter()
        .map(|(sig, to, after, twice)| (sig, to, after, 0, twice))
        .chain(random.into_iter().map(|(sig, to, ms, twice)| (sig, to, 0, ms, twice)));
    for (trial, (sig, to, after, delay_ms, twice)) in trials.enumerate() {
        let name = format!("run{trial}");
        let mut a = small_train_args(dir.path(), &name, "100000");
        if delay_ms > 0 {
            a.extend(["--set".into(), "run.checkpoint_every=2".into()]);
        }
        let mut p = Proc::start_group(dir.path(), &name, &args(&a));
        let run_dir = dir.path().join(&name);
        if after == 0 {
            wait_for(LONG, || processes(&run_dir).contains_key("learner").then_some(())).expect("the learner spawned");
        } else {
            wait_for(LONG, || (iterations(&run_dir) >= after).then_some(())).expect("iterations");
        }
        std::thread::sleep(Duration::from_millis(delay_ms));
        let send = || match to {
            "group" => p.signal_group(sig),
            "launcher" => signal(p.pid(), sig),
            child => signal(processes(&run_dir)[child].0, sig),
        };
        send();
        if let Some(ms) = twice {
            std::thread::sleep(Duration::from_millis(ms));
            send();
        }
        let status = p.wait(Duration::from_secs(60)).expect("train stops after the signal");
        let what = format!(
            "trial {trial}: signal {sig} to the {to} after {after} iterations + {delay_ms} ms{}",
            if twice.is_some() { ", twice" } else { "" }
        );
        assert!(status.success(), "{what}: {status}\n{}", p.log());
        assert!(p.log().contains("stopped"), "{what}: {}", p.log());
        let ck = run_dir.join("checkpoints/final.safetensors");
        // Stopped during start-up, a learner that was not up yet has nothing to save.
        if after > 0 || ck.exists() {
            shared::nn::checkpoint::load(&ck, None).unwrap_or_else(|e| panic!("{what}: the final checkpoint does not load: {e}"));
        }
        // The metrics are flushed: whole rows only, at least the iterations seen.
        let text = std::fs::read_to_string(run_dir.join("metrics.csv")).unwrap_or_default();
        assert!(text.is_empty() || text.ends_with('\n'), "{what}: metrics.csv ends in a partial row");
        assert!(read_csv(&run_dir.join("metrics.csv")).len() >= after, "{what}");
        // Every checkpoint written loads (a stop during a periodic write leaves it whole).
        assert_checkpoints_load(&run_dir, &what);
        // Every process of the run has ended with it.
        assert_no_process_left(&run_dir, &what);
    }
}

#[test]
fn a_killed_simworker_is_restarted_and_its_lost_segment_is_counted() {
    let dir = TempDir::new("kill-worker");
    let a = small_train_args(dir.path(), "run", "40");
    let mut p = Proc::start(dir.path(), "train", &args(&a));
    let run_dir = dir.path().join("run");
    wait_for(LONG, || (iterations(&run_dir) >= 3).then_some(())).expect("3 iterations");
    let (pid, inc) = processes(&run_dir)["worker-0"];
    assert_eq!(inc, 0);
    signal(pid, SIGKILL);
    wait_for(Duration::from_secs(60), || (processes(&run_dir).get("worker-0")?.1 == 1).then_some(())).expect("worker-0 restarted");
    let status = p.wait(LONG).expect("the run finishes");
    assert!(status.success(), "{}", p.log());
    assert!(p.log().contains("worker-0 process died"), "{}", p.log());
    let metrics = read_csv(&run_dir.join("metrics.csv"));
    assert_eq!(column::<u64>(&metrics, "iteration").last(), Some(&40));
    let rows = segments(&run_dir);
    let lost = rows.iter().filter(|r| r["fate"] == "lost").count();
    let lost_metric: u64 = *column::<u64>(&metrics, "data/lost_segments").last().unwrap();
    assert!(lost >= 1 && lost as u64 == lost_metric, "lost segments logged {lost}, counted {lost_metric}");
    assert!(
        rows.iter().any(|r| r["worker"] == "0" && r["incarnation"] == "1" && r["fate"] == "trained"),
        "the new worker's data is trained on"
    );
    assert_segments_once_in_order(&run_dir);
}

#[test]
fn a_killed_actor_is_restarted_with_the_latest_weights() {
    let dir = TempDir::new("kill-actor");
    let a = small_train_args(dir.path(), "run", "30");
    let mut p = Proc::start(dir.path(), "train", &args(&a));
    let run_dir = dir.path().join("run");
    wait_for(LONG, || (iterations(&run_dir) >= 4).then_some(())).expect("4 iterations");
    let (pid, _) = processes(&run_dir)["actor"];
    let version_at_kill = iterations(&run_dir) as u64;
    signal(pid, SIGKILL);
    let status = p.wait(LONG).expect("the run finishes");
    assert!(status.success(), "{}", p.log());
    let log = std::fs::read_to_string(run_dir.join("logs/actor.log")).unwrap();
    let restarted = log.lines().find(|l| l.contains("ready (incarnation 1")).expect("the actor restarted");
    let version: u64 = restarted.rsplit(' ').next().unwrap().trim_end_matches(')').parse().unwrap();
    assert!(version >= version_at_kill, "restarted with policy version {version}, the learner was at {version_at_kill}: {restarted}");
    assert_eq!(column::<u64>(&read_csv(&run_dir.join("metrics.csv")), "iteration").last(), Some(&30));
}

#[test]
fn two_runs_at_the_same_time_do_not_see_each_other() {
    let dir = TempDir::new("two-runs");
    let a = small_train_args(dir.path(), "a", "8");
    let mut b = small_train_args(dir.path(), "b", "8");
    // Different batch sizes: a sample crossing runs would be refused loudly by the actor.
    let i = b.iter().position(|s| s == "--envs").unwrap();
    b[i + 1] = "6".into();
    let mut pa = Proc::start(dir.path(), "a", &args(&a));
    let mut pb = Proc::start(dir.path(), "b", &args(&b));
    for (p, name, envs) in [(&mut pa, "a", 4u64), (&mut pb, "b", 6)] {
        let status = p.wait(LONG).expect("run finishes");
        assert!(status.success(), "{name}: {}", p.log());
        let run_dir = dir.path().join(name);
        let actor_log = std::fs::read_to_string(run_dir.join("logs/actor.log")).unwrap();
        assert!(!actor_log.contains("ignoring"), "{name}'s actor saw foreign data: {actor_log}");
        let metrics = read_csv(&run_dir.join("metrics.csv"));
        assert_eq!(*column::<u64>(&metrics, "env_steps").last().unwrap(), 8 * 2 * envs * 8);
        assert_segments_once_in_order(&run_dir);
    }
}

#[test]
fn a_learner_that_stops_consuming_makes_the_workers_wait() {
    let dir = TempDir::new("backpressure");
    let a = small_train_args(dir.path(), "run", "100000");
    let mut p = Proc::start(dir.path(), "train", &args(&a));
    let run_dir = dir.path().join("run");
    wait_for(LONG, || (iterations(&run_dir) >= 2).then_some(())).expect("2 iterations");
    let learner = processes(&run_dir)["learner"].0;
    let worker = processes(&run_dir)["worker-0"].0;
    signal(learner, SIGSTOP);
    // The workers fill the learner's queues, then wait: their CPU time stops growing.
    std::thread::sleep(Duration::from_secs(3));
    let cpu1 = cpu_ticks(worker);
    let rss1 = rss_kb(worker);
    std::thread::sleep(Duration::from_secs(3));
    let cpu2 = cpu_ticks(worker);
    let rss2 = rss_kb(worker);
    signal(learner, SIGCONT);
    // Waiting is sleeping (back-off), not stepping: at most a few ticks in 3 s (100 ticks/s).
    assert!(cpu2 - cpu1 < 60, "worker kept running while the learner was stopped: {cpu1} → {cpu2} ticks");
    assert!(rss2 <= rss1 + 1024, "worker memory grew while waiting: {rss1} → {rss2} kB");
    // And the run goes on once the learner consumes again.
    let resumed_at = iterations(&run_dir);
    wait_for(LONG, || (iterations(&run_dir) >= resumed_at + 2).then_some(())).expect("the run resumes");
    signal(p.pid(), SIGINT);
    assert!(p.wait(Duration::from_secs(60)).expect("stops").success(), "{}", p.log());
    assert_segments_once_in_order(&run_dir);
}

#[test]
fn record_every_writes_evaluation_episodes_into_the_run() {
    let dir = TempDir::new("record-every");
    let mut a = small_train_args(dir.path(), "run", "4");
    a.extend(["--record-every".to_string(), "2".to_string()]);
    let out = run(&args(&a), LONG);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let rec = dir.path().join("run/recordings");
    for it in ["000002", "000004"] {
        for ext in ["mcap", "png", "gif"] {
            let f = rec.join(format!("iter_{it}.{ext}"));
            let len = std::fs::metadata(&f).map(|m| m.len()).unwrap_or(0);
            assert!(len > 1000, "{} missing or empty", f.display());
        }
    }
}

/// `python3 bench/train_against.py --liftrl <our build> …`, started as its own process
/// group (the `train` runs it starts are in it) under a deadline; (exit status, output).
fn train_against(dir: &std::path::Path, tag: &str, args: &[&str]) -> (std::process::ExitStatus, String) {
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("bench/train_against.py");
    let mut all = vec![s(&script), "--liftrl", env!("CARGO_BIN_EXE_liftrl")];
    all.extend_from_slice(args);
    let mut p = Proc::start_command_group(std::process::Command::new("python3"), dir, tag, &all);
    let Some(status) = p.wait(LONG) else {
        p.signal_group(SIGTERM);
        p.wait(Duration::from_secs(30));
        p.signal_group(SIGKILL);
        panic!("bench/train_against.py did not finish within {LONG:?}:\n{}", p.log());
    };
    (status, p.log())
}

/// The training-speed comparison of two builds runs them in turn, the first side alternating
/// between pairs, and its figures are what they say: each run's rate the median of its own
/// `metrics.csv` over the iterations after `--skip`, each ratio ours / the baseline's, the
/// summary the median and min–max of the pairs'. Our build stands in for the baseline.
#[test]
fn train_against_alternates_the_builds_and_reports_each_runs_median_and_the_ratios() {
    let dir = TempDir::new("train-against");
    let runs = dir.path().join("runs");
    let small = small_train_args(dir.path(), "-", "-");
    let mut args =
        vec!["--baseline", env!("CARGO_BIN_EXE_liftrl"), "--pairs", "2", "--iterations", "4", "--skip", "1", "--keep", s(&runs), "--json"];
    // Everything after `train --runs-dir D --name N --iterations I`: the small run's sizes.
    let train_args: Vec<String> = small[7..].iter().map(|a| format!("--train-arg={a}")).collect();
    args.extend(train_args.iter().map(String::as_str));
    let (status, log) = train_against(dir.path(), "train-against", &args);
    assert!(status.success(), "{log}");
    let out: serde_json::Value =
        serde_json::from_str(log.lines().last().unwrap_or_default()).unwrap_or_else(|e| panic!("not JSON ({e}): {log}"));

    let pairs = out["pairs"].as_array().unwrap();
    assert_eq!(pairs.len(), 2);
    assert_eq!((pairs[0]["first"].as_str(), pairs[1]["first"].as_str()), (Some("baseline"), Some("ours")), "the first side alternates");
    // serde_json's float parsing may be one ulp off Python's shortest repr: compare to 1e-12.
    let close = |a: Option<f64>, b: f64| a.is_some_and(|a| (a - b).abs() <= 1e-12 * b.abs());
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        let n = v.len();
        if n % 2 == 1 {
            v[n / 2]
        } else {
            (v[n / 2 - 1] + v[n / 2]) / 2.0
        }
    };
    let mut ratios = Vec::new();
    for (i, p) in pairs.iter().enumerate() {
        for side in ["ours", "baseline"] {
            let run = runs.join(format!("{side}{}", i + 1));
            let rows: Vec<_> =
                read_csv(&run.join("metrics.csv")).into_iter().filter(|r| r["iteration"].parse::<usize>().unwrap() > 1).collect();
            assert_eq!(rows.len(), 3, "{side}{}: iterations 2–4 counted", i + 1);
            let rate = median(column(&rows, "perf/env_steps_per_s"));
            assert!(rate > 0.0);
            assert!(
                close(p[side]["env_steps_per_s"].as_f64(), rate),
                "{side}{}: {} is not the median of its metrics.csv, {rate}",
                i + 1,
                p[side]["env_steps_per_s"]
            );
            assert_eq!(p[side]["iterations_counted"].as_u64(), Some(3));
            let of_bound = p[side]["of_bound"].as_f64().expect("our build writes perf/of_bound");
            assert!(of_bound > 0.0 && of_bound <= 1.5, "{side}{}: of_bound {of_bound}", i + 1);
            for probe in p["pace"][side].as_array().unwrap() {
                let v = probe.as_f64().unwrap();
                assert!(v > 0.05 && v < 2.0, "pace probe {v}");
            }
            assert_no_process_left(&run, &format!("{side}{}", i + 1));
        }
        let r = p["ratio"].as_f64().unwrap();
        let want = p["ours"]["env_steps_per_s"].as_f64().unwrap() / p["baseline"]["env_steps_per_s"].as_f64().unwrap();
        assert!(close(Some(r), want), "pair {}: ratio {r}, ours / baseline {want}", i + 1);
        ratios.push(r);
    }
    assert!(close(out["ratio_median"].as_f64(), median(ratios.clone())), "{out}");
    assert!(close(out["ratio_min"].as_f64(), ratios.iter().copied().fold(f64::INFINITY, f64::min)), "{out}");
    assert!(close(out["ratio_max"].as_f64(), ratios.iter().copied().fold(f64::NEG_INFINITY, f64::max)), "{out}");
}

/// A baseline that is not there, or a `--skip` that leaves no iteration, is refused before any
/// run starts, naming the argument.
#[test]
fn train_against_names_a_missing_baseline_and_a_skip_that_leaves_nothing() {
    let dir = TempDir::new("train-against-errors");
    let missing = dir.path().join("no-such-liftrl");
    let (status, log) = train_against(dir.path(), "missing", &["--baseline", s(&missing)]);
    assert!(!status.success());
    assert!(log.contains("--baseline") && log.contains(s(&missing)), "{log}");
    let (status, log) =
        train_against(dir.path(), "skip", &["--baseline", env!("CARGO_BIN_EXE_liftrl"), "--iterations", "5", "--skip", "5"]);
    assert!(!status.success());
    assert!(log.contains("--iterations (5) must exceed --skip (5)"), "{log}");
    let (status, log) = train_against(dir.path(), "rev", &["--baseline-rev", "no-such-revision"]);
    assert!(!status.success());
    assert!(log.contains("--baseline-rev") && log.contains("no-such-revision"), "{log}");
}
