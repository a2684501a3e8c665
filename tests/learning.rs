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

#[test]
fn during_the_freeze_the_actor_is_bit_identical_while_the_value_head_learns() {
    use shared::nn::{ActMode, InferWorkspace};
    let dir = TempDir::new("freeze");
    train(dir.path(), "init", &["--iterations", "2", "--workers", "1", "--envs", "8", "--set", "ppo.steps_per_env=8"]);
    let init = dir.path().join("init/checkpoints/final.safetensors");
    let rows = train(
        dir.path(),
        "frozen",
        &[
            "--init",
            init.to_str().unwrap(),
            "--freeze-actor-iters",
            "4",
            "--iterations",
            "4",
            "--workers",
            "1",
            "--envs",
            "8",
            "--set",
            "ppo.steps_per_env=8",
        ],
    );
    assert_eq!(rows.len(), 4);
    let lr: Vec<f64> = column(&rows, "lr/actor");
    assert!(lr.iter().all(|&l| l == 0.0), "actor learning rate during the freeze: {lr:?}");
    let a = shared::nn::checkpoint::load_model(&init, None).unwrap();
    let b = shared::nn::checkpoint::load_model(&dir.path().join("frozen/checkpoints/final.safetensors"), None).unwrap();
    // Same observations through both: identical action chunks (bit for bit), different values.
    let n = 16;
    let obs: Vec<f32> = (0..n * shared::layout::OBS_DIM).map(|i| ((i * 7919) % 200) as f32 / 100.0 - 1.0).collect();
    let run_model = |m: &shared::nn::ActorCritic| {
        let mut ws = InferWorkspace::new(m, n);
        let (mut act, mut lp, mut v) = (vec![0.0; n * 4 * 8], vec![0.0; n], vec![0.0; n]);
        m.act(&mut ws, &obs, ActMode::Mean, &mut act, &mut lp, &mut v).unwrap();
        (act, v)
    };
    let ((act_a, v_a), (act_b, v_b)) = (run_model(&a), run_model(&b));
    assert!(act_a.iter().zip(&act_b).all(|(x, y)| x.to_bits() == y.to_bits()), "the frozen actor's outputs changed");
    assert!(v_a.iter().zip(&v_b).any(|(x, y)| x != y), "the value head did not learn");
}

#[test]
fn after_init_the_pretrained_normaliser_is_kept_while_the_actor_learns() {
    let dir = TempDir::new("keepnorm");
    let small = ["--workers", "1", "--envs", "8", "--set", "ppo.steps_per_env=8"];
    let mut a = vec!["--iterations", "2"];
    a.extend_from_slice(&small);
    train(dir.path(), "init", &a);
    let init = dir.path().join("init/checkpoints/final.safetensors");
    let load = |p: &std::path::Path| shared::nn::checkpoint::load_model(p, None).unwrap();
    let fine_tune = |name: &str, keep: &str| {
        let set = format!("ppo.keep_pretrained_obs_norm={keep}");
        let mut a = vec!["--init", init.to_str().unwrap(), "--freeze-actor-iters", "0", "--iterations", "3", "--set", &set];
        a.extend_from_slice(&small);
        let rows = train(dir.path(), name, &a);
        assert!(column::<f64>(&rows, "lr/actor").iter().all(|&l| l > 0.0), "the actor trains");
        load(&dir.path().join(name).join("checkpoints/final.safetensors"))
    };
    let base = load(&init);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    // Kept (the default): the statistics are the pretrained ones, bit for bit, and stay frozen.
    let kept = fine_tune("kept", "true");
    assert_eq!(bits(kept.obs_norm().mean()), bits(base.obs_norm().mean()));
    assert_eq!(bits(kept.obs_norm().var()), bits(base.obs_norm().var()));
    assert!(kept.obs_norm().is_frozen());
    // Not kept: online data moves them.
    let moved = fine_tune("moved", "false");
    assert_ne!(bits(moved.obs_norm().mean()), bits(base.obs_norm().mean()));
}
