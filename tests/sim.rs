//! `liftrl bench sim` end to end: the real binary, each test in its own temp dir, each run
//! under a watchdog (a hung run fails instead of blocking CI). No test asserts a speed.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// A fresh directory for one test, removed when dropped.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos();
        let dir = std::env::temp_dir().join(format!("liftrl-sim-{name}-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        TempDir(dir)
    }

    fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Runs `liftrl <args>` in `dir`, killing it after `timeout`.
fn liftrl(dir: &Path, args: &[&str], timeout: Duration) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_liftrl"))
        .args(args)
        .current_dir(dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn liftrl");
    let start = Instant::now();
    loop {
        if child.try_wait().expect("wait for liftrl").is_some() {
            return child.wait_with_output().expect("collect output");
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let out = child.wait_with_output().expect("collect output");
            panic!("liftrl {args:?} still running after {timeout:?}\nstderr:\n{}", String::from_utf8_lossy(&out.stderr));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn json_of(out: &Output) -> serde_json::Value {
    assert!(out.status.success(), "failed: {}\n{}", out.status, String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("stdout is not one JSON object ({e}):\n{}", String::from_utf8_lossy(&out.stdout)))
}

/// `--json` prints one object with the documented keys and consistent numbers; the progress
/// line goes to stderr.
#[test]
fn json_report_has_the_documented_fields() {
    let dir = TempDir::new("json");
    let out = liftrl(dir.path(), &["bench", "sim", "--envs", "4", "--threads", "1", "--seconds", "1", "--json"], Duration::from_secs(120));
    let v = json_of(&out);
    for key in [
        "env_steps_per_s",
        "physics_steps_per_s",
        "us_per_env_step",
        "envs",
        "threads",
        "episodes",
        "success_rate",
        "stages",
        "loadavg_1min",
    ] {
        assert!(v.get(key).is_some(), "missing {key} in {v}");
    }
    assert_eq!(v["envs"], 4);
    assert_eq!(v["threads"], 1);
    assert_eq!(v["policy"], "random");
    // The CPU the figure was taken on, with the instruction set the loops run with.
    assert!(["avx512", "avx2", "baseline"].contains(&v["cpu"]["simd"].as_str().unwrap_or("")), "cpu: {}", v["cpu"]);
    let rate = v["env_steps_per_s"].as_f64().unwrap();
    assert!(rate > 0.0);
    assert!((v["physics_steps_per_s"].as_f64().unwrap() - 2.0 * rate).abs() < 1e-6 * rate);
    assert!((v["us_per_env_step"].as_f64().unwrap() - 1e6 / rate).abs() < 1e-6 * 1e6 / rate);
    let fractions = v["stages"]["env_cpu_fraction"].as_object().unwrap();
    let sum: f64 = fractions.values().map(|x| x.as_f64().unwrap()).sum();
    assert!((sum - 1.0).abs() < 1e-6, "stage fractions sum to {sum}");
    assert!(fractions["physics"].as_f64().unwrap() > 0.5, "physics should dominate: {fractions:?}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("env-steps/s"), "no progress line on stderr");
    // The host's pace before and after the run: the L1-fed FMA rate over the peak, both positive.
    for at in ["start", "end"] {
        let p = &v["pace"][at];
        let f = |k: &str| p[k].as_f64().unwrap_or_else(|| panic!("pace.{at}.{k} missing in {v}"));
        assert!(f("peak_gflops") > 0.0 && f("l1_fma_gflops") > 0.0, "pace.{at}: {p}");
        assert!((f("l1_fma_of_peak") - f("l1_fma_gflops") / f("peak_gflops")).abs() <= 1e-12, "pace.{at}: {p}");
    }
}

/// The expert through the command: episodes finish and nearly all succeed (a 7 s run of 8 envs
/// plays ~25 five-second episodes on two cores).
#[test]
fn expert_policy_reports_successful_episodes() {
    let dir = TempDir::new("expert");
    let out = liftrl(
        dir.path(),
        &["bench", "sim", "--policy", "expert", "--envs", "8", "--threads", "2", "--seconds", "7", "--seed", "3", "--json"],
        Duration::from_secs(300),
    );
    let v = json_of(&out);
    let episodes = v["episodes"].as_u64().unwrap();
    assert!(episodes >= 8, "only {episodes} episodes finished");
    let success = v["success_rate"].as_f64().unwrap();
    assert!(success >= 0.9, "expert success rate {success} over {episodes} episodes");
    assert_eq!(v["terminated"], 0);
}

/// A missing URDF fails with the path in the message and a non-zero exit code.
#[test]
fn missing_urdf_names_the_file() {
    let dir = TempDir::new("missing");
    let out = liftrl(dir.path(), &["bench", "sim", "--seconds", "1", "--urdf", "nope.urdf"], Duration::from_secs(60));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("nope.urdf") && err.contains("cannot read"), "{err}");
}

/// A malformed URDF fails with the file and the offending element named.
#[test]
fn malformed_urdf_names_the_file_and_element() {
    let dir = TempDir::new("malformed");
    let good = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/franka_panda.urdf")).unwrap();
    // Break one joint's limit.
    let bad = good.replacen(
        r#"<limit lower="-2.8973" upper="2.8973" effort="12" velocity="2.61"/>"#,
        r#"<limit lower="-2.8973" upper="2.8973" velocity="2.61"/>"#,
        1,
    );
    assert_ne!(bad, good);
    std::fs::write(dir.path().join("bad.urdf"), &bad).unwrap();
    let out = liftrl(dir.path(), &["bench", "sim", "--seconds", "1", "--urdf", "bad.urdf"], Duration::from_secs(60));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.urdf") && err.contains(r#"<joint name="panda_joint5">"#), "{err}");

    std::fs::write(dir.path().join("broken.urdf"), "<robot name=\"x\"><link name=\"a\"></robot>").unwrap();
    let out = liftrl(dir.path(), &["bench", "sim", "--seconds", "1", "--urdf", "broken.urdf"], Duration::from_secs(60));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("broken.urdf") && err.contains("not well-formed XML"), "{err}");
}

/// The embedded URDF, copied to a file and passed with `--urdf`, runs like the default.
#[test]
fn urdf_override_is_used() {
    let dir = TempDir::new("override");
    std::fs::copy(Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/franka_panda.urdf"), dir.path().join("panda.urdf")).unwrap();
    let out = liftrl(
        dir.path(),
        &["bench", "sim", "--envs", "2", "--threads", "1", "--seconds", "1", "--urdf", "panda.urdf", "--json"],
        Duration::from_secs(120),
    );
    let v = json_of(&out);
    assert_eq!(v["urdf"], "panda.urdf");
}

/// Bad arguments are refused with a message that names them.
#[test]
fn bad_arguments_are_refused_clearly() {
    let dir = TempDir::new("args");
    let cases: [(&[&str], &str); 5] = [
        (&["bench", "sim", "--envs", "0"], "--envs must be at least 1"),
        (&["bench", "sim", "--threads", "0"], "--threads must be at least 1"),
        (&["bench", "sim", "--seconds", "0"], "--seconds must be a positive"),
        (&["bench", "sim", "--policy", "greedy"], "greedy"),
        (&["bench", "sim", "--policy", "expert", "--chunk", "4"], "--chunk 1"),
    ];
    for (args, expected) in cases {
        let out = liftrl(dir.path(), args, Duration::from_secs(60));
        assert!(!out.status.success(), "{args:?} was accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(expected), "{args:?}: expected {expected:?} in\n{err}");
    }
}

/// `--help` documents every option.
#[test]
fn help_lists_the_options() {
    let dir = TempDir::new("help");
    let out = liftrl(dir.path(), &["bench", "sim", "--help"], Duration::from_secs(30));
    assert!(out.status.success());
    let help = String::from_utf8_lossy(&out.stdout);
    for opt in ["--envs", "--threads", "--seconds", "--policy", "--json", "--urdf", "--seed", "--chunk", "--noise"] {
        assert!(help.contains(opt), "--help lacks {opt}");
    }
    assert!(help.contains("control steps"), "--help should say what an env-step is");
}
