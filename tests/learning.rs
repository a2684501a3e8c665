//! PPO learns, through the real multi-process pipeline, and a `--sync` run is reproducible.

mod util;

use std::time::Duration;

use util::*;

const LONG: Duration = Duration::from_secs(600);

fn train(dir: &std::path::Path, name: &str, extra: &[&str]) -> Vec<std::collections::HashMap<String, String>> {
    let runs = dir.display().to_string();
    let mut a = vec!["train", "--runs-dir", &runs, "--name", name, "--quiet"];
    a.extend_from_slice(extra);
    let out = run(&a, LONG);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    read_csv(&dir.join(name).join("metrics.csv"))
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
fn ppo_improves_clearly_over_the_random_policy_on_reach() {
    let dir = TempDir::new("reach");
    let rows = train(dir.path(), "reach", &["--preset", "reach", "--iterations", "100", "--workers", "2", "--envs", "32"]);
    let r: Vec<f64> = column(&rows, "train/step_reward");
    assert_eq!(r.len(), 100);
    // The first iterations are (nearly) the random initial policy: reward per control step
    // ~0 (reach term ≈ 0 far from the cube, minus the penalties). After 100 iterations the
    // TCP is brought close to the cube for a good part of the episode.
    let (start, end) = (mean(&r[..5]), mean(&r[90..]));
    assert!(end > 0.05 && end > start + 0.05, "reward per step: first 5 iterations {start:.4}, last 10 {end:.4}");
}

#[test]
fn a_sync_run_is_reproducible_from_its_seed() {
    let dir = TempDir::new("repro");
    let args = ["--iterations", "6", "--workers", "2", "--envs", "4", "--sync", "--seed", "3", "--set", "ppo.steps_per_env=8"];
    let a = train(dir.path(), "a", &args);
    let b = train(dir.path(), "b", &args);
    for col in ["train/step_reward", "loss/policy", "loss/value", "loss/approx_kl", "env_steps"] {
        let (x, y): (Vec<String>, Vec<String>) = (a.iter().map(|r| r[col].clone()).collect(), b.iter().map(|r| r[col].clone()).collect());
        assert_eq!(x, y, "column {col} differs between two runs with the same seed");
    }
}
