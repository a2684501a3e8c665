//! Where a run and its checkpoints came from, as rsl_rl and Isaac Lab keep it: the liftrl
//! version, the git commit the binary was built from and whether the tree had uncommitted
//! changes (the diff goes to `git/launch-<n>.diff`), the SHA-256 of Cargo.lock, the CPU and its
//! cores, the command line and the start time.
//!
//! `train` and `serve` append one launch to `runs/<name>/provenance.json` (a resumed run has
//! several); the learner and `pretrain` put the build part, the run and the start time into
//! every checkpoint they write (`liftrl.provenance` in its metadata), and `eval` reports it.

use std::path::Path;

use anyhow::Context;
use serde_json::{json, Value};
use shared::rundir::RunDir;

/// The uncommitted changes the binary was built with (empty for a clean tree).
const GIT_DIFF: &str = include_str!(concat!(env!("OUT_DIR"), "/git.diff"));

/// The build: version, commit, dirty flag, Cargo.lock hash.
pub fn build() -> Value {
    json!({
        "liftrl_version": env!("CARGO_PKG_VERSION"),
        "git_commit": env!("LIFTRL_GIT_COMMIT"),
        "git_dirty": match env!("LIFTRL_GIT_DIRTY") { "true" => json!(true), "false" => json!(false), _ => Value::Null },
        "cargo_lock_sha256": env!("LIFTRL_CARGO_LOCK_SHA256"),
    })
}

/// This process: the build plus the machine, the command line and the time.
pub fn this_launch() -> Value {
    let mut v = build();
    v["cpu_model"] = json!(crate::cmd::machine::cpuinfo("model name"));
    v["cpu"] = crate::cmd::machine::cpu();
    v["cores"] = json!(std::thread::available_parallelism().map_or(0, |n| n.get()));
    v["command_line"] = json!(std::env::args().collect::<Vec<_>>());
    v["started_at"] = json!(now_rfc3339());
    v
}

/// What a checkpoint written by this process carries: the build, the run and the start time.
pub fn for_checkpoint(run: Option<&Path>) -> String {
    let mut v = build();
    v["run"] = json!(run.and_then(|r| r.file_name()).map(|n| n.to_string_lossy().into_owned()));
    v["written_by"] = json!(std::env::args().nth(1));
    v["process_started_at"] = json!(now_rfc3339());
    v.to_string()
}

/// What a loaded checkpoint says about where it was made: its `liftrl.provenance` as JSON (the
/// text itself if it is not JSON), null if it has none.
pub fn of_checkpoint(ck: &shared::nn::checkpoint::Checkpoint) -> Value {
    match ck.train.as_ref().and_then(|t| t.provenance.as_deref()) {
        Some(text) => serde_json::from_str(text).unwrap_or_else(|_| text.into()),
        None => Value::Null,
    }
}

/// The time now, UTC, RFC 3339 to the second.
fn now_rfc3339() -> String {
    humantime::format_rfc3339_seconds(std::time::SystemTime::now()).to_string()
}

/// Appends this launch to the run's `provenance.json` (atomically) and writes the diff of a
/// dirty build to `git/launch-<n>.diff`.
pub fn record_launch(run: &RunDir) -> anyhow::Result<()> {
    let path = run.root().join("provenance.json");
    let mut doc: Value = match std::fs::read_to_string(&path) {
        Ok(text) => serde_json::from_str(&text).with_context(|| format!("{} is not valid JSON", path.display()))?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => json!({ "launches": [] }),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
    };
    let launches = doc["launches"].as_array_mut().with_context(|| format!("{}: no `launches` list", path.display()))?;
    let mut launch = this_launch();
    if !GIT_DIFF.is_empty() {
        let diff = run.root().join("git").join(format!("launch-{}.diff", launches.len()));
        std::fs::create_dir_all(diff.parent().expect("has a parent"))?;
        shared::fsutil::write_atomic(&diff, GIT_DIFF.as_bytes()).with_context(|| format!("cannot write {}", diff.display()))?;
        launch["git_diff"] = json!(diff.strip_prefix(run.root()).unwrap_or(&diff));
    }
    launches.push(launch);
    let text = serde_json::to_string_pretty(&doc)?;
    shared::fsutil::write_atomic(&path, text.as_bytes()).with_context(|| format!("cannot write {}", path.display()))
}
