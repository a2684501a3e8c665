//! Storage faults: a run directory on a small tmpfs fills up while training.
//!
//! What must hold (README, "Reliability"): the checkpoint write fails with an error that names
//! the file, the disk's complaint, the last complete checkpoint and how to continue; the run
//! stops (exit 1: it did not do what it was asked) with every process ended; every checkpoint
//! left on disk loads; no temp file is left; and once there is room again `--resume` continues
//! from the last complete checkpoint, with the logs' iterations never going backwards.
//!
//! Mounting a tmpfs needs root (CI runs as root); elsewhere the test says so and skips.

mod util;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use util::*;

const LONG: Duration = Duration::from_secs(240);

/// A tmpfs mounted for the test's lifetime.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(at: &Path, size: &str) -> Self {
        std::fs::create_dir_all(at).unwrap();
        let out = Command::new("mount").args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"]).arg(at).output().unwrap();
        assert!(out.status.success(), "mount tmpfs at {}: {}", at.display(), String::from_utf8_lossy(&out.stderr));
        Self(at.to_path_buf())
    }

    fn resize(&self, size: &str) {
        let out = Command::new("mount").args(["-o", &format!("remount,size={size}")]).arg(&self.0).output().unwrap();
        assert!(out.status.success(), "remount: {}", String::from_utf8_lossy(&out.stderr));
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_stops_the_run_with_its_checkpoints_intact_and_resume_continues() {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("skipped: mounting a tmpfs needs root (CI runs this test as root)");
        return;
    }
    let dir = TempDir::new("storage");
    let disk = Tmpfs::mount(&dir.path().join("disk"), "8m");
    // A training checkpoint of the small model is ~2.2 MB: the fourth one does not fit.
    let mut a = small_train_args(&disk.0, "run", "60");
    a.extend(["--set".into(), "run.checkpoint_every=1".into()]);
    let out = run(&args(&a), LONG);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "a run that cannot save must fail: {stderr}");
    let run_dir = disk.0.join("run");
    for needle in ["No space left on device", "cannot save", "the last complete checkpoint is", "--resume"] {
        assert!(stderr.contains(needle), "the error does not say `{needle}`: {stderr}");
    }
    // Every process of the run has ended with it.
    assert_no_process_left(&run_dir, "the full disk");
    let saved = assert_checkpoints_load(&run_dir, "the full disk") as u64;
    assert!(saved > 0, "no checkpoint was written before the disk filled");

    // Room again: --resume continues from the last complete checkpoint.
    disk.resize("64m");
    let out = run(&["train", "--resume", run_dir.to_str().unwrap(), "--iterations", "8"], LONG);
    assert!(out.status.success(), "resume failed: {}", String::from_utf8_lossy(&out.stderr));
    let learner_log = std::fs::read_to_string(run_dir.join("logs/learner.log")).unwrap();
    assert!(learner_log.contains(&format!("at iteration {saved}")), "did not resume from iteration {saved}: {learner_log}");
    // The metrics row of the update whose checkpoint was lost is gone; iterations run 1..=8 once.
    let metrics = read_csv(&run_dir.join("metrics.csv"));
    assert_eq!(column::<u64>(&metrics, "iteration"), (1..=8).collect::<Vec<_>>());
    let steps: Vec<u64> = column(&metrics, "env_steps");
    assert!(steps.windows(2).all(|w| w[1] > w[0]), "env steps go backwards: {steps:?}");
    // Every segment is accounted for once per iteration that trained on it.
    let seg_iters: Vec<u64> = column(&segments(&run_dir), "iteration");
    assert!(seg_iters.windows(2).all(|w| w[1] >= w[0]), "segments.csv goes back: {seg_iters:?}");
    assert_eq!(seg_iters.len(), 8 * 2, "{seg_iters:?}");
    shared::nn::checkpoint::load(&run_dir.join("checkpoints/final.safetensors"), None).unwrap();
}
