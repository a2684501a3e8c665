//! Helpers for the integration tests: the real binary, a temp dir per test, processes that are
//! killed when the test ends (so a failing test leaves nothing running), waiting with a
//! deadline (so a hang fails instead of stalling CI), and readers for a run's files.

#![allow(dead_code, unused_imports)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::time::{Duration, Instant};

/// The `liftrl` binary under test.
pub fn liftrl() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_liftrl"));
    c.env("IOX2_LOG_LEVEL", "Error");
    c
}

/// Runs `liftrl args…` to completion with a deadline; returns its output.
pub fn run(args: &[&str], timeout: Duration) -> Output {
    let child = liftrl().args(args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("start liftrl");
    let pid = child.id();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    match rx.recv_timeout(timeout) {
        Ok(out) => out.expect("wait for liftrl"),
        Err(_) => {
            signal(pid, SIGKILL);
            panic!("liftrl {args:?} did not finish within {timeout:?}");
        }
    }
}

/// Runs `liftrl args…` (5-minute deadline), which must succeed; returns its output.
pub fn ok(args: &[&str]) -> Output {
    let out = run(args, Duration::from_secs(300));
    assert!(out.status.success(), "liftrl {args:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    out
}

/// Runs a command that must fail; returns its stderr.
pub fn fails(args: &[&str]) -> String {
    let out = run(args, Duration::from_secs(300));
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "liftrl {args:?} succeeded; stderr:\n{err}");
    err
}

/// The JSON object a `--json` command printed.
pub fn json(out: &Output) -> serde_json::Value {
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&out.stdout)))
}

/// A path as a command-line argument.
pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Sends `sig` to `pid`.
pub fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) has no memory effects on this process.
    unsafe {
        libc::kill(pid as libc::pid_t, sig);
    }
}

pub use libc::{SIGCONT, SIGINT, SIGKILL, SIGSTOP, SIGTERM};

/// A temporary folder, removed when dropped.
pub struct TempDir(PathBuf);

impl TempDir {
    /// A new empty folder named after the test.
    pub fn new(tag: &str) -> Self {
        let base = std::env::temp_dir().join("liftrl-tests");
        std::fs::create_dir_all(&base).unwrap();
        let stamp = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos();
        let dir = base.join(format!("{tag}-{}-{stamp}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }

    /// The folder.
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if std::env::var_os("LIFTRL_KEEP_TEST_DIRS").is_none() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// A background `liftrl` process, killed (with its children, which die with it) when dropped.
pub struct Proc {
    child: Option<Child>,
    pub stderr_path: PathBuf,
}

impl Proc {
    /// Starts `liftrl args…`, stderr and stdout to `<dir>/<tag>.log`.
    pub fn start(dir: &Path, tag: &str, args: &[&str]) -> Self {
        Self::spawn(liftrl(), dir, tag, args)
    }

    /// Starts `liftrl args…` as the leader of a new process group, as a shell job is: a
    /// [`signal_group`](Self::signal_group) then reaches it and every process it starts.
    pub fn start_group(dir: &Path, tag: &str, args: &[&str]) -> Self {
        Self::start_command_group(liftrl(), dir, tag, args)
    }

    /// Starts another program (`cmd`, e.g. `python3`) with `args…` as the leader of a new
    /// process group, so that [`signal_group`](Self::signal_group) reaches the `liftrl`
    /// processes it starts.
    pub fn start_command_group(mut cmd: Command, dir: &Path, tag: &str, args: &[&str]) -> Self {
        use std::os::unix::process::CommandExt;
        cmd.process_group(0);
        Self::spawn(cmd, dir, tag, args)
    }

    fn spawn(mut cmd: Command, dir: &Path, tag: &str, args: &[&str]) -> Self {
        let log = dir.join(format!("{tag}.log"));
        let f = std::fs::File::create(&log).unwrap();
        let child = cmd.args(args).stdin(Stdio::null()).stdout(f.try_clone().unwrap()).stderr(f).spawn().expect("start the process");
        Self { child: Some(child), stderr_path: log }
    }

    /// Sends `sig` to its whole process group (it must have been started with
    /// [`start_group`](Self::start_group)).
    pub fn signal_group(&self, sig: i32) {
        // SAFETY: kill(2) has no memory effects on this process.
        unsafe {
            libc::kill(-(self.pid() as libc::pid_t), sig);
        }
    }

    /// Its pid.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().unwrap().id()
    }

    /// Waits for it to exit, up to `timeout`.
    pub fn wait(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let t0 = Instant::now();
        let child = self.child.as_mut().unwrap();
        loop {
            if let Some(s) = child.try_wait().unwrap() {
                return Some(s);
            }
            if t0.elapsed() > timeout {
                return None;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Its output so far.
    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.stderr_path).unwrap_or_default()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            if c.try_wait().ok().flatten().is_none() {
                signal(c.id(), SIGTERM);
                let t0 = Instant::now();
                while c.try_wait().ok().flatten().is_none() && t0.elapsed() < Duration::from_secs(20) {
                    std::thread::sleep(Duration::from_millis(50));
                }
                let _ = c.kill();
                let _ = c.wait();
            }
        }
    }
}

/// Polls `f` every 50 ms until it returns `Some` or `timeout` passes.
pub fn wait_for<T>(timeout: Duration, mut f: impl FnMut() -> Option<T>) -> Option<T> {
    let t0 = Instant::now();
    loop {
        if let Some(v) = f() {
            return Some(v);
        }
        if t0.elapsed() > timeout {
            return None;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A CSV file as rows of column → value.
pub fn read_csv(path: &Path) -> Vec<HashMap<String, String>> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let mut lines = text.lines();
    let Some(header) = lines.next() else { return Vec::new() };
    let cols: Vec<&str> = header.split(',').collect();
    lines.filter(|l| !l.is_empty()).map(|l| cols.iter().zip(l.split(',')).map(|(c, v)| (c.to_string(), v.to_string())).collect()).collect()
}

/// Column `col` of every row, parsed.
pub fn column<T: std::str::FromStr>(rows: &[HashMap<String, String>], col: &str) -> Vec<T> {
    rows.iter().filter_map(|r| r.get(col)?.parse().ok()).collect()
}

/// The python of a virtual environment `target/tmp/<name>` with `packages` (pinned
/// `name==version`) from PyPI, made on first use: what the tests read our files with
/// (TensorBoard's loader, imageio). Fails naming what could not be installed.
pub fn python_venv(name: &str, packages: &[&str]) -> PathBuf {
    let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    let python = venv.join("bin/python");
    let ready = venv.join(".installed");
    let want = packages.join(" ");
    if std::fs::read_to_string(&ready).ok().as_deref() != Some(want.as_str()) {
        let ok = Command::new("python3").args(["-m", "venv"]).arg(&venv).status().is_ok_and(|s| s.success());
        assert!(ok, "cannot create a Python venv at {} (python3 -m venv)", venv.display());
        let out =
            Command::new(&python).args(["-m", "pip", "install", "--quiet", "--disable-pip-version-check"]).args(packages).output().unwrap();
        assert!(out.status.success(), "pip install {want} failed (PyPI needed):\n{}", String::from_utf8_lossy(&out.stderr));
        std::fs::write(&ready, &want).unwrap();
    }
    python
}

/// Whether process `pid` exists.
pub fn alive(pid: u32) -> bool {
    // SAFETY: kill(2) with signal 0 only checks that the process exists.
    unsafe { libc::kill(pid as libc::pid_t, 0) == 0 }
}

/// Fails (`what` heads the message) if a process listed in the run's `processes.json` is alive.
pub fn assert_no_process_left(run: &Path, what: &str) {
    for (role, (pid, _)) in processes(run) {
        assert!(!alive(pid), "{what}: {role} (pid {pid}) outlived the run");
    }
}

/// Everything in the run's `checkpoints/`, sorted (temp files of an unfinished write too).
pub fn checkpoint_files(run: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> =
        std::fs::read_dir(run.join("checkpoints")).map(|d| d.filter_map(|e| Some(e.ok()?.path())).collect()).unwrap_or_default();
    v.sort();
    v
}

/// Fails (`what` heads the message) unless every file in the run's `checkpoints/` is a
/// complete checkpoint that loads: no temp file is left. Returns how many there are.
pub fn assert_checkpoints_load(run: &Path, what: &str) -> usize {
    let files = checkpoint_files(run);
    for path in &files {
        let name = path.file_name().unwrap().to_string_lossy();
        assert!(!name.starts_with('.'), "{what}: a temp file was left: {name}");
        shared::nn::checkpoint::load(path, None).unwrap_or_else(|e| panic!("{what}: {name} does not load: {e}"));
    }
    files.len()
}

/// `segments.csv` of a run.
pub fn segments(run: &Path) -> Vec<HashMap<String, String>> {
    read_csv(&run.join("segments.csv"))
}

/// Owned arguments as the `&str`s [`run`] takes.
pub fn args(v: &[String]) -> Vec<&str> {
    v.iter().map(|s| s.as_str()).collect()
}

/// `processes.json` of a run: role → (pid, incarnation).
pub fn processes(run: &Path) -> HashMap<String, (u32, u32)> {
    let text = std::fs::read_to_string(run.join("processes.json")).unwrap_or_default();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap_or(serde_json::Value::Null);
    v.as_object()
        .map(|m| m.iter().filter_map(|(k, v)| Some((k.clone(), (v["pid"].as_u64()? as u32, v["incarnation"].as_u64()? as u32)))).collect())
        .unwrap_or_default()
}

/// Iterations finished so far (rows of the metrics CSV).
pub fn iterations(run: &Path) -> usize {
    read_csv(&run.join("metrics.csv")).len()
}

/// Arguments of a small, fast training run in `runs/<name>` under `dir`.
pub fn small_train_args<'a>(dir: &'a Path, name: &'a str, iterations: &'a str) -> Vec<String> {
    vec![
        "train".into(),
        "--runs-dir".into(),
        dir.display().to_string(),
        "--name".into(),
        name.into(),
        "--iterations".into(),
        iterations.into(),
        "--workers".into(),
        "2".into(),
        "--envs".into(),
        "4".into(),
        "--set".into(),
        "ppo.steps_per_env=8".into(),
        "--set".into(),
        "run.checkpoint_every=1000".into(),
        // Every episode starts at step 0: no episode ends within a short run, so every chunk
        // plays all k steps and env-step counts are exact.
        "--set".into(),
        "pipeline.spread_episode_ends=false".into(),
        "--quiet".into(),
    ]
}

/// Decodes an 8-bit RGB PNG: (width, height, pixels).
pub fn read_png(path: &Path) -> (u32, u32, Vec<u8>) {
    let decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!((info.color_type, info.bit_depth), (png::ColorType::Rgb, png::BitDepth::Eight));
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

/// A model whose outputs are far from trivial, as a trained one's are: initialised, then every
/// matrix `[out, in]` moved by N(0, 1/in) and every vector by N(0, 0.1²) (attention that
/// prefers some tokens, GELU in its curved part, actions of order 1), and a normaliser fitted
/// to `obs`.
pub fn nontrivial_model(cfg: shared::nn::ModelConfig, obs: &[f32], seed: u64) -> shared::nn::ActorCritic {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let mut m = shared::nn::ActorCritic::new(cfg, seed).unwrap();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed + 100);
    let entries = m.layout().entries().to_vec();
    for e in entries {
        let std = if e.shape.len() == 2 { 1.0 / (e.shape[1] as f32).sqrt() } else { 0.1 };
        let noise = Normal::new(0.0f32, std).unwrap();
        for p in &mut m.params_mut()[e.range()] {
            *p += noise.sample(&mut rng);
        }
    }
    m.obs_norm_mut().update(obs);
    m
}

/// Every trained segment of each worker incarnation arrives once, in order, with contiguous
/// step sequence numbers.
pub fn assert_segments_once_in_order(run: &Path) {
    assert_segments_once_in_order_gaps(run, false);
}

/// The same, allowing gaps (`gaps`): segments lost in flight (a bridge that died) leave holes
/// in a worker's sequence, but what is trained is still trained once and in order.
pub fn assert_segments_once_in_order_gaps(run: &Path, gaps: bool) {
    let rows = segments(run);
    assert!(!rows.is_empty(), "no segments logged");
    let mut last: HashMap<(String, String), (u64, u64)> = HashMap::new();
    let mut seen = std::collections::HashSet::new();
    for r in rows.iter().filter(|r| r["fate"] == "trained") {
        let key = (r["worker"].clone(), r["incarnation"].clone());
        let seg: u64 = r["segment"].parse().unwrap();
        let first: u64 = r["first_seq"].parse().unwrap();
        let last_seq: u64 = r["last_seq"].parse().unwrap();
        assert!(seen.insert((key.clone(), seg)), "segment {seg} of {key:?} trained twice");
        if let Some(&(prev_seg, prev_last)) = last.get(&key) {
            if gaps {
                assert!(
                    seg > prev_seg && first > prev_last,
                    "segments of {key:?} out of order: {prev_seg} (to seq {prev_last}) then {seg} (from {first})"
                );
            } else {
                assert_eq!(seg, prev_seg + 1, "segments of {key:?} out of order or missing: {prev_seg} then {seg}");
                assert_eq!(first, prev_last + 1, "steps of {key:?} not contiguous: {prev_last} then {first}");
            }
        }
        last.insert(key, (seg, last_seq));
    }
}

/// utime + stime of a process, in clock ticks.
pub fn cpu_ticks(pid: u32) -> u64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    let after = &stat[stat.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = after.split(' ').collect();
    f[11].parse::<u64>().unwrap() + f[12].parse::<u64>().unwrap()
}

/// Resident set size of a process, kB.
pub fn rss_kb(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status.lines().find(|l| l.starts_with("VmRSS:")).and_then(|l| l.split_whitespace().nth(1)).unwrap().parse().unwrap()
}
