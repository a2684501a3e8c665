//! Model-level tests: the whole model's gradient, the causal mask, training to fit a target,
//! checkpoints, flat weights, freezing, sharding, and the zero-allocation inference path.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

use rand::SeedableRng;

use super::checkpoint::{self, CheckpointErrorKind};
use super::gradcheck::{check_grad, project, randn};
use super::loss::{gaussian_entropy, gaussian_log_prob, gaussian_log_prob_backward, mse, ppo_clip_loss, value_loss};
use super::*;

// ---------------------------------------------------------------------------------------------
// Counting allocator: counts allocations made by threads that armed it.
// ---------------------------------------------------------------------------------------------

struct CountingAlloc;

thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
}
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

fn armed() -> bool {
    ARMED.try_with(|a| a.get()).unwrap_or(false)
}

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if armed() {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if armed() {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

/// Allocations made by `f` on this thread (and on threads armed by the caller's pool).
fn count_allocations(f: impl FnOnce()) -> usize {
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    ARMED.with(|a| a.set(true));
    f();
    ARMED.with(|a| a.set(false));
    ALLOCATIONS.load(Ordering::SeqCst) - before
}

// ---------------------------------------------------------------------------------------------
// Fixtures
// ---------------------------------------------------------------------------------------------

/// A tiny model: d 8, 2 heads, ff 16, 2+2 layers, k = 2.
fn tiny(k: usize) -> ModelConfig {
    ModelConfig {
        preset: "tiny".into(),
        d_model: 8,
        n_heads: 2,
        d_ff: 16,
        head_hidden: 8,
        chunk_len: k,
        // Larger init than GPT-2's so every path carries signal at this width.
        init_std: 0.3,
        ..ModelConfig::default()
    }
}

/// Observations with a trained normaliser, so normalisation is exercised.
fn model_with_norm(cfg: ModelConfig, seed: u64, b: usize) -> (ActorCritic, Vec<f32>) {
    let mut m = ActorCritic::new(cfg, seed).unwrap();
    let warm: Vec<f32> = randn(64 * 36, 2.0, seed + 100).iter().map(|v| v + 0.5).collect();
    m.obs_norm_mut().update(&warm);
    let obs: Vec<f32> = randn(b * 36, 2.0, seed + 200).iter().map(|v| v + 0.5).collect();
    (m, obs)
}

fn heads_owned(h: &Heads<'_>) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
    (h.mu.to_vec(), h.log_std.to_vec(), h.value.to_vec(), h.q.to_vec())
}

// ---------------------------------------------------------------------------------------------
// Gradients
// ---------------------------------------------------------------------------------------------

/// dL/dθ of the whole model (every tensor, all four heads) equals central finite differences,
/// with L a random linear functional of the heads; with and without Q.
#[test]
fn whole_model_gradient_matches_finite_differences() {
    for with_q in [true, false] {
        let (b, k) = (3, 2);
        let (mut model, obs) = model_with_norm(tiny(k), 1, b);
        let actions = randn(b * k * 8, 1.0, 2);
        let w_mu = randn(b * k * 8, 1.0, 3);
        let w_ls = randn(b * k * 8, 1.0, 4);
        let w_v = randn(b, 1.0, 5);
        let w_q = if with_q { randn(b, 1.0, 6) } else { Vec::new() };
        let mut ws = TrainWorkspace::new(&model, b);
        let objective = |m: &ActorCritic, ws: &mut TrainWorkspace| {
            let h = m.forward_train(ws, &obs, &actions, with_q).unwrap();
            let q = if with_q { project(&w_q, h.q) } else { 0.0 };
            project(&w_mu, h.mu) + project(&w_ls, h.log_std) + project(&w_v, h.value) + q
        };
        objective(&model, &mut ws);
        let mut grads = vec![0.0; model.num_params()];
        let d = HeadGrads { mu: &w_mu, log_std: &w_ls, value: &w_v, q: &w_q };
        model.backward(&mut ws, &d, &mut grads).unwrap();
        let layout = model.layout().clone();
        for e in layout.entries() {
            if !with_q && e.group == ParamGroup::Q {
                assert!(grads[e.range()].iter().all(|&g| g == 0.0), "{} has a gradient without Q", e.name);
                continue;
            }
            let mut x = model.params()[e.range()].to_vec();
            let name = format!("{} (with_q = {with_q})", e.name);
            check_grad(&name, &mut x, &grads[e.range()], 1e-2, |x| {
                model.params_mut()[e.range()].copy_from_slice(x);
                objective(&model, &mut ws)
            });
            model.params_mut()[e.range()].copy_from_slice(&x);
        }
    }
}

/// A scoped backward (parameter-efficient fine-tuning) gives exactly the full backward's
/// gradient on the tensors it trains and leaves every other one untouched.
#[test]
fn scoped_backward_is_the_full_gradient_on_its_tensors() {
    use crate::config::Trainable;
    let (b, k) = (3, 2);
    let (model, obs) = model_with_norm(tiny(k), 11, b);
    let actions = randn(b * k * 8, 1.0, 12);
    let (w_mu, w_ls, w_v, w_q) = (randn(b * k * 8, 1.0, 13), randn(b * k * 8, 1.0, 14), randn(b, 1.0, 15), randn(b, 1.0, 16));
    let d = HeadGrads { mu: &w_mu, log_std: &w_ls, value: &w_v, q: &w_q };
    let mut ws = TrainWorkspace::new(&model, b);
    model.forward_train(&mut ws, &obs, &actions, true).unwrap();
    let mut full = vec![0.0; model.num_params()];
    model.backward(&mut ws, &d, &mut full).unwrap();
    let layers = model.config().dec_layers;
    for t in [Trainable::LastBlock, Trainable::Heads] {
        let scope = BackwardScope::of(t, layers);
        let mut g = vec![0.0; model.num_params()];
        model.backward_scoped(&mut ws, &d, &mut g, scope).unwrap();
        let mut trained = 0;
        for e in model.layout().entries() {
            if scope.trains(&e.name) {
                trained += 1;
                assert_eq!(&g[e.range()], &full[e.range()], "{t:?}: {}", e.name);
                assert!(full[e.range()].iter().any(|&v| v != 0.0), "{t:?}: {} has a gradient", e.name);
            } else {
                assert!(g[e.range()].iter().all(|&v| v == 0.0), "{t:?}: {} is outside the scope", e.name);
            }
        }
        let want = |n: &str| {
            n.starts_with("head.")
                || n.starts_with("dec.ln_f.")
                || (t == Trainable::LastBlock && n.starts_with(&format!("dec.{}.", layers - 1)))
        };
        assert_eq!(trained, model.layout().entries().iter().filter(|e| want(&e.name)).count(), "{t:?}");
    }
    assert!(model.layout().entries().iter().all(|e| BackwardScope::FULL.trains(&e.name)));
}

/// The backward accumulates and skips heads whose gradient slice is empty.
#[test]
fn backward_accumulates_and_skips_absent_heads() {
    let (b, k) = (2, 2);
    let (model, obs) = model_with_norm(tiny(k), 7, b);
    let actions = randn(b * k * 8, 1.0, 8);
    let mut ws = TrainWorkspace::new(&model, b);
    let dv = randn(b, 1.0, 9);
    model.forward_train(&mut ws, &obs, &actions, false).unwrap();
    let mut g1 = vec![0.0; model.num_params()];
    model.backward(&mut ws, &HeadGrads { value: &dv, ..Default::default() }, &mut g1).unwrap();
    // Only the encoder, its embeddings and the V head see a value-only loss.
    for e in model.layout().entries() {
        let touched = g1[e.range()].iter().any(|&g| g != 0.0);
        let expect = e.name.starts_with("enc.") || e.name.starts_with("head.v.");
        assert_eq!(touched, expect, "{}", e.name);
    }
    let mut g2 = g1.clone();
    model.backward(&mut ws, &HeadGrads { value: &dv, ..Default::default() }, &mut g2).unwrap();
    for (a, b) in g1.iter().zip(&g2) {
        assert!((2.0 * a - b).abs() <= 1e-6 * a.abs().max(1.0));
    }
    let err = model.backward(&mut ws, &HeadGrads { q: &dv, ..Default::default() }, &mut g2).unwrap_err();
    assert_eq!(err, NnError::NoQ);
}

// ---------------------------------------------------------------------------------------------
// Causality and consistency of the passes
// ---------------------------------------------------------------------------------------------

/// Changing a₃ leaves the distributions of a₁, a₂, a₃ (decoder outputs 0..2) and V bit-identical
/// and changes those of a₄ and Q.
#[test]
fn causal_mask_hides_future_actions() {
    let (b, k) = (4, 4);
    let (model, obs) = model_with_norm(ModelConfig::preset("small", k).unwrap(), 11, b);
    let actions = randn(b * k * 8, 1.0, 12);
    let mut ws = TrainWorkspace::new(&model, b);
    let (mu1, ls1, v1, q1) = heads_owned(&model.forward_train(&mut ws, &obs, &actions, true).unwrap());
    let mut changed = actions.clone();
    for s in 0..b {
        for j in 0..8 {
            changed[(s * k + 2) * 8 + j] += 0.7; // a₃ of every sample
        }
    }
    let (mu2, ls2, v2, q2) = heads_owned(&model.forward_train(&mut ws, &obs, &changed, true).unwrap());
    for s in 0..b {
        for i in 0..k {
            let r = (s * k + i) * 8..(s * k + i + 1) * 8;
            let same = mu1[r.clone()] == mu2[r.clone()] && ls1[r.clone()] == ls2[r.clone()];
            assert_eq!(same, i < 3, "sample {s}: distribution of a{} {}", i + 1, if same { "unchanged" } else { "changed" });
        }
        assert_ne!(q1[s], q2[s], "Q must see a₃");
    }
    assert_eq!(v1, v2);
}

/// The KV-cached sampler agrees with the teacher-forced pass on its own actions: log π, V,
/// and (in mean mode) the actions are μ. Log π must agree to float precision at σ ≈ 1 and at a
/// pretrained policy's sharp σ ≈ 0.05 (log σ at −3, where ArCHer leaves it), or PPO's ratio
/// measures rounding instead of the policy's change: an error δ in μ moves log π by ε·δ/σ per
/// dimension, 20× more at σ = 0.05 than at 1.
#[test]
fn sampling_agrees_with_teacher_forcing() {
    for k in [1, 4, 8] {
        for (log_std_min, init_log_std) in [(-3.0f32, 0.0f32), (-3.5, -3.0)] {
            let b = 64;
            let cfg = ModelConfig { log_std_min, init_log_std, ..ModelConfig::preset("small", k).unwrap() };
            let (model, obs) = model_with_norm(cfg, 13, b);
            let mut iws = InferWorkspace::new(&model, b);
            let mut tws = TrainWorkspace::new(&model, b);
            let (mut act, mut logp, mut v) = (vec![0.0; b * k * 8], vec![0.0; b], vec![0.0; b]);
            let mut rng = rand_pcg::Pcg64::seed_from_u64(14);
            model.act(&mut iws, &obs, ActMode::Sample(&mut rng), &mut act, &mut logp, &mut v).unwrap();
            let h = model.forward_train(&mut tws, &obs, &act, false).unwrap();
            let mut lp = vec![0.0; b];
            gaussian_log_prob(h.mu, h.log_std, &act, &mut lp);
            let sigma = h.log_std[0].exp();
            let max_diff = lp.iter().zip(&logp).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            let scale = logp.iter().map(|l| l.abs()).fold(1.0f32, f32::max);
            eprintln!("k={k}, σ = {sigma:.3}: max |log π_learner − log π_actor| = {max_diff:.2e} (|log π| up to {scale:.1})");
            // f32 rounding of a sum of k·8 terms of this size, with room for the matmul order.
            assert!(max_diff < 2e-5 * scale, "k={k}, σ = {sigma}: log π differs by {max_diff} (|log π| ≤ {scale})");
            for (hv, av) in h.value.iter().zip(&v) {
                assert!((hv - av).abs() < 1e-5);
            }
            model.act(&mut iws, &obs, ActMode::Mean, &mut act, &mut logp, &mut v).unwrap();
            let h = model.forward_train(&mut tws, &obs, &act, false).unwrap();
            for (a, m) in act.iter().zip(h.mu) {
                assert!((a - m).abs() < 1e-5, "k={k}: mean action {a} vs μ {m}");
            }
            let mut v_only = vec![0.0; b];
            model.value(&mut iws, &obs, &mut v_only).unwrap();
            assert_eq!(v_only, v);
        }
    }
}

/// `scale_std(f)` multiplies σ by f for every input and changes nothing else: same μ, V and Q
/// under teacher forcing, log σ shifted by ln f; the floor moves with it; bad factors are
/// refused.
#[test]
fn scale_std_scales_sigma_exactly() {
    let (b, k) = (32, 4);
    let (model, obs) = model_with_norm(ModelConfig::preset("small", k).unwrap(), 21, b);
    let act: Vec<f32> = (0..b * k * 8).map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0).collect();
    let mut scaled = model.clone();
    scaled.scale_std(0.25).unwrap();
    assert_ne!(scaled.fingerprint(), model.fingerprint(), "the bounds are part of the architecture");
    assert!((scaled.config().log_std_min - (model.config().log_std_min + 0.25f32.ln())).abs() < 1e-6);
    let mut tws = TrainWorkspace::new(&model, b);
    let h = model.forward_train(&mut tws, &obs, &act, true).unwrap();
    let (mu, ls, v, q) = (h.mu.to_vec(), h.log_std.to_vec(), h.value.to_vec(), h.q.to_vec());
    let mut tws = TrainWorkspace::new(&scaled, b);
    let h = scaled.forward_train(&mut tws, &obs, &act, true).unwrap();
    assert_eq!((h.mu, h.value, h.q), (&mu[..], &v[..], &q[..]));
    for (a, s) in ls.iter().zip(h.log_std) {
        assert!((s - a - 0.25f32.ln()).abs() < 1e-5, "log σ {a} became {s}, expected + ln 0.25");
        assert!(*s >= scaled.config().log_std_min);
    }
    for f in [0.0, -1.0, f32::NAN, f32::INFINITY] {
        assert!(model.clone().scale_std(f).is_err(), "scale_std({f}) must be refused");
    }
}

/// A batch larger than one micro-shard, on 1 and 3 threads, gives the same numbers (up to
/// matmul rounding) as smaller batches: outputs per sample, gradients as sums over samples,
/// and, for sampling, the same noise.
#[test]
fn micro_shards_and_threads_agree_with_small_batches() {
    let (b, k) = (300, 4);
    let (model, obs) = model_with_norm(ModelConfig::preset("small", k).unwrap(), 15, b);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
    let close = |a: &[f32], b: &[f32], what: &str| {
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= 1e-4 * x.abs().max(1.0), "{what}[{i}]: {x} vs {y}");
        }
    };
    let act = |threads: usize, obs: &[f32]| {
        let n = obs.len() / 36;
        let mut ws = InferWorkspace::with_threads(&model, n, threads);
        let (mut a, mut l, mut v) = (vec![0.0; n * k * 8], vec![0.0; n], vec![0.0; n]);
        pool.install(|| model.act(&mut ws, obs, ActMode::Mean, &mut a, &mut l, &mut v)).unwrap();
        (a, l, v)
    };
    let (a1, l1, v1) = act(1, &obs);
    let (a3, l3, v3) = act(3, &obs);
    close(&a1, &a3, "actions");
    close(&l1, &l3, "logp");
    close(&v1, &v3, "value");
    let (a_tail, _, v_tail) = act(1, &obs[290 * 36..]);
    close(&a1[290 * k * 8..], &a_tail, "actions of the last 10 alone");
    close(&v1[290..], &v_tail, "values of the last 10 alone");
    // Sampling draws the same noise whatever the split.
    let sample = |threads: usize| {
        let mut ws = InferWorkspace::with_threads(&model, b, threads);
        let (mut a, mut l, mut v) = (vec![0.0; b * k * 8], vec![0.0; b], vec![0.0; b]);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(16);
        pool.install(|| model.act(&mut ws, &obs, ActMode::Sample(&mut rng), &mut a, &mut l, &mut v)).unwrap();
        a
    };
    close(&sample(1), &sample(3), "sampled actions");

    let actions = randn(b * k * 8, 1.0, 17);
    let dmu = randn(b * k * 8, 1.0, 18);
    let dv = randn(b, 1.0, 19);
    let grad = |threads: usize, lo: usize, hi: usize| {
        let mut ws = TrainWorkspace::with_threads(&model, hi - lo, threads);
        let mut g = vec![0.0; model.num_params()];
        let d = HeadGrads { mu: &dmu[lo * k * 8..hi * k * 8], value: &dv[lo..hi], ..Default::default() };
        pool.install(|| {
            let h = model.forward_train(&mut ws, &obs[lo * 36..hi * 36], &actions[lo * k * 8..hi * k * 8], false).unwrap();
            let mu = h.mu.to_vec();
            model.backward(&mut ws, &d, &mut g).unwrap();
            (g, mu)
        })
    };
    let (g1, mu1) = grad(1, 0, b);
    let (g3, mu3) = grad(3, 0, b);
    close(&mu1, &mu3, "μ");
    close(&g1, &g3, "gradients, 1 vs 3 threads");
    let (mut halves, _) = grad(1, 0, 150);
    let (second, mu_second) = grad(1, 150, b);
    close(&mu1[150 * k * 8..], &mu_second, "μ of the second half alone");
    for (h, s) in halves.iter_mut().zip(&second) {
        *h += s;
    }
    close(&g1, &halves, "gradient = sum of the halves' gradients");
}

/// On several threads the backward's tasks go to whichever thread is free, yet the gradient is
/// bit-identical from call to call — also while another thread competes for the cores and the
/// tasks land elsewhere each time — because each group of micro-shards has its own slab and
/// the slabs are summed in group order.
#[test]
fn a_threaded_backward_is_bit_identical_whichever_thread_runs_what() {
    let (b, k) = (1000, 4);
    let (model, obs) = model_with_norm(ModelConfig::preset("small", k).unwrap(), 51, b);
    let actions = randn(b * k * 8, 1.0, 52);
    let dmu = randn(b * k * 8, 1.0, 53);
    let dv = randn(b, 1.0, 54);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let mut ws = TrainWorkspace::with_threads(&model, b, 2);
    let d = HeadGrads { mu: &dmu, value: &dv, ..Default::default() };
    let mut grad = || {
        let mut g = vec![0.0; model.num_params()];
        pool.install(|| {
            model.forward_train(&mut ws, &obs, &actions, false).unwrap();
            model.backward(&mut ws, &d, &mut g).unwrap();
        });
        g
    };
    let first = grad();
    assert!(first.iter().any(|&x| x != 0.0));
    let stop = std::sync::atomic::AtomicBool::new(false);
    let repeats: Vec<Vec<f32>> = std::thread::scope(|s| {
        // A busy thread: one pool thread at a time loses its core, so the stealing differs.
        s.spawn(|| {
            let mut x = 0u64;
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
            }
        });
        let repeats = (0..8).map(|_| grad()).collect();
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        repeats
    });
    for (r, g) in repeats.iter().enumerate() {
        let same = g.iter().zip(&first).all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(same, "repeat {r}: the gradient changed with the thread schedule");
    }
}

// ---------------------------------------------------------------------------------------------
// Training
// ---------------------------------------------------------------------------------------------

/// A small model trained with AdamW on BC (MSE of μ to target chunks) plus value regression
/// fits a synthetic target: both losses fall at least 10×.
#[test]
fn tiny_model_fits_a_synthetic_target() {
    let (b, k) = (32, 2);
    let cfg = ModelConfig { d_model: 32, d_ff: 64, head_hidden: 32, chunk_len: k, ..ModelConfig::default() };
    let (mut model, obs) = model_with_norm(cfg, 21, b);
    // Targets: smooth functions of the observation.
    let mut target = vec![0.0; b * k * 8];
    let mut v_target = vec![0.0; b];
    for s in 0..b {
        let o = &obs[s * 36..(s + 1) * 36];
        for i in 0..k {
            for j in 0..8 {
                target[(s * k + i) * 8 + j] = (0.5 * o[j + 9 * (i % 2)] - 0.3 * o[28 + j]).tanh();
            }
        }
        v_target[s] = o[18] - 0.5 * o[19] + 0.25 * o[20];
    }
    let mut opt = AdamW::new(model.layout(), AdamWConfig { lr: 3e-3, max_grad_norm: Some(1.0), ..Default::default() });
    let mut ws = TrainWorkspace::new(&model, b);
    let mut d = HeadGradBuf::new(model.config(), b);
    let mut grads = vec![0.0; model.num_params()];
    let (mut first, mut last) = ((0.0, 0.0), (0.0, 0.0));
    for step in 0..400 {
        d.zero();
        grads.fill(0.0);
        let h = model.forward_train(&mut ws, &obs, &target, false).unwrap();
        let bc = mse(h.mu, &target, 1.0, &mut d.mu);
        let vl = mse(h.value, &v_target, 1.0, &mut d.value);
        model.backward(&mut ws, &d.without_q(), &mut grads).unwrap();
        let (p, g) = (model.params_mut(), &mut grads);
        opt.step(p, g).unwrap();
        if step == 0 {
            first = (bc, vl);
        }
        last = (bc, vl);
    }
    eprintln!("400 AdamW steps: BC loss {} → {}, value loss {} → {}", first.0, last.0, first.1, last.1);
    assert!(last.0 * 10.0 <= first.0, "BC loss {} → {}", first.0, last.0);
    assert!(last.1 * 10.0 <= first.1, "value loss {} → {}", first.1, last.1);
}

/// With everything but the V head frozen, PPO-style steps change V and leave the actor's
/// outputs (μ, log σ, sampled and mean actions) bit-identical.
#[test]
fn freeze_keeps_the_actor_bit_identical() {
    let (b, k) = (16, 4);
    let (mut model, obs) = model_with_norm(ModelConfig::preset("small", k).unwrap(), 23, b);
    let mut iws = InferWorkspace::new(&model, b);
    let mut tws = TrainWorkspace::new(&model, b);
    let (mut act, mut logp_old, mut v0) = (vec![0.0; b * k * 8], vec![0.0; b], vec![0.0; b]);
    let snapshot = |m: &ActorCritic, iws: &mut InferWorkspace, tws: &mut TrainWorkspace, act: &[f32]| {
        let (mut a, mut l, mut v) = (vec![0.0; b * k * 8], vec![0.0; b], vec![0.0; b]);
        m.act(iws, &obs, ActMode::Sample(&mut rand_pcg::Pcg64::seed_from_u64(5)), &mut a, &mut l, &mut v).unwrap();
        let h = m.forward_train(tws, &obs, act, false).unwrap();
        (a, l, h.mu.to_vec(), h.log_std.to_vec(), v)
    };
    let mut rng = rand_pcg::Pcg64::seed_from_u64(24);
    model.act(&mut iws, &obs, ActMode::Sample(&mut rng), &mut act, &mut logp_old, &mut v0).unwrap();
    let before = snapshot(&model, &mut iws, &mut tws, &act);
    let mut opt = AdamW::new(model.layout(), AdamWConfig { lr: 1e-2, weight_decay: 0.1, ..Default::default() });
    opt.freeze_all_except(&[ParamGroup::Value]);
    let adv = randn(b, 1.0, 25);
    let returns = randn(b, 1.0, 26);
    let mut d = HeadGradBuf::new(model.config(), b);
    let (mut logp, mut d_logp) = (vec![0.0; b], vec![0.0; b]);
    let mut grads = vec![0.0; model.num_params()];
    for _ in 0..10 {
        d.zero();
        d_logp.fill(0.0);
        grads.fill(0.0);
        let h = model.forward_train(&mut tws, &obs, &act, false).unwrap();
        gaussian_log_prob(h.mu, h.log_std, &act, &mut logp);
        ppo_clip_loss(&logp, &logp_old, &adv, 0.2, 1.0, b, &mut d_logp);
        gaussian_log_prob_backward(h.mu, h.log_std, &act, &d_logp, &mut d.mu, &mut d.log_std);
        gaussian_entropy(h.log_std, b, -0.006, &mut d.log_std);
        value_loss(h.value, &returns, None, 1.0, b, &mut d.value);
        model.backward(&mut tws, &d.without_q(), &mut grads).unwrap();
        opt.step(model.params_mut(), &mut grads).unwrap();
    }
    let after = snapshot(&model, &mut iws, &mut tws, &act);
    assert_eq!(before.0, after.0, "sampled actions");
    assert_eq!(before.1, after.1, "log π");
    assert_eq!(before.2, after.2, "μ");
    assert_eq!(before.3, after.3, "log σ");
    assert_ne!(before.4, after.4, "V must have learned");
}

/// Re-initialising one group touches only that group.
#[test]
fn reinit_touches_one_group() {
    let mut m = ActorCritic::new(ModelConfig::default(), 1).unwrap();
    let before = m.params().to_vec();
    m.reinit(ParamGroup::Value, 2);
    for e in m.layout().entries() {
        let changed = m.params()[e.range()] != before[e.range()];
        let is_weight = e.name.ends_with("weight");
        assert_eq!(changed, e.group == ParamGroup::Value && is_weight, "{}", e.name);
    }
}

// ---------------------------------------------------------------------------------------------
// Checkpoints and flat weights
// ---------------------------------------------------------------------------------------------

fn temp_dir(tag: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("liftrl-nn-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A model with a trained normaliser and a few optimiser steps, plus its training state.
fn trained_fixture() -> (ActorCritic, TrainState, Vec<f32>) {
    let b = 8;
    let (mut model, obs) = model_with_norm(ModelConfig::preset("small", 4).unwrap(), 31, b);
    let mut opt = AdamW::new(model.layout(), AdamWConfig::default());
    opt.set_lr(ParamGroup::Value, 2e-3);
    opt.freeze_all_except(&[ParamGroup::Value, ParamGroup::Q]);
    let mut ws = TrainWorkspace::new(&model, b);
    let actions = randn(b * 32, 1.0, 32);
    let dq = randn(b, 1.0, 33);
    for _ in 0..3 {
        let mut g = vec![0.0; model.num_params()];
        model.forward_train(&mut ws, &obs, &actions, true).unwrap();
        model.backward(&mut ws, &HeadGrads { value: &dq, q: &dq, ..Default::default() }, &mut g).unwrap();
        opt.step(model.params_mut(), &mut g).unwrap();
    }
    let train = TrainState {
        optimizer: Some(opt),
        counters: [("iteration".to_string(), 3u64), ("env_steps".to_string(), 123_456_789_012)].into(),
        rng: Some(rand_pcg::Pcg64::seed_from_u64(34)),
        extra: [("target_params".to_string(), model.params().to_vec())].into(),
        provenance: Some(r#"{"git_commit":"abc","git_dirty":false}"#.to_string()),
    };
    (model, train, obs)
}

/// Everything a model computes for `obs`: sampled actions, log π, V, μ and Q of those actions.
#[derive(Debug, PartialEq)]
struct Outputs {
    actions: Vec<f32>,
    logp: Vec<f32>,
    value: Vec<f32>,
    mu: Vec<f32>,
    q: Vec<f32>,
}

fn outputs(m: &ActorCritic, obs: &[f32]) -> Outputs {
    let b = obs.len() / 36;
    let k = m.config().chunk_len;
    let mut iws = InferWorkspace::new(m, b);
    let (mut a, mut l, mut v) = (vec![0.0; b * k * 8], vec![0.0; b], vec![0.0; b]);
    m.act(&mut iws, obs, ActMode::Sample(&mut rand_pcg::Pcg64::seed_from_u64(9)), &mut a, &mut l, &mut v).unwrap();
    let mut tws = TrainWorkspace::new(m, b);
    let h = m.forward_train(&mut tws, obs, &a, true).unwrap();
    Outputs { actions: a, logp: l, value: v, mu: h.mu.to_vec(), q: h.q.to_vec() }
}

/// save → load gives bit-identical outputs and the same training state.
#[test]
fn save_load_round_trip_is_bit_identical() {
    let (model, train, obs) = trained_fixture();
    let path = temp_dir("roundtrip").join("ck.safetensors");
    checkpoint::save(&path, &model, Some(&train)).unwrap();
    let ck = checkpoint::load(&path, Some(model.config())).unwrap();
    assert_eq!(ck.model.params(), model.params());
    assert_eq!(ck.model.obs_norm(), model.obs_norm());
    assert_eq!(outputs(&ck.model, &obs), outputs(&model, &obs));
    let t = ck.train.unwrap();
    assert_eq!(t.optimizer, train.optimizer);
    assert_eq!(t.counters, train.counters);
    assert_eq!(t.rng, train.rng);
    assert_eq!(t.extra, train.extra);
    assert_eq!(t.provenance, train.provenance);
    // Without training state too, and from memory.
    let bytes = checkpoint::encode(&model, None).unwrap();
    let ck = checkpoint::decode(&bytes, None).unwrap();
    assert!(ck.train.is_none());
    assert_eq!(outputs(&ck.model, &obs), outputs(&model, &obs));
    // No temp file left behind.
    let left: Vec<_> = std::fs::read_dir(path.parent().unwrap()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(left.len(), 1, "{left:?}");
}

/// Rewrites a checkpoint's tensors and metadata (for crafting bad files).
fn rewrite(
    bytes: &[u8],
    edit: impl FnOnce(&mut Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)>, &mut std::collections::HashMap<String, String>),
) -> Vec<u8> {
    let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes).unwrap();
    let mut meta = header.metadata().clone().unwrap();
    let mut tensors: Vec<_> = st.tensors().into_iter().map(|(n, t)| (n, t.dtype(), t.shape().to_vec(), t.data().to_vec())).collect();
    edit(&mut tensors, &mut meta);
    let views: Vec<_> =
        tensors.iter().map(|(n, d, s, b)| (n.clone(), safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap())).collect();
    safetensors::serialize(views, Some(meta)).unwrap()
}

/// Truncated files, wrong shapes, wrong configs (and other damage) are refused with a message
/// naming the problem; a refused swap leaves the running model untouched.
#[test]
fn bad_checkpoints_are_refused_clearly() {
    let (model, train, _) = trained_fixture();
    let bytes = checkpoint::encode(&model, Some(&train)).unwrap();
    let dir = temp_dir("refuse");

    // Truncated file.
    let path = dir.join("truncated.safetensors");
    std::fs::write(&path, &bytes[..bytes.len() - 1000]).unwrap();
    let e = checkpoint::load(&path, None).unwrap_err();
    assert!(matches!(e.kind, CheckpointErrorKind::Corrupt { .. }), "{e}");
    let msg = e.to_string();
    assert!(msg.contains("truncated.safetensors") && msg.contains("truncated or corrupt"), "{msg}");
    let e = checkpoint::decode(&bytes[..5], None).unwrap_err();
    assert!(matches!(e.kind, CheckpointErrorKind::Corrupt { .. }), "{e}");

    // Wrong shape: qkv weight of a d_model = 32 model.
    let bad = rewrite(&bytes, |t, _| {
        let e = t.iter_mut().find(|e| e.0 == "enc.0.attn.qkv.weight").unwrap();
        e.2 = vec![96, 32];
        e.3.truncate(96 * 32 * 4);
    });
    let e = checkpoint::decode(&bad, None).unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains("enc.0.attn.qkv.weight") && msg.contains("[96, 32]") && msg.contains("[192, 64]"), "{msg}");

    // Wrong config: k = 4 in the file, the running model has k = 8.
    let k8 = ModelConfig::preset("small", 8).unwrap();
    let e = checkpoint::decode(&bytes, Some(&k8)).unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains("chunk_len") && msg.contains("is 4 in the file but 8"), "{msg}");
    let mut running = ActorCritic::new(k8, 3).unwrap();
    let snapshot = running.params().to_vec();
    assert!(running.load_checkpoint_bytes(&bytes).is_err());
    assert_eq!(running.params(), &snapshot[..], "a refused swap must not touch the model");

    // Unknown config key, wrong format version, missing and unexpected tensors, wrong dtype,
    // NaN.
    let bad = rewrite(&bytes, |_, m| {
        let c = m["liftrl.model_config"].replace("\"d_model\"", "\"d_modle\"");
        m.insert("liftrl.model_config".into(), c);
    });
    assert!(checkpoint::decode(&bad, None).unwrap_err().to_string().contains("d_modle"));
    let bad = rewrite(&bytes, |_, m| {
        m.insert("liftrl.format_version".into(), "99".into());
    });
    assert!(matches!(checkpoint::decode(&bad, None).unwrap_err().kind, CheckpointErrorKind::FormatVersion { .. }));
    let bad = rewrite(&bytes, |t, _| t.retain(|e| e.0 != "head.q.fc2.bias"));
    assert!(checkpoint::decode(&bad, None).unwrap_err().to_string().contains("`head.q.fc2.bias` is missing"));
    let bad = rewrite(&bytes, |t, _| t.push(("enc.9.ln1.weight".into(), safetensors::Dtype::F32, vec![1], vec![0; 4])));
    assert!(checkpoint::decode(&bad, None).unwrap_err().to_string().contains("unexpected tensor `enc.9.ln1.weight`"));
    let bad = rewrite(&bytes, |t, _| {
        let e = t.iter_mut().find(|e| e.0 == "dec.start").unwrap();
        e.1 = safetensors::Dtype::I32;
    });
    assert!(matches!(checkpoint::decode(&bad, None).unwrap_err().kind, CheckpointErrorKind::Dtype { .. }));
    let bad = rewrite(&bytes, |t, _| {
        let e = t.iter_mut().find(|e| e.0 == "dec.start").unwrap();
        e.3[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
    });
    let e = checkpoint::decode(&bad, None).unwrap_err();
    assert!(e.to_string().contains("`dec.start` has a non-finite value at element 1"), "{e}");
}

/// Flat weights round-trip bit-identically; a wrong fingerprint, length or a NaN is refused and
/// leaves the model untouched.
#[test]
fn flat_weights_hot_swap() {
    let (source, _, obs) = trained_fixture();
    let mut flat = vec![0.0; source.flat_len()];
    source.write_flat(&mut flat).unwrap();
    let mut actor = ActorCritic::new(source.config().clone(), 99).unwrap();
    let before = actor.params().to_vec();
    let e = actor.load_flat(source.fingerprint() ^ 1, &flat).unwrap_err();
    assert!(matches!(e, WeightsError::Fingerprint { .. }), "{e}");
    assert!(matches!(actor.load_flat(source.fingerprint(), &flat[1..]).unwrap_err(), WeightsError::Length { .. }));
    let mut poisoned = flat.clone();
    let off = actor.layout().get("dec.0.ff.fc2.bias").unwrap().offset;
    poisoned[off + 3] = f32::INFINITY;
    let e = actor.load_flat(source.fingerprint(), &poisoned).unwrap_err();
    assert!(e.to_string().contains("`dec.0.ff.fc2.bias` at element 3"), "{e}");
    assert_eq!(actor.params(), &before[..]);
    let allocs = count_allocations(|| actor.load_flat(source.fingerprint(), &flat).unwrap());
    assert_eq!(allocs, 0, "load_flat allocates");
    assert_eq!(outputs(&actor, &obs), outputs(&source, &obs));
}

// ---------------------------------------------------------------------------------------------
// Allocation-free passes
// ---------------------------------------------------------------------------------------------

/// After one warm-up call at the largest batch, inference (sample, mean, V-only; 1 and 2
/// threads) and a whole PPO training step (1 thread) allocate nothing.
#[test]
fn no_allocation_after_warm_up() {
    let (b, k) = (64, 4);
    let (model, obs) = model_with_norm(ModelConfig::preset("small", k).unwrap(), 41, b);
    let (mut a, mut l, mut v) = (vec![0.0; b * k * 8], vec![0.0; b], vec![0.0; b]);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(42);
    // 1 thread.
    let mut ws = InferWorkspace::new(&model, b);
    model.act(&mut ws, &obs, ActMode::Sample(&mut rng), &mut a, &mut l, &mut v).unwrap();
    let n = count_allocations(|| {
        for _ in 0..3 {
            model.act(&mut ws, &obs, ActMode::Sample(&mut rng), &mut a, &mut l, &mut v).unwrap();
            model.act(&mut ws, &obs[..10 * 36], ActMode::Mean, &mut a[..10 * k * 8], &mut l[..10], &mut v[..10]).unwrap();
            model.value(&mut ws, &obs, &mut v).unwrap();
        }
    });
    assert_eq!(n, 0, "1-thread inference allocated {n} times");
    // 2 threads, on a pool whose workers count their allocations too.
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).start_handler(|_| ARMED.with(|a| a.set(true))).build().unwrap();
    let mut ws2 = InferWorkspace::with_threads(&model, b, 2);
    pool.install(|| model.act(&mut ws2, &obs, ActMode::Sample(&mut rng), &mut a, &mut l, &mut v)).unwrap();
    // faer's matmul allocates a thread-local packing buffer on a thread's first product; which
    // worker runs which shard is up to rayon, so warm every worker explicitly.
    pool.broadcast(|_| {
        let mut ws = InferWorkspace::new(&model, 1);
        let (mut a, mut l, mut v) = (vec![0.0; k * 8], [0.0], [0.0]);
        model.act(&mut ws, &obs[..36], ActMode::Mean, &mut a, &mut l, &mut v).unwrap();
    });
    let n = count_allocations(|| {
        pool.install(|| {
            for _ in 0..3 {
                model.act(&mut ws2, &obs, ActMode::Sample(&mut rng), &mut a, &mut l, &mut v).unwrap();
            }
        })
    });
    assert_eq!(n, 0, "2-thread inference allocated {n} times");
    // Disarm the workers before the pool goes: they exit after `drop` returns, and what an
    // exiting thread allocates (crossbeam's epoch bag, for one) would land in the next count
    // when the machine is busy.
    pool.broadcast(|_| ARMED.with(|a| a.set(false)));
    drop(pool);

    // A PPO step: forward, losses, backward, AdamW.
    let mut model = model;
    let mut tws = TrainWorkspace::new(&model, b);
    let mut opt = AdamW::new(model.layout(), AdamWConfig::default());
    let mut d = HeadGradBuf::new(model.config(), b);
    let (mut logp, mut d_logp) = (vec![0.0; b], vec![0.0; b]);
    let adv = randn(b, 1.0, 43);
    let mut grads = vec![0.0; model.num_params()];
    let mut step = |model: &mut ActorCritic| {
        d.zero();
        d_logp.fill(0.0);
        grads.fill(0.0);
        let h = model.forward_train(&mut tws, &obs, &a, false).unwrap();
        gaussian_log_prob(h.mu, h.log_std, &a, &mut logp);
        ppo_clip_loss(&logp, &l, &adv, 0.2, 1.0, b, &mut d_logp);
        gaussian_log_prob_backward(h.mu, h.log_std, &a, &d_logp, &mut d.mu, &mut d.log_std);
        gaussian_entropy(h.log_std, b, -0.006, &mut d.log_std);
        value_loss(h.value, &adv, Some((&v, 0.2)), 1.0, b, &mut d.value);
        model.backward(&mut tws, &d.without_q(), &mut grads).unwrap();
        opt.step(model.params_mut(), &mut grads).unwrap();
    };
    step(&mut model);
    let n = count_allocations(|| step(&mut model));
    assert_eq!(n, 0, "a training step allocated {n} times");
}

/// Writes a checkpoint and the model's outputs on fixed inputs for the independent numpy
/// re-implementation `reference_numpy.py` (see the top-level README, "Checkpoints"):
/// `LIFTRL_REF_DIR=/tmp/ref cargo test --release -p liftrl-shared -- --ignored dump_reference`.
#[test]
#[ignore = "writes files for the numpy cross-check"]
fn dump_reference() {
    let dir = std::path::PathBuf::from(std::env::var("LIFTRL_REF_DIR").unwrap_or_else(|_| "/tmp/liftrl-ref".into()));
    std::fs::create_dir_all(&dir).unwrap();
    let (b, k) = (5, 4);
    let (model, obs) = model_with_norm(ModelConfig::preset("small", k).unwrap(), 77, b);
    checkpoint::save(&dir.join("model.safetensors"), &model, None).unwrap();
    let actions = randn(b * k * 8, 1.0, 78);
    let mut ws = TrainWorkspace::new(&model, b);
    let h = model.forward_train(&mut ws, &obs, &actions, true).unwrap();
    let mut lp = vec![0.0; b];
    gaussian_log_prob(h.mu, h.log_std, &actions, &mut lp);
    let mut iws = InferWorkspace::new(&model, b);
    let (mut a, mut l, mut v) = (vec![0.0; b * k * 8], vec![0.0; b], vec![0.0; b]);
    model.act(&mut iws, &obs, ActMode::Mean, &mut a, &mut l, &mut v).unwrap();
    let j = serde_json::json!({
        "obs": obs, "actions": actions, "mu": h.mu, "log_std": h.log_std, "value": h.value,
        "q": h.q, "logp": lp, "mean_actions": a,
    });
    std::fs::write(dir.join("outputs.json"), j.to_string()).unwrap();
}

/// `forward_heads` (the micro-shards in the per-thread buffer sets, nothing kept) gives
/// `forward_train`'s heads bit for bit, with and without Q, on one thread and on two, for
/// batches of one to several micro-shards with a ragged last one; a backward after it is
/// refused, and a `forward_train` after it is backward-ready again.
#[test]
fn forward_heads_is_forward_train_bit_for_bit() {
    let k = 4;
    let (model, obs_all) = model_with_norm(ModelConfig::preset("small", k).unwrap(), 51, 300);
    let act_all = randn(300 * k * 8, 0.8, 52);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        for b in [16, 100, 300] {
            for with_q in [false, true] {
                let (obs, act) = (&obs_all[..b * crate::layout::OBS_DIM], &act_all[..b * k * 8]);
                pool.install(|| {
                    let mut ws = TrainWorkspace::with_threads(&model, b, threads);
                    let want = heads_owned(&model.forward_train(&mut ws, obs, act, with_q).unwrap());
                    let mut ws = TrainWorkspace::with_threads(&model, b, threads);
                    let got = heads_owned(&model.forward_heads(&mut ws, obs, act, with_q).unwrap());
                    let what = format!("{threads} thread(s), batch {b}, Q {with_q}");
                    assert_eq!(
                        (bits(&got.0), bits(&got.1), bits(&got.2), bits(&got.3)),
                        (bits(&want.0), bits(&want.1), bits(&want.2), bits(&want.3)),
                        "{what}"
                    );
                    assert_eq!(got.3.len(), if with_q { b } else { 0 }, "{what}: Q");
                    let d = HeadGradBuf::new(model.config(), b);
                    let mut g = vec![0.0; model.num_params()];
                    assert_eq!(model.backward(&mut ws, &d.without_q(), &mut g).unwrap_err(), NnError::NoForward, "{what}");
                    model.forward_train(&mut ws, obs, act, with_q).unwrap();
                    model.backward(&mut ws, &d.without_q(), &mut g).unwrap();
                });
            }
        }
    }
}

/// The fused step (`train_step`: forward, loss and backward one micro-shard at a time) gives
/// the two-pass step's heads and gradients bit for bit, with PPO's loss given the minibatch's
/// size: on one thread and on two (gradient groups), for batches of one to several
/// micro-shards with a ragged last one, with the backward's scope cut short or not.
#[test]
fn the_fused_step_is_the_two_pass_step_bit_for_bit() {
    let k = 4;
    let (model, obs_all) = model_with_norm(ModelConfig::preset("small", k).unwrap(), 31, 400);
    let ka = k * 8;
    let act_all = randn(400 * ka, 0.8, 32);
    let (old_all, adv_all, ret_all) = (randn(400, 1.0, 33), randn(400, 1.0, 34), randn(400, 1.0, 35));
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let mut cases = 0;
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        for b in [16, 100, 384, 400] {
            for scope in [BackwardScope::FULL, BackwardScope { dec_from: 1, encoder: false }] {
                let (obs, act) = (&obs_all[..b * crate::layout::OBS_DIM], &act_all[..b * ka]);
                let (old, adv, ret) = (&old_all[..b], &adv_all[..b], &ret_all[..b]);
                pool.install(|| {
                    // Two passes, as PPO's minibatch step did.
                    let mut ws = TrainWorkspace::with_threads(&model, b, threads);
                    let h = model.forward_train(&mut ws, obs, act, false).unwrap();
                    let (mu, log_std, value) = (h.mu.to_vec(), h.log_std.to_vec(), h.value.to_vec());
                    let mut d = HeadGradBuf::new(model.config(), b);
                    let (mut logp, mut d_logp) = (vec![0.0; b], vec![0.0; b]);
                    gaussian_log_prob(&mu, &log_std, act, &mut logp);
                    ppo_clip_loss(&logp, old, adv, 0.2, 1.0, b, &mut d_logp);
                    gaussian_log_prob_backward(&mu, &log_std, act, &d_logp, &mut d.mu, &mut d.log_std);
                    gaussian_entropy(&log_std, b, -0.006, &mut d.log_std);
                    value_loss(&value, ret, Some((old, 0.2)), 1.0, b, &mut d.value);
                    let mut want = vec![0.0; model.num_params()];
                    model.backward_scoped(&mut ws, &d.without_q(), &mut want, scope).unwrap();
                    // Fused.
                    let mut ws = TrainWorkspace::with_threads(&model, b, threads);
                    let mut got = vec![0.0; model.num_params()];
                    let loss = |s: ShardLoss<'_>| {
                        let r = s.rows.clone();
                        let (logp, d_logp) = s.scratch.split_at_mut(r.len());
                        let a = &act[r.start * ka..r.end * ka];
                        gaussian_log_prob(s.heads.mu, s.heads.log_std, a, logp);
                        d_logp.fill(0.0);
                        ppo_clip_loss(logp, &old[r.clone()], &adv[r.clone()], 0.2, 1.0, b, d_logp);
                        gaussian_log_prob_backward(s.heads.mu, s.heads.log_std, a, d_logp, s.d_mu, s.d_log_std);
                        gaussian_entropy(s.heads.log_std, b, -0.006, s.d_log_std);
                        value_loss(s.heads.value, &ret[r.clone()], Some((&old[r], 0.2)), 1.0, b, s.d_value);
                    };
                    let h = model.train_step(&mut ws, obs, act, &mut got, scope, &loss).unwrap();
                    let what = format!("{threads} thread(s), batch {b}, {scope:?}");
                    assert_eq!((bits(h.mu), bits(h.log_std), bits(h.value)), (bits(&mu), bits(&log_std), bits(&value)), "{what}: heads");
                    assert!(want.iter().any(|&g| g != 0.0), "{what}: no gradient");
                    // The fused step's activations were in the per-thread buffers: none kept.
                    let again = model.backward_scoped(&mut ws, &d.without_q(), &mut want.clone(), scope);
                    assert_eq!(again.unwrap_err(), NnError::NoForward, "{what}: a backward after the fused step");
                    assert!(
                        bits(&got) == bits(&want),
                        "{what}: {} gradients differ",
                        got.iter().zip(&want).filter(|(a, b)| a.to_bits() != b.to_bits()).count()
                    );
                });
                cases += 1;
            }
        }
    }
    assert_eq!(cases, 16);
}
