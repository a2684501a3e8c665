//! `Ppo::update` on plain buffers (no shared memory): the ratio on on-policy data, the value
//! clip on a constructed case, the critic on a synthetic reward stream, and the freeze.

use learner::ppo::{Minibatch, Ppo};
use learner::rollout::RolloutBuf;
use rand::{Rng, SeedableRng};
use shared::config::RunConfig;
use shared::layout::{ACT_DIM, OBS_DIM};
use shared::nn::{ActMode, InferWorkspace, ParamGroup};

/// A small run: 1 worker × `envs` envs, `t` chunk steps of k = 4 per segment, 2 minibatches.
fn config(envs: usize, t: usize, epochs: usize) -> RunConfig {
    let mut c = RunConfig::default();
    c.pipeline.workers = 1;
    c.pipeline.envs_per_worker = envs;
    c.ppo.steps_per_env = t * c.model.chunk_len;
    c.ppo.epochs = epochs;
    c.ppo.minibatches = 2;
    c.validate().unwrap();
    c
}

/// Observations spread like the task's (joint offsets, velocities, cube and goal positions).
fn random_obs(rng: &mut impl Rng, n: usize) -> Vec<f32> {
    (0..n * OBS_DIM).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

/// Fills `buf` with observations and the actions, log π and V the model's own sampler gives
/// them — what the actor writes — and with `reward(obs)` as every chunk's reward. Every chunk
/// ends its episode when `terminal` (so the return of a chunk is its reward), else none does.
fn fill(buf: &mut RolloutBuf, ppo: &Ppo, seed: u64, terminal: bool, reward: impl Fn(&[f32]) -> f32) {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let (envs, k) = (buf.action_layout.envs, buf.action_layout.chunk_len);
    let model = ppo.model();
    let mut ws = InferWorkspace::new(model, envs);
    let t_len = 2;
    let mut obs = random_obs(&mut rng, envs);
    for t in 0..=t_len {
        let next = random_obs(&mut rng, envs);
        {
            let st = buf.step_mut(0, t);
            st.obs.copy_from_slice(&obs);
            if t > 0 {
                // The rewards of chunk t − 1, whose observation was the previous `obs`.
                st.steps.fill(k as f32);
                st.terminated.fill(if terminal { 1.0 } else { 0.0 });
            }
        }
        if t < t_len {
            let a = buf.action_mut(0, t);
            model.act(&mut ws, &obs, ActMode::Sample(&mut rng), a.actions, a.logp, a.value).unwrap();
            let rewards: Vec<f32> = obs.chunks(OBS_DIM).map(&reward).collect();
            buf.step_mut(0, t + 1).reward.copy_from_slice(&rewards);
        }
        obs = next;
    }
}

#[test]
fn on_policy_first_minibatch_has_ratio_one_and_no_kl() {
    let cfg = config(64, 2, 1);
    for recompute in [false, true] {
        let mut cfg = cfg.clone();
        cfg.ppo.recompute_logp_old = recompute;
        let mut ppo = Ppo::new(&cfg).unwrap();
        let mut buf = RolloutBuf::new(1, 2, 64, cfg.model.chunk_len);
        fill(&mut buf, &ppo, 1, false, |o| o[0]);
        let st = ppo.update(&buf, &mut || {}).unwrap();
        assert!((st.first_ratio_mean - 1.0).abs() < 1e-5, "recompute {recompute}: first-minibatch ratio {}", st.first_ratio_mean);
        assert!(st.first_max_abs_log_ratio < 1e-4, "recompute {recompute}: max |log r| {}", st.first_max_abs_log_ratio);
        // The update moved the policy (an untrained model, lr 1e-4, 2 minibatches).
        assert!(st.update_kl > 0.0 && st.update_kl.is_finite(), "update KL {}", st.update_kl);
    }
}

#[test]
fn behaviour_log_prob_of_an_older_policy_shows_in_the_first_ratio_and_recompute_removes_it() {
    let cfg = config(64, 2, 1);
    let mut a = Ppo::new(&cfg).unwrap();
    let mut buf = RolloutBuf::new(1, 2, 64, cfg.model.chunk_len);
    fill(&mut buf, &a, 2, false, |o| o[1]);
    a.update(&buf, &mut || {}).unwrap();
    // `buf` is now one version old for `a`: lag 1.
    let lagged = a.update(&buf, &mut || {}).unwrap();
    assert!(lagged.first_max_abs_log_ratio > 1e-3, "a lag-1 ratio differs from 1: max |log r| {}", lagged.first_max_abs_log_ratio);
    let mut cfg_r = cfg.clone();
    cfg_r.ppo.recompute_logp_old = true;
    let mut b = Ppo::new(&cfg_r).unwrap();
    b.update(&buf, &mut || {}).unwrap();
    let st = b.update(&buf, &mut || {}).unwrap();
    assert!(st.first_max_abs_log_ratio < 1e-4, "recomputed log π_old: max |log r| {}", st.first_max_abs_log_ratio);
}

/// V_old = 0, target 1, ε = 0.2: a prediction of 0.5 is clipped to 0.2, whose error 0.8 is
/// the larger, so the loss is 0.64 and the gradient is zero (the clip holds it); a
/// prediction of 0.1 is inside the clip and the unclipped error 0.9 counts with its gradient.
#[test]
fn value_clipping_behaves_as_documented() {
    use shared::nn::loss::value_loss;
    let mut d = [0.0f32; 1];
    let l = value_loss(&[0.5], &[1.0], Some((&[0.0], 0.2)), 1.0, 1, &mut d);
    assert!((l - 0.64).abs() < 1e-6, "loss {l}");
    assert_eq!(d[0], 0.0);
    let mut d = [0.0f32; 1];
    let l = value_loss(&[0.1], &[1.0], Some((&[0.0], 0.2)), 1.0, 1, &mut d);
    assert!((l - 0.81).abs() < 1e-6, "loss {l}");
    assert!((d[0] - 2.0 * (0.1 - 1.0)).abs() < 1e-6, "gradient {}", d[0]);
    // Overshooting away from the target: the unclipped error is larger and counts.
    let mut d = [0.0f32; 1];
    let l = value_loss(&[-0.5], &[1.0], Some((&[0.0], 0.2)), 1.0, 1, &mut d);
    assert!((l - 2.25).abs() < 1e-6, "loss {l}");
    assert!((d[0] - 2.0 * (-1.5)).abs() < 1e-6);
}

/// A critic fed a fixed reward stream — each chunk's return is a smooth function of its
/// observation, whatever the actions — explains > 90 % of the return variance within 150
/// updates on a fresh model. A broken value path (units, clip, gradient into the V head and
/// the shared encoder, the rates) fails this. (With the encoder frozen, V from memory token 0
/// alone plateaus near 0.7 here: the critic needs the shared trunk.)
#[test]
fn critic_learns_a_synthetic_reward_stream() {
    let mut cfg = config(128, 2, 5);
    cfg.ppo.critic_lr = 1e-3;
    let mut ppo = Ppo::new(&cfg).unwrap();
    let reward = |o: &[f32]| 0.5 * o[0] - 0.3 * o[18] + 0.2 * o[9] * o[9];
    let mut ev = Vec::new();
    for it in 0..150u64 {
        let mut buf = RolloutBuf::new(1, 2, 128, cfg.model.chunk_len);
        fill(&mut buf, &ppo, 100 + it, true, reward);
        let st = ppo.update(&buf, &mut || {}).unwrap();
        ev.push(st.explained_variance);
        if st.explained_variance > 0.9 {
            break;
        }
    }
    let last = *ev.last().unwrap();
    eprintln!("explained variance after {} updates: {last:.3} (first {:.3})", ev.len(), ev[0]);
    assert!(last > 0.9, "explained variance stayed below 0.9: {ev:?}");
}

/// While frozen the policy path is bit-identical and the optimiser applies rate 0 to it; after
/// the freeze the logged rate is the optimiser's Policy rate and policy tensors move.
#[test]
fn freeze_then_the_logged_actor_rate_is_the_applied_one() {
    let mut cfg = config(64, 2, 1);
    cfg.ppo.freeze_actor_iters = 1;
    let mut ppo = Ppo::new(&cfg).unwrap();
    let mut buf = RolloutBuf::new(1, 2, 64, cfg.model.chunk_len);
    fill(&mut buf, &ppo, 3, false, |o| o[2]);
    let policy: Vec<_> = ppo.model().layout().group(ParamGroup::Policy).map(|e| e.range()).collect();
    let before = ppo.model().params().to_vec();
    let st = ppo.update(&buf, &mut || {}).unwrap();
    for r in &policy {
        assert_eq!(&ppo.model().params()[r.clone()], &before[r.clone()], "frozen policy moved");
    }
    assert_eq!(st.actor_lr, 0.0);
    assert_eq!(st.update_kl, 0.0, "a frozen policy's update KL");
    let before = ppo.model().params().to_vec();
    let st = ppo.update(&buf, &mut || {}).unwrap();
    assert_eq!(st.actor_lr, ppo.optimizer().lr(ParamGroup::Policy) as f64);
    assert!(policy.iter().all(|r| ppo.model().params()[r.clone()] != before[r.clone()]), "every policy tensor trains after the freeze");
    let steps = ppo.optimizer().steps();
    for (i, e) in ppo.model().layout().entries().iter().enumerate() {
        let want = if e.group == ParamGroup::Value { 4 } else { 2 };
        assert_eq!(steps[i], want, "{}: AdamW steps", e.name);
    }
}

/// The public minibatch step (what `bench policy` times) checks its slices.
#[test]
fn train_minibatch_refuses_mismatched_slices() {
    let cfg = config(64, 2, 1);
    let mut ppo = Ppo::new(&cfg).unwrap();
    let (b, ka) = (8, cfg.model.chunk_len * ACT_DIM);
    let (obs, act, z) = (vec![0.1; b * OBS_DIM], vec![0.0; b * ka], vec![0.0; b]);
    let ok =
        Minibatch { obs: &obs, actions: &act, logp_old: &z, v_old: &z, advantages: &z, returns: &z, prior_mu: &[], prior_log_std: &[] };
    ppo.train_minibatch(&ok).unwrap();
    let short = Minibatch { actions: &act[..ka], ..ok };
    let e = ppo.train_minibatch(&short).unwrap_err().to_string();
    assert!(e.contains("actions"), "{e}");
}

/// `ppo.init_std_scale` starts fine-tuning from the pretrained weights with every σ scaled: the
/// parameters are the file's, the config's log σ bounds shifted (what the launcher writes to
/// the run's config.toml); a run config that was not shifted the same way is refused.
#[test]
fn init_std_scale_keeps_the_weights_and_shifts_the_bounds() {
    let cfg = config(4, 2, 1);
    let model = shared::nn::ActorCritic::new(cfg.model.clone(), 5).unwrap();
    let dir = std::env::temp_dir().join(format!("liftrl-ppo-init-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("pre.safetensors");
    let train = shared::nn::checkpoint::TrainState {
        counters: [("pretrain.critic".to_string(), 1)].into(),
        // Saved at this run's reward scale, so the critic is taken as it is.
        extra: [("pretrain.reward_scale".to_string(), vec![cfg.env.reward.scale])].into(),
        ..Default::default()
    };
    shared::nn::checkpoint::save(&path, &model, Some(&train)).unwrap();

    let mut scaled = cfg.clone();
    scaled.ppo.init_std_scale = 0.25;
    scaled.model = cfg.model.with_std_scale(0.25);
    let ppo = Ppo::from_pretrained(&scaled, &path).unwrap();
    assert!(ppo.model().params() == model.params(), "the weights are the file's");
    assert_eq!(ppo.model().config(), &scaled.model);
    assert!((ppo.model().config().log_std_min - (cfg.model.log_std_min + 0.25f32.ln())).abs() < 1e-6);

    let mut unshifted = cfg.clone();
    unshifted.ppo.init_std_scale = 0.25;
    let err = Ppo::from_pretrained(&unshifted, &path).err().expect("a config that was not shifted is refused").to_string();
    assert!(err.contains("log_std") && err.contains("pre.safetensors"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Parameter-efficient fine-tuning: with `ppo.trainable = last_block` (or `heads`) only the
/// scope's tensors move, every other one stays bit-identical, and the optimiser counts steps
/// for those tensors only.
#[test]
fn pet_trains_only_its_part() {
    use shared::config::Trainable;
    use shared::nn::BackwardScope;
    for t in [Trainable::LastBlock, Trainable::Heads] {
        let mut cfg = config(64, 2, 1);
        cfg.ppo.trainable = t;
        let mut ppo = Ppo::new(&cfg).unwrap();
        let mut buf = RolloutBuf::new(1, 2, 64, cfg.model.chunk_len);
        fill(&mut buf, &ppo, 4, false, |o| o[3]);
        let before = ppo.model().params().to_vec();
        ppo.update(&buf, &mut || {}).unwrap();
        let scope = BackwardScope::of(t, cfg.model.dec_layers);
        let mut moved = 0;
        for (i, e) in ppo.model().layout().entries().iter().enumerate() {
            let same = ppo.model().params()[e.range()] == before[e.range()];
            if scope.trains(&e.name) {
                moved += usize::from(!same);
                assert_eq!(ppo.optimizer().steps()[i], 2, "{t:?} {}", e.name);
            } else {
                assert!(same, "{t:?}: frozen {} moved", e.name);
                assert_eq!(ppo.optimizer().steps()[i], 0, "{t:?} {}", e.name);
            }
        }
        assert!(moved > 4, "{t:?}: the trainable part learns ({moved} tensors moved)");
    }
}

/// KL-to-prior: the term is 0 at the start (the prior is the starting policy), and with a
/// large β, updates from a policy away from its prior pull it back: the KL to the prior falls.
#[test]
fn kl_to_prior_pulls_the_policy_back() {
    let mut cfg = config(64, 2, 2);
    cfg.ppo.kl_prior_coef = 1.0;
    cfg.ppo.schedule = shared::config::LrSchedule::Fixed;
    cfg.ppo.actor_lr = 1e-3;
    cfg.ppo.entropy_coef = 0.0;
    assert!(Ppo::new(&cfg).err().unwrap().to_string().contains("train --init"));
    let prior = shared::nn::ActorCritic::new(cfg.model.clone(), 8).unwrap();
    // At the prior (the actor frozen for this update, so it stays there): the KL is zero.
    let mut frozen = cfg.clone();
    frozen.ppo.freeze_actor_iters = 1;
    let mut at = Ppo::from_models(&frozen, prior.clone(), Some(prior.clone())).unwrap();
    let mut buf = RolloutBuf::new(1, 2, 64, cfg.model.chunk_len);
    fill(&mut buf, &at, 5, false, |_| 0.0);
    let st = at.update(&buf, &mut || {}).unwrap();
    assert!(st.kl_prior.abs() < 1e-6, "KL at the prior: {}", st.kl_prior);
    // From another model: the prior term pulls it towards the prior.
    let other = shared::nn::ActorCritic::new(cfg.model.clone(), 9).unwrap();
    let mut ppo = Ppo::from_models(&cfg, other, Some(prior)).unwrap();
    let mut kls = Vec::new();
    for i in 0..4 {
        fill(&mut buf, &ppo, 10 + i, false, |_| 0.0);
        kls.push(ppo.update(&buf, &mut || {}).unwrap().kl_prior);
    }
    assert!(kls[3] < 0.8 * kls[0], "the KL to the prior falls: {kls:?}");
    // A checkpoint carries the prior, so a resumed run keeps pulling towards the same policy.
    let dir = std::env::temp_dir().join(format!("liftrl-ppo-prior-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("it.safetensors");
    ppo.save(&path).unwrap();
    let mut back = Ppo::resume(&cfg, &path).unwrap();
    fill(&mut buf, &ppo, 20, false, |_| 0.0);
    let (a, b) = (ppo.update(&buf, &mut || {}).unwrap().kl_prior, back.update(&buf, &mut || {}).unwrap().kl_prior);
    assert_eq!(a, b, "the resumed run has the same prior");
    std::fs::remove_dir_all(&dir).unwrap();
}
