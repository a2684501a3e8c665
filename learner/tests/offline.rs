//! BC and ArCHer on small hand-built datasets: the losses do what their equations say.
//!
//! One observation, two demonstrated chunks of k = 4 actions: "bad" (all −0.5, reward 0) and
//! "good" (all +0.5, reward 100 on its first step), each a demonstration that ends the episode
//! (terminated), so the Q target is exactly `reward_scale · R`: 0 and 1 in scaled units. Then:
//!
//! - V, regressed by expectile τ toward Q_target over the two chunks, converges to the
//!   τ-expectile of {0, 1} with equal weights, which is τ itself;
//! - the target network follows `θ̄ ← θ̄ + polyak · (θ − θ̄)` exactly;
//! - the advantage weights exp(β·(Q̄ − V)) are cut at `max_weight` for the good chunk and ≈ 0
//!   for the bad one, and the actor's mean moves toward the good chunk;
//! - BC's MSE drives the means onto the demonstration; its NLL also shrinks σ; checkpoints
//!   carry the counters `train --init` reads, and ArCHer's saved V head is in raw units.

use shared::dataset::{ChunkBatch, ChunkSamples, DemoInfo, DemoMeta, Demos, Ending};
use shared::layout::{ACT_DIM, OBS_DIM};
use shared::nn::{checkpoint, ActMode, ActorCritic, InferWorkspace, ModelConfig};

use learner::archer::{Archer, ArcherConfig};
use learner::bc::{Bc, BcConfig, BcLoss};

const K: usize = 4;

/// A small, fast model (the equations do not depend on its size).
fn tiny() -> ActorCritic {
    let cfg = ModelConfig {
        d_model: 16,
        n_heads: 2,
        d_ff: 32,
        enc_layers: 1,
        dec_layers: 1,
        head_hidden: 16,
        chunk_len: K,
        ..ModelConfig::default()
    };
    ActorCritic::new(cfg, 3).unwrap()
}

fn obs() -> Vec<f32> {
    (0..OBS_DIM).map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.1).collect()
}

/// Demo 0: the bad chunk (R = 0); demo 1: the good chunk (R = 100). Both terminate.
fn two_chunks() -> Demos {
    let o = obs();
    let mut d = Demos {
        meta: DemoMeta::new(K as u32, Default::default()),
        obs: Vec::new(),
        actions: Vec::new(),
        rewards: Vec::new(),
        next_obs: vec![0.0; 2 * OBS_DIM],
        demos: Vec::new(),
    };
    for (i, (a, r)) in [(-0.5f32, 0.0f32), (0.5, 100.0)].into_iter().enumerate() {
        for t in 0..K {
            d.obs.extend_from_slice(&o);
            d.actions.extend(std::iter::repeat_n(a, ACT_DIM));
            d.rewards.push(if t == 0 { r } else { 0.0 });
        }
        d.demos.push(DemoInfo {
            first_step: i * K,
            len: K,
            source_episode: i as u64,
            start_step: 0,
            ending: Ending::Terminated,
            success: true,
            lifted: true,
        });
    }
    d
}

/// A batch of `n` samples alternating bad, good (or only one of them).
fn batch(d: &Demos, which: &[u32], n: usize) -> ChunkBatch {
    let s = ChunkSamples::new(d, K, 0.98, false);
    assert_eq!(s.len(), 2);
    let idx: Vec<u32> = (0..n).map(|i| which[i % which.len()]).collect();
    let mut b = ChunkBatch::new(n, K);
    s.gather(d, &idx, &mut b);
    b
}

/// V(s) and Q(s, ·) of a model for the bad and the good chunk, in the model's units.
fn v_and_q(m: &ActorCritic, b: &ChunkBatch) -> (f32, f32, f32) {
    let mut ws = shared::nn::TrainWorkspace::new(m, 2);
    let h = m.forward_train(&mut ws, &b.obs[..2 * OBS_DIM], &b.actions[..2 * K * ACT_DIM], true).unwrap();
    (h.value[0], h.q[0], h.q[1])
}

/// Critic only: the actor path does not learn, so the trunk's features stay fixed.
fn critic_cfg(expectile: f32) -> ArcherConfig {
    ArcherConfig { actor_lr: 0.0, critic_lr: 3e-3, expectile, polyak: 0.05, actor_coef: 0.0, ..ArcherConfig::default() }
}

fn train_critic(expectile: f32, steps: usize) -> (Archer, ChunkBatch) {
    let d = two_chunks();
    let b = batch(&d, &[0, 1], 32);
    let mut a = Archer::new(tiny(), critic_cfg(expectile), 32, 1).unwrap();
    for _ in 0..steps {
        a.update(&b).unwrap();
    }
    (a, b)
}

#[test]
fn v_converges_to_the_expectile_of_q_over_the_demonstrated_chunks() {
    for tau in [0.5f32, 0.8] {
        let (a, b) = train_critic(tau, 1500);
        let (v, q_bad, q_good) = v_and_q(a.model(), &b);
        assert!(q_bad.abs() < 0.05 && (q_good - 1.0).abs() < 0.05, "τ {tau}: Q(bad) {q_bad}, Q(good) {q_good}, expected 0 and 1");
        assert!((v - tau).abs() < 0.06, "τ {tau}: V = {v}, the {tau}-expectile of {{0, 1}} is {tau}");
    }
}

#[test]
fn the_target_follows_the_polyak_rule_exactly() {
    let d = two_chunks();
    let b = batch(&d, &[0, 1], 8);
    for polyak in [0.0f32, 0.1, 1.0] {
        let mut a = Archer::new(tiny(), ArcherConfig { polyak, ..ArcherConfig::default() }, 8, 1).unwrap();
        for _ in 0..3 {
            let before: Vec<f32> = a.target().params().to_vec();
            a.update(&b).unwrap();
            let (online, target) = (a.model().params(), a.target().params());
            assert!(online.iter().zip(&before).any(|(o, t)| o != t), "the online model did not learn");
            for i in 0..online.len() {
                let want = before[i] + polyak * (online[i] - before[i]);
                assert_eq!(target[i].to_bits(), want.to_bits(), "polyak {polyak}: parameter {i}");
            }
        }
    }
}

#[test]
fn advantage_weights_are_clipped_and_the_actor_moves_toward_the_better_chunk() {
    let (critic, _) = train_critic(0.8, 1500);
    let d = two_chunks();
    // Reuse the trained critic with an actor: β = 50, weights capped at 20.
    let trained = critic.model().clone();
    let cfg = ArcherConfig { beta: 50.0, max_weight: 20.0, actor_lr: 0.0, critic_lr: 0.0, polyak: 0.0, ..ArcherConfig::default() };
    let mut a = Archer::new(trained.clone(), cfg, 16, 1).unwrap();
    // Good chunk: Q̄ − V ≈ 1 − 0.8 (scaled) → exp(50 · 0.2) ≫ 20: every weight is cut at 20.
    let good = a.update(&batch(&d, &[1], 16)).unwrap();
    assert_eq!(good.weight_clip_frac, 1.0, "{good:?}");
    assert!((good.weight_mean - 20.0).abs() < 1e-4, "{good:?}");
    // Bad chunk: Q̄ − V ≈ −0.8 → exp(−40): no weight, nothing cut.
    let bad = a.update(&batch(&d, &[0], 16)).unwrap();
    assert_eq!(bad.weight_clip_frac, 0.0, "{bad:?}");
    assert!(bad.weight_mean < 1e-3, "{bad:?}");
    assert!(good.adv_mean > 0.0 && bad.adv_mean < 0.0, "advantages (raw units): good {}, bad {}", good.adv_mean, bad.adv_mean);

    // With the actor learning (β = 3), the mean action moves toward the good chunk (+0.5).
    let cfg = ArcherConfig { beta: 3.0, actor_lr: 1e-3, critic_lr: 1e-3, polyak: 0.05, ..ArcherConfig::default() };
    let mut a = Archer::new(trained, cfg, 32, 1).unwrap();
    let mixed = batch(&d, &[0, 1], 32);
    for _ in 0..300 {
        a.update(&mixed).unwrap();
    }
    let mean = mean_action(a.model());
    assert!(mean > 0.3, "mean action {mean}: expected it near the good chunk's +0.5, away from −0.5");
}

fn mean_action(m: &ActorCritic) -> f32 {
    let mut ws = InferWorkspace::new(m, 1);
    let (mut act, mut lp, mut v) = (vec![0.0; K * ACT_DIM], vec![0.0], vec![0.0]);
    m.act(&mut ws, &obs(), ActMode::Mean, &mut act, &mut lp, &mut v).unwrap();
    act.iter().sum::<f32>() / act.len() as f32
}

#[test]
fn bc_fits_the_demonstration_and_nll_shrinks_sigma() {
    let d = two_chunks();
    let good = batch(&d, &[1], 16);
    for loss in [BcLoss::Mse, BcLoss::Nll] {
        let mut bc = Bc::new(tiny(), BcConfig { lr: 3e-3, loss, ..BcConfig::default() }, 16, 1);
        let first = bc.update(&good).unwrap();
        let mut last = first;
        for _ in 0..400 {
            last = bc.update(&good).unwrap();
        }
        assert!(last.mse < 0.01 && last.mse < first.mse / 10.0, "{loss:?}: mse {} → {}", first.mse, last.mse);
        assert!((mean_action(bc.model()) - 0.5).abs() < 0.1, "{loss:?}");
        if loss == BcLoss::Nll {
            assert!(last.log_std < first.log_std - 0.5, "NLL should shrink σ: log σ {} → {}", first.log_std, last.log_std);
        } else {
            assert!((last.log_std - first.log_std).abs() < 0.5, "MSE does not train σ much: log σ {} → {}", first.log_std, last.log_std);
        }
    }
}

#[test]
fn checkpoints_carry_the_counters_train_init_reads_and_archer_saves_raw_values() {
    let dir = std::env::temp_dir().join(format!("liftrl-offline-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let d = two_chunks();
    let b = batch(&d, &[0, 1], 8);
    let mut bc = Bc::new(tiny(), BcConfig::default(), 8, 1);
    bc.update(&b).unwrap();
    bc.save(&dir.join("bc.safetensors"), None).unwrap();
    let ck = checkpoint::load(&dir.join("bc.safetensors"), None).unwrap();
    let c = ck.train.unwrap().counters;
    assert_eq!((c.get("pretrain.steps"), c.get("pretrain.critic")), (Some(&1), None));

    let (a, b) = train_critic(0.8, 50);
    a.save(&dir.join("ar.safetensors"), None).unwrap();
    let ck = checkpoint::load(&dir.join("ar.safetensors"), None).unwrap();
    let c = ck.train.unwrap().counters;
    assert_eq!((c.get("pretrain.steps"), c.get("pretrain.critic")), (Some(&50), Some(&1)));
    let (v_scaled, q_scaled, _) = v_and_q(a.model(), &b);
    let (v_raw, q_raw, _) = v_and_q(&ck.model, &b);
    let s = a.config().reward_scale;
    assert!((v_raw * s - v_scaled).abs() < 1e-5 * v_scaled.abs().max(1.0), "V: saved {v_raw}, trained {v_scaled} (scale {s})");
    assert!((q_raw * s - q_scaled).abs() < 1e-5 * q_scaled.abs().max(1.0), "Q: saved {q_raw}, trained {q_scaled}");
    // The policy is unchanged by the rescaling.
    assert_eq!(mean_action(&ck.model).to_bits(), mean_action(a.model()).to_bits());
    std::fs::remove_dir_all(dir).unwrap();
}
