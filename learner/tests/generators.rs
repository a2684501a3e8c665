//! Both generators learn a known distribution: a 2-D mixture of two Gaussians with different
//! covariances. After training, their samples reproduce the mixture's mean and covariance, and
//! each mode's weight and mean.

use learner::augment::ddpm::{Ddpm, DdpmConfig, DdpmTrainer};
use learner::augment::norm::DataNorm;
use learner::augment::realnvp::{FlowConfig, FlowTrainer, RealNvp};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

/// Mode 0: mean (−2, 0), std (0.3, 0.5), independent. Mode 1: mean (2, 1), covariance
/// [[0.16, 0.06], [0.06, 0.09]] (Cholesky [[0.4, 0], [0.15, 0.2598]]). Weights 0.4 / 0.6.
fn mixture(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let mut out = Vec::with_capacity(2 * n);
    for _ in 0..n {
        let (a, b): (f32, f32) = (StandardNormal.sample(&mut rng), StandardNormal.sample(&mut rng));
        if rng.random::<f32>() < 0.4 {
            out.extend([-2.0 + 0.3 * a, 0.5 * b]);
        } else {
            out.extend([2.0 + 0.4 * a, 1.0 + 0.15 * a + 0.259_8 * b]);
        }
    }
    out
}

struct Moments {
    weight: f64,
    mean: [f64; 2],
    cov: [f64; 3], // xx, xy, yy
}

fn moments(rows: &[f32], pick: impl Fn(f32) -> bool) -> Moments {
    let sel: Vec<[f64; 2]> = rows.chunks_exact(2).filter(|r| pick(r[0])).map(|r| [r[0] as f64, r[1] as f64]).collect();
    let n = sel.len() as f64;
    let mean = [sel.iter().map(|r| r[0]).sum::<f64>() / n, sel.iter().map(|r| r[1]).sum::<f64>() / n];
    let c = |i: usize, j: usize| sel.iter().map(|r| (r[i] - mean[i]) * (r[j] - mean[j])).sum::<f64>() / n;
    Moments { weight: n / (rows.len() / 2) as f64, mean, cov: [c(0, 0), c(0, 1), c(1, 1)] }
}

fn check(what: &str, samples: &[f32]) {
    assert!(samples.iter().all(|v| v.is_finite()), "{what}: non-finite samples");
    let truth = mixture(40_000, 99);
    for (part, pick) in [("all", (|_| true) as fn(f32) -> bool), ("mode 0", |x| x < 0.0), ("mode 1", |x| x >= 0.0)] {
        let (got, want) = (moments(samples, pick), moments(&truth, pick));
        let ctx = format!(
            "{what} {part}: weight {:.3} vs {:.3}, mean {:?} vs {:?}, cov {:?} vs {:?}",
            got.weight, want.weight, got.mean, want.mean, got.cov, want.cov
        );
        assert!((got.weight - want.weight).abs() < 0.05, "{ctx}");
        for i in 0..2 {
            assert!((got.mean[i] - want.mean[i]).abs() < 0.12, "{ctx}");
        }
        for i in 0..3 {
            // Within 25 % of the true (co)variance, or 0.03 absolute for the small ones.
            assert!((got.cov[i] - want.cov[i]).abs() < (0.25 * want.cov[i].abs()).max(0.03), "{ctx}");
        }
    }
}

fn batches(data: &[f32], batch: usize, steps: usize, seed: u64, mut step: impl FnMut(&[f32])) {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let n = data.len() / 2;
    let mut x = vec![0.0f32; 2 * batch];
    for _ in 0..steps {
        for r in 0..batch {
            let i = rng.random_range(0..n);
            x[2 * r..2 * r + 2].copy_from_slice(&data[2 * i..2 * i + 2]);
        }
        step(&x);
    }
}

#[test]
fn diffusion_reproduces_a_gaussian_mixture() {
    let data = mixture(20_000, 1);
    let norm = DataNorm::fit(&data, 2);
    let mut normed = data.clone();
    norm.normalise(&mut normed);
    let cfg = DdpmConfig { width: 128, blocks: 2, ..DdpmConfig::new(2) };
    let mut t = DdpmTrainer::new(Ddpm::new(cfg, norm, 3).unwrap(), 1e-3, 256, 2, 4);
    let mut last = 0.0;
    batches(&normed, 256, 3000, 5, |x| last = t.step(x).unwrap().loss);
    assert!(last < 0.6, "the ε-loss fell below the 1.0 of predicting nothing: {last}");
    check("ddpm", &t.model().sample(8000, 6));
}

#[test]
fn realnvp_reproduces_a_gaussian_mixture() {
    let data = mixture(20_000, 2);
    let norm = DataNorm::fit(&data, 2);
    let mut normed = data.clone();
    norm.normalise(&mut normed);
    let cfg = FlowConfig { couplings: 16, width: 64, blocks: 2, ..FlowConfig::new(2) };
    let mut t = FlowTrainer::new(RealNvp::new(cfg, norm, 3).unwrap(), 1e-3, 256, 2);
    let mut first = None;
    let mut last = 0.0;
    let steps = 4000;
    let mut i = 0;
    batches(&normed, 256, steps, 7, |x| {
        // Cosine decay of the learning rate to 0.
        t.set_lr(1e-3 * 0.5 * (1.0 + (std::f32::consts::PI * i as f32 / steps as f32).cos()));
        i += 1;
        last = t.step(x).unwrap().nll;
        first.get_or_insert(last);
    });
    assert!(last < first.unwrap() - 0.2, "the NLL fell: {first:?} → {last}");
    // The exact likelihood of held-out data beats the best single Gaussian's (the data are
    // bimodal): mean log p per sample above −log of that Gaussian's normaliser.
    let held = mixture(4000, 8);
    let lp = t.model().log_prob(&held);
    let mean_lp = lp.iter().sum::<f64>() / lp.len() as f64;
    let m = moments(&held, |_| true);
    let det = m.cov[0] * m.cov[2] - m.cov[1] * m.cov[1];
    let gauss = -1.0 - (2.0 * std::f64::consts::PI).ln() - 0.5 * det.ln();
    assert!(mean_lp > gauss + 0.3, "flow log-likelihood {mean_lp:.3} vs one Gaussian's {gauss:.3}");
    check("realnvp", &t.model().sample(8000, 9));
}
