//! Physical facts of the lift env. Run in release (`cargo test --release`): rapier is ~180×
//! slower in debug builds.

use std::sync::Arc;

use rapier3d::math::{Pose, Rotation, Vector};
use shared::env_config::EnvConfig;
use shared::layout::{ACT_DIM, ARM_DOF, OBS_DIM, ROBOT_DOF};
use simworker::batch::BatchEnv;
use simworker::env::LiftEnv;
use simworker::expert::{Expert, Phase};
use simworker::reward::RewardWeights;
use simworker::robot::RobotModel;

fn robot() -> Arc<RobotModel> {
    Arc::new(RobotModel::embedded().unwrap())
}

fn env_with(cfg: EnvConfig, seed: u64) -> LiftEnv {
    LiftEnv::new(Arc::new(cfg), robot(), seed, 0).unwrap()
}

/// Largest deviation of the 9 joints from the default pose over `steps` zero-action steps.
fn max_sag(cfg: EnvConfig, steps: usize) -> f32 {
    let weights = RewardWeights::at_step(&cfg.reward, 0);
    let mut env = env_with(cfg, 1);
    let q0 = env.joint_positions();
    let mut worst = 0.0f32;
    for _ in 0..steps {
        let r = env.step(&[0.0; ACT_DIM], &weights);
        assert!(r.end.is_none(), "the episode must not end inside the window");
        for (q, q0) in env.joint_positions().iter().zip(&q0) {
            worst = worst.max((q - q0).abs());
        }
    }
    worst
}

/// Zero action = "stay at the default pose": with gravity compensation (like the real
/// Franka's controller) the arm holds it within 0.01 rad for 5 s. Without it, plain PD at
/// stiffness 80 sags well past that — the check can fail.
#[test]
fn zero_action_holds_the_default_pose_for_five_seconds() {
    let cfg = EnvConfig { episode_length_s: 6.0, ..EnvConfig::default() };
    let steps = 250; // 5 s at 50 Hz
    let sag = max_sag(cfg.clone(), steps);
    assert!(sag < 0.01, "compensated arm moved {sag} rad");

    let mut plain = cfg;
    plain.control.gravity_compensation = false;
    let sag = max_sag(plain, steps);
    assert!(sag > 0.01, "plain PD should sag, moved only {sag} rad");
}

/// A cube dropped (tilted, from 13 cm) onto the table comes to rest on a face, then moves less
/// than 1 mm over 5 s. Sleeping is off here, so the contacts themselves must hold it still.
#[test]
fn dropped_cube_comes_to_rest_and_stays() {
    let mut cfg = EnvConfig { episode_length_s: 20.0, ..EnvConfig::default() };
    cfg.scene.cube_can_sleep = false;
    let weights = RewardWeights::at_step(&cfg.reward, 0);
    let half = cfg.scene.cube_size / 2.0;
    let mut env = env_with(cfg, 2);
    let tilt = Rotation::from_axis_angle(Vector::new(1.0, 1.0, 0.3).normalize(), 0.5);
    env.place_cube(Pose::from_parts(Vector::new(0.55, 0.15, 0.15), tilt));
    for _ in 0..75 {
        env.step(&[0.0; ACT_DIM], &weights); // 1.5 s to fall and settle
    }
    let rest = env.cube_pose();
    assert!((rest.translation.z - half).abs() < 1e-3, "rests at z = {}", rest.translation.z);
    let mut moved = 0.0f32;
    for _ in 0..250 {
        env.step(&[0.0; ACT_DIM], &weights);
        moved = moved.max((env.cube_pose().translation - rest.translation).length());
    }
    assert!(moved < 1e-3, "the resting cube moved {moved} m");
    let turned = (env.cube_pose().rotation * rest.rotation.inverse()).to_scaled_axis().length();
    assert!(turned < 0.01, "the resting cube turned {turned} rad");
}

/// Runs the expert on `n` envs until each has finished `episodes` episodes; calls `check`
/// after every control step.
fn run_expert(n: usize, episodes: usize, seed: u64, mut check: impl FnMut(&BatchEnv, &Expert)) -> (usize, usize) {
    let cfg = EnvConfig::default();
    let mut batch = BatchEnv::new(&cfg, n, seed).unwrap();
    let mut expert = Expert::new(&cfg, batch.model(), n, seed, 0.0);
    let mut actions = vec![0.0; n * ACT_DIM];
    let mut finished = vec![0usize; n];
    let (mut done, mut success) = (0, 0);
    while finished.iter().any(|&f| f < episodes) {
        expert.act(&batch.buffers().obs, &mut actions);
        batch.step(&actions);
        check(&batch, &expert);
        for (i, f) in finished.iter_mut().enumerate() {
            if batch.buffers().done(i) {
                expert.episode_ended(i);
                if *f < episodes {
                    done += 1;
                    success += batch.buffers().ep_success[i] as usize;
                }
                *f += 1;
            }
        }
    }
    (done, success)
}

/// Once the expert has closed the gripper and lifted, the cube stays between the closed
/// fingers while the arm carries it to the goal: at every carried step the cube is off the
/// table, within 2 cm of the TCP, the finger gap equals the cube width (held by the pads, not
/// squeezed through them and not dangling), and the coupled fingers stay symmetric.
#[test]
fn grasped_cube_stays_in_the_closed_gripper_while_carried() {
    let cfg = EnvConfig::default();
    let mut carried_steps = 0;
    let mut carried_envs = std::collections::HashSet::new();
    run_expert(32, 1, 5, |batch, expert| {
        for i in 0..batch.num_envs() {
            if expert.phase(i) != Phase::Carry || batch.buffers().done(i) {
                continue;
            }
            let env = batch.env(i);
            let q = env.joint_positions();
            let gap = q[ARM_DOF] + q[ARM_DOF + 1];
            let offset = (env.cube_position() - env.tcp_position()).length();
            assert!(env.cube_position().z > cfg.reward.lift_height, "env {i}: carried cube at z {}", env.cube_position().z);
            assert!(offset < 0.02, "env {i}: cube {offset} m from the TCP");
            assert!((gap - cfg.scene.cube_size).abs() < 0.004, "env {i}: finger gap {gap} for a {} m cube", cfg.scene.cube_size);
            // The fingers are coupled (URDF <mimic>): they close symmetrically on the cube.
            assert!((q[ARM_DOF] - q[ARM_DOF + 1]).abs() < 1e-3, "env {i}: fingers at {} and {}", q[ARM_DOF], q[ARM_DOF + 1]);
            carried_steps += 1;
            carried_envs.insert(i);
        }
    });
    assert!(carried_envs.len() >= 30, "only {} of 32 envs got to carry the cube", carried_envs.len());
    assert!(carried_steps > 32 * 50);
}

/// Random and extreme actions (targets far beyond the limits, gripper slamming) never take a
/// joint past its URDF limits.
#[test]
fn joint_limits_are_never_exceeded() {
    let cfg = EnvConfig::default();
    let n = 16;
    let mut batch = BatchEnv::new(&cfg, n, 9).unwrap();
    let model = batch.model().clone();
    let joints: Vec<usize> = model.arm_joints.iter().chain(&model.finger_joints).copied().collect();
    let mut rng = 0x2545_F491_4F6C_DD1Du64;
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 40) as f32 / (1u64 << 24) as f32
    };
    let mut actions = vec![0.0; n * ACT_DIM];
    let mut worst = 0.0f32;
    for step in 0..1500 {
        // Hold each random action for 25 steps (0.5 s) so joints build up speed into the limits.
        if step % 25 == 0 {
            for a in actions.iter_mut() {
                let u = next();
                *a = if u < 0.2 {
                    10.0
                } else if u < 0.4 {
                    -10.0
                } else {
                    6.0 * next() - 3.0
                };
            }
        }
        batch.step(&actions);
        for i in 0..n {
            let q = batch.env(i).joint_positions();
            for (k, &j) in joints.iter().enumerate() {
                let joint = &model.joints[j];
                let over = (joint.lower - q[k]).max(q[k] - joint.upper);
                worst = worst.max(over);
                assert!(over <= 0.0, "env {i} step {step}: {} = {} outside [{}, {}]", joint.name, q[k], joint.lower, joint.upper);
            }
        }
    }
    // The actions did drive joints onto their limits (the check was not vacuous).
    assert!(worst > -1e-3, "no joint came within 1 mrad of a limit (closest {worst})");
}

/// Plays `steps` control steps of seeded pseudo-random actions on a batch; returns every
/// observation seen.
fn trajectory(n: usize, seed: u64, steps: usize, threads: usize) -> Vec<f32> {
    trajectory_with(EnvConfig { episode_length_s: 2.0, ..EnvConfig::default() }, n, seed, steps, threads)
}

/// [`trajectory`] in the envs of `cfg`.
fn trajectory_with(cfg: EnvConfig, n: usize, seed: u64, steps: usize, threads: usize) -> Vec<f32> {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    pool.install(|| {
        let mut batch = BatchEnv::new(&cfg, n, seed).unwrap();
        let mut out = Vec::new();
        let mut actions = vec![0.0; n * ACT_DIM];
        for s in 0..steps {
            for (i, a) in actions.iter_mut().enumerate() {
                let x = ((i % ACT_DIM) as u64 * 7919 + (i / ACT_DIM % 2) as u64 * 104729 + s as u64 * 15485863) % 1000;
                *a = x as f32 / 500.0 - 1.0;
            }
            batch.step(&actions);
            out.extend_from_slice(&batch.buffers().obs);
        }
        out
    })
}

/// One seed reproduces the same trajectory bit for bit — across runs, thread counts, and
/// batch sizes (env `i` does not depend on the other envs).
#[test]
fn same_seed_gives_the_same_trajectory_bit_for_bit() {
    let steps = 150; // crosses an episode boundary (100 steps) and its reset
    let a = trajectory(4, 21, steps, 2);
    let b = trajectory(4, 21, steps, 2);
    let c = trajectory(4, 21, steps, 1);
    assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()), "two runs differ");
    assert!(a.iter().zip(&c).all(|(x, y)| x.to_bits() == y.to_bits()), "1 and 2 threads differ");
    // The action pattern depends on the env index parity only, so env 1 of a 2-env batch
    // gets the same actions as env 1 of a 4-env batch.
    let d = trajectory(2, 21, steps, 2);
    for s in 0..steps {
        let in4 = &a[(s * 4 + 1) * OBS_DIM..(s * 4 + 2) * OBS_DIM];
        let in2 = &d[(s * 2 + 1) * OBS_DIM..(s * 2 + 2) * OBS_DIM];
        assert!(in4.iter().zip(in2).all(|(x, y)| x.to_bits() == y.to_bits()), "env 1 depends on the batch size at step {s}");
    }
    let other = trajectory(4, 22, steps, 2);
    assert_ne!(a, other, "another seed must give another trajectory");
}

/// The robot's velocity-dependent forces applied explicitly (the default,
/// `solver.implicit_coriolis = false`) move the arm as rapier's semi-implicit treatment
/// (`true`) does, to within what one integrator's O(dt) differs from the other's: the same
/// actions from the same states give joint positions within 0.01 rad of each other over 1 s of
/// fast pseudo-random motion — and not the same bits (the setting reaches rapier). The arm also
/// holds its default pose with the semi-implicit setting
/// (`zero_action_holds_the_default_pose_for_five_seconds` checks the default).
#[test]
fn explicit_velocity_forces_move_the_arm_like_the_semi_implicit_ones() {
    let cfg = EnvConfig { episode_length_s: 2.0, ..EnvConfig::default() };
    assert!(!cfg.solver.implicit_coriolis, "the default applies the velocity-dependent forces explicitly");
    let mut semi_implicit = cfg.clone();
    semi_implicit.solver.implicit_coriolis = true;
    let steps = 50; // 1 s, inside the first episode
    let (a, b) = (trajectory_with(semi_implicit.clone(), 4, 5, steps, 1), trajectory_with(cfg, 4, 5, steps, 1));
    let mut worst = 0.0f32;
    for (oa, ob) in a.chunks(OBS_DIM).zip(b.chunks(OBS_DIM)) {
        for j in 0..ROBOT_DOF {
            worst = worst.max((oa[j] - ob[j]).abs());
        }
    }
    assert!(a.iter().all(|x| x.is_finite()), "semi-implicit velocity forces gave a non-finite observation");
    eprintln!("explicit against semi-implicit velocity forces: largest joint difference {worst} rad over {steps} steps");
    assert!(worst > 0.0, "the two settings gave the same bits: implicit_coriolis does not reach rapier");
    assert!(worst < 0.01, "explicit velocity forces moved a joint {worst} rad away from the semi-implicit ones");
    let sag = max_sag(EnvConfig { episode_length_s: 6.0, ..semi_implicit }, 250);
    assert!(sag < 0.01, "with semi-implicit velocity forces the compensated arm moved {sag} rad");
}

/// NaN, ±inf and huge actions never put NaN/inf into observations and never panic: huge finite
/// values are clamped to ±action_clip, non-finite ones end the episode (counted) unapplied.
#[test]
fn nan_inf_and_huge_actions_are_contained() {
    let cfg = EnvConfig::default();
    let n = 8;
    let mut batch = BatchEnv::new(&cfg, n, 4).unwrap();
    let palette = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e30, -1e30, 1e6, -3.0e38, 0.3];
    let mut actions = vec![0.0; n * ACT_DIM];
    let mut bad_action_episodes = 0;
    for s in 0..400usize {
        for (i, a) in actions.iter_mut().enumerate() {
            // Mostly huge finite values; a non-finite value in about 1 action in 12.
            let pick = (i * 31 + s * 17) % 97;
            *a = if pick < 4 { palette[pick % 3] } else { palette[3 + pick % 5] };
        }
        batch.step(&actions);
        let b = batch.buffers();
        assert!(b.obs.iter().all(|v| v.is_finite()), "non-finite observation at step {s}");
        assert!(b.reward.iter().all(|v| v.is_finite()), "non-finite reward at step {s}");
        for i in 0..n {
            let last = &b.obs[i * OBS_DIM + 28..(i + 1) * OBS_DIM];
            assert!(last.iter().all(|v| v.abs() <= cfg.control.action_clip), "unclamped last action {last:?}");
            bad_action_episodes += b.bad_action[i] as u64;
        }
    }
    assert!(bad_action_episodes > 0);
    assert_eq!(batch.bad_action_resets(), bad_action_episodes);
    assert_eq!(batch.bad_state_resets(), 0, "clamped actions must not break the physics");
}

/// The env wires the right quantities into the reward: on a constructed state (arm at its
/// default pose, cube placed at a known spot) each term matches a value worked out by hand
/// from the default TCP position, which Franka's DH parameters put at (0.46333, 0, 0.38549).
#[test]
fn env_reward_terms_match_hand_computed_values() {
    let cfg = EnvConfig { episode_length_s: 10.0, ..EnvConfig::default() };
    let weights = RewardWeights::at_step(&cfg.reward, 0);
    let mut env = env_with(cfg.clone(), 3);
    let tcp = Vector::new(0.46333, 0.0, 0.38549);
    // Cube resting on the table 0.3 m right of and below... the TCP: reach from the distance.
    let cube = Vector::new(0.5, 0.2, 0.02);
    env.place_cube(Pose::from_translation(cube));
    let a1 = [0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
    let r1 = env.step(&a1, &weights);
    let d = (cube - tcp).length(); // 0.40467
    let reach = 1.0 - (d / 0.1).tanh();
    assert!((r1.terms.reach - reach).abs() < 2e-4, "reach {} vs {reach}", r1.terms.reach);
    assert_eq!((r1.terms.lift, r1.terms.goal, r1.terms.precise), (0.0, 0.0, 0.0));
    // First step of the episode: the previous action is zero.
    assert!((r1.terms.action_rate - (0.01 + 1.0)).abs() < 1e-6);

    // A second action: the rate term is the squared difference.
    let a2 = [0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
    let r2 = env.step(&a2, &weights);
    assert!((r2.terms.action_rate - 4.0).abs() < 1e-6);
    let qd = env.joint_velocities();
    assert!((r2.terms.joint_vel - qd.iter().map(|v| v * v).sum::<f32>()).abs() < 1e-6);

    // Cube held in the air at the goal: lift = 1 and both goal terms near 1 (it falls 2 mm
    // during the 0.02 s step: goal = 1 − tanh(0.002/0.3), precise = 1 − tanh(0.002/0.05)).
    let goal = env.goal();
    env.place_cube(Pose::from_translation(goal));
    let r3 = env.step(&a2, &weights);
    assert_eq!(r3.terms.lift, 1.0);
    // Two semi-implicit Euler steps of free fall: 0 + g·dt² + 2·g·dt².
    let fell = goal.z - env.cube_position().z;
    assert!((fell - 3.0 * 9.81 * 1e-4).abs() < 1e-5, "fell {fell}");
    assert!((r3.terms.goal - (1.0 - (fell / 0.3).tanh())).abs() < 1e-3, "goal {}", r3.terms.goal);
    assert!((r3.terms.precise - (1.0 - (fell / 0.05).tanh())).abs() < 2e-3, "precise {}", r3.terms.precise);
    let expected = r3.terms.total(&weights);
    assert_eq!(r3.reward, expected);
    assert!(r3.reward > weights.scale * (15.0 + 16.0 * 0.99));
}

/// The penalty weights switch from −1e-4 to −0.1 at 10,000 common steps, visible in the
/// batch's rewards.
#[test]
fn curriculum_switch_changes_the_batch_rewards() {
    let cfg = EnvConfig::default();
    let mut batch = BatchEnv::new(&cfg, 2, 6).unwrap();
    let mut actions = vec![0.0; 2 * ACT_DIM];
    actions[0] = 2.0; // a large action change: a large action-rate term
    let penalty = |b: &BatchEnv, i: usize| {
        let t = &b.buffers().reward_terms[i * 6..(i + 1) * 6];
        let positive = 1.0 * t[0] + 15.0 * t[1] + 16.0 * t[2] + 5.0 * t[3];
        // In units of the raw terms (the reward is `env.reward.scale` times their sum).
        (b.buffers().reward[i] / cfg.reward.scale - positive, t[4] + t[5])
    };
    let switch = cfg.reward.curriculum_steps;
    batch.set_common_step_counter(switch - 1);
    batch.step(&actions);
    let (p, terms) = penalty(&batch, 0);
    assert!(terms > 3.9);
    assert!((p - (-1e-4 * terms)).abs() < 1e-5, "before the switch: {p} vs {}", -1e-4 * terms);
    assert_eq!(batch.common_step_counter(), switch);
    actions[0] = -2.0;
    batch.step(&actions);
    let (p, terms) = penalty(&batch, 0);
    assert!((p - (-0.1 * terms)).abs() < 1e-3 * terms.max(1.0), "after the switch: {p} vs {}", -0.1 * terms);
}

/// The first observation of an episode is the default pose at rest, the spawned cube and a
/// goal inside the configured ranges; its last-action group is zero.
#[test]
fn reset_observation_is_the_default_pose_with_random_cube_and_goal() {
    let cfg = EnvConfig::default();
    let batch = BatchEnv::new(&cfg, 64, 8).unwrap();
    let s = &cfg.scene;
    for i in 0..64 {
        let o = &batch.buffers().obs[i * OBS_DIM..(i + 1) * OBS_DIM];
        assert!(o[..2 * ROBOT_DOF].iter().all(|v| v.abs() < 1e-5), "joint group not at default/rest: {:?}", &o[..18]);
        let (x, y, z) = (o[18], o[19], o[20]);
        assert!((x - s.cube_spawn[0]).abs() <= 0.1 + 1e-6 && (y - s.cube_spawn[1]).abs() <= 0.25 + 1e-6);
        assert!((z - s.cube_spawn[2]).abs() < 1e-6);
        let (gx, gy, gz) = (o[21], o[22], o[23]);
        assert!((0.4..=0.6).contains(&gx) && (-0.25..=0.25).contains(&gy) && (0.25..=0.5).contains(&gz));
        assert_eq!(&o[24..28], &[1.0, 0.0, 0.0, 0.0]);
        assert!(o[28..].iter().all(|&v| v == 0.0));
    }
    // Different envs get different spawns.
    let o = &batch.buffers().obs;
    assert_ne!(o[18], o[OBS_DIM + 18]);
}

/// The scene snapshot has every URDF link at its simulated pose with its shapes, and the cube,
/// table and goal where the env has them; it serialises to JSON for the visualisation.
#[test]
fn snapshot_matches_the_simulated_scene() {
    let cfg = EnvConfig::default();
    let weights = RewardWeights::at_step(&cfg.reward, 0);
    let mut env = env_with(cfg.clone(), 12);
    let mut close = [0.0; ACT_DIM];
    close[7] = -1.0;
    for _ in 0..10 {
        env.step(&close, &weights); // fingers part-way closed: the finger frames must follow
    }
    let snap = env.snapshot();
    let model = env.model();
    assert_eq!(snap.links.len(), model.links.len());
    let link = |name: &str| snap.links.iter().find(|l| l.name == name).unwrap_or_else(|| panic!("no {name}"));
    let v = |p: [f32; 3]| Vector::new(p[0], p[1], p[2]);
    assert!((v(link("panda_hand_tcp").pose.pos) - env.tcp_position()).length() < 1e-5);
    // The finger frames sit q1 + q2 apart along the hand's y axis.
    let q = env.joint_positions();
    let gap = (v(link("panda_leftfinger").pose.pos) - v(link("panda_rightfinger").pose.pos)).length();
    assert!((gap - (q[ARM_DOF] + q[ARM_DOF + 1])).abs() < 1e-5, "finger frames {gap} apart, joints say {}", q[7] + q[8]);
    assert!(q[ARM_DOF] < 0.039, "the fingers should be closing");
    assert!(link("panda_hand").colliding && link("panda_leftfinger").colliding && !link("panda_link3").colliding);
    assert!(!link("panda_link3").shapes.is_empty());
    assert!((v(snap.cube.pose.pos) - env.cube_pose().translation).length() < 1e-6);
    let table_top = snap.table.pose.pos[2]
        + match snap.table.shapes[0].kind {
            simworker::snapshot::ShapeKind::Box { half_extents } => half_extents[2],
            other => panic!("table is a {other:?}"),
        };
    assert!(table_top.abs() < 1e-6, "table top at {table_top}");
    assert_eq!(v(snap.goal.pose.pos), env.goal());
    let json = serde_json::to_value(&snap).unwrap();
    assert_eq!(json["links"][1]["shapes"][0]["kind"], "capsule");
    assert!(json["cube"]["pose"]["quat"].as_array().unwrap().len() == 4);
}
