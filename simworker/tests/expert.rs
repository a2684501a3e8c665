//! The scripted expert's success rate: the proof that the friction grasp works. Run in release.

use shared::env_config::EnvConfig;
use shared::layout::ACT_DIM;
use simworker::batch::BatchEnv;
use simworker::expert::Expert;

/// Success rate and lift rate of the expert over `episodes` episodes per env.
fn expert_rates(n: usize, episodes: usize, seed: u64, noise_std: f32) -> (f64, f64, usize) {
    expert_rates_with(&EnvConfig::default(), n, episodes, seed, noise_std)
}

/// [`expert_rates`] in the envs of `cfg`.
fn expert_rates_with(cfg: &EnvConfig, n: usize, episodes: usize, seed: u64, noise_std: f32) -> (f64, f64, usize) {
    let mut batch = BatchEnv::new(cfg, n, seed).unwrap();
    let mut expert = Expert::new(cfg, batch.model(), n, seed, noise_std);
    let mut actions = vec![0.0; n * ACT_DIM];
    let mut finished = vec![0usize; n];
    let (mut total, mut success, mut lifted) = (0usize, 0usize, 0usize);
    while finished.iter().any(|&f| f < episodes) {
        expert.act(&batch.buffers().obs, &mut actions);
        batch.step(&actions);
        let b = batch.buffers();
        for (i, f) in finished.iter_mut().enumerate() {
            if b.done(i) {
                expert.episode_ended(i);
                if *f < episodes {
                    total += 1;
                    success += b.ep_success[i] as usize;
                    lifted += b.ep_lifted[i] as usize;
                }
                *f += 1;
            }
        }
    }
    (success as f64 / total as f64, lifted as f64 / total as f64, total)
}

/// ≥ 95 % of 1024 randomised episodes (cube spawn and goal drawn per episode) end with the cube
/// within 4 cm of the goal. Nothing attaches the cube: it is held by pad friction alone.
#[test]
fn expert_succeeds_in_at_least_95_percent_of_1024_episodes() {
    let (success, lifted, total) = expert_rates(64, 16, 2024, 0.0);
    eprintln!("expert: {total} episodes, success {:.3}, lifted {:.3}", success, lifted);
    assert_eq!(total, 1024);
    assert!(success >= 0.95, "success rate {success}");
    // A held lift (1 s above 4 cm): every successful episode carried the cube to a goal at
    // 0.25–0.5 m, so it held it for far longer.
    assert!(lifted >= success, "held-lift rate {lifted} below the success rate {success}");
}

/// With the robot's velocity-dependent forces semi-implicit (`solver.implicit_coriolis = true`,
/// rapier's own treatment and the default before 2026-12-24: a second mass matrix per step) the
/// grasp holds as well: ≥ 95 % of 256 episodes.
#[test]
fn expert_succeeds_with_semi_implicit_velocity_forces() {
    let mut cfg = EnvConfig::default();
    cfg.solver.implicit_coriolis = true;
    let (success, lifted, total) = expert_rates_with(&cfg, 64, 4, 2025, 0.0);
    eprintln!("expert, semi-implicit velocity forces: {total} episodes, success {success:.3}, lifted {lifted:.3}");
    assert_eq!(total, 256);
    assert!(success >= 0.95, "success rate {success}");
    assert!(lifted >= success, "held-lift rate {lifted} below the success rate {success}");
}

/// With action noise (for diverse demonstrations) the expert still mostly succeeds.
#[test]
fn noisy_expert_still_mostly_succeeds() {
    let (success, _, total) = expert_rates(32, 4, 77, 0.02);
    eprintln!("noisy expert (std 0.02): {total} episodes, success {success:.3}");
    assert!(success >= 0.9, "success rate {success}");
}

/// The expert's arm actions are smooth: between two control steps no arm action changes by
/// more than 0.25 (a 0.125 rad target change in 20 ms), and on average by far less — what BC
/// needs to imitate it. (The gripper value flips between ±1 by design.)
#[test]
fn expert_arm_actions_are_smooth() {
    let cfg = EnvConfig::default();
    let n = 16;
    let mut batch = BatchEnv::new(&cfg, n, 31).unwrap();
    let mut expert = Expert::new(&cfg, batch.model(), n, 31, 0.0);
    let mut actions = vec![0.0; n * ACT_DIM];
    let mut prev = vec![f32::NAN; n * ACT_DIM];
    let (mut worst, mut sum, mut count) = (0.0f32, 0.0f64, 0u64);
    for _ in 0..250 {
        expert.act(&batch.buffers().obs, &mut actions);
        for i in 0..n {
            for k in 0..7 {
                let d = (actions[i * ACT_DIM + k] - prev[i * ACT_DIM + k]).abs();
                if d.is_finite() {
                    worst = worst.max(d);
                    sum += d as f64;
                    count += 1;
                }
            }
        }
        prev.copy_from_slice(&actions);
        batch.step(&actions);
        for i in 0..n {
            if batch.buffers().done(i) {
                expert.episode_ended(i);
                prev[i * ACT_DIM..(i + 1) * ACT_DIM].fill(f32::NAN);
            }
        }
    }
    let mean = sum / count as f64;
    eprintln!("expert arm action change per step: max {worst:.4}, mean {mean:.5}");
    assert!(worst < 0.25, "largest step-to-step arm action change {worst}");
    assert!(mean < 0.02, "mean step-to-step arm action change {mean}");
}
