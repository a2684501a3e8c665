//! Gradient checks for models built on this core: central finite differences, a random linear
//! functional to project an output on, and a seeded normal fill. The transformer's ops and
//! model use them in their tests, and so do the learner's generators.

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

/// `n` standard-normal floats times `scale`, from `seed`.
pub fn randn(n: usize, scale: f32, seed: u64) -> Vec<f32> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    (0..n).map(|_| scale * Distribution::<f32>::sample(&StandardNormal, &mut rng)).collect()
}

/// `Σ w·y` in f64: a random linear functional of an op's output. Its gradient with respect to
/// `y` is `w`, so seeding the backward with `w` and comparing the input gradient against finite
/// differences of this scalar checks the whole Jacobian-vector product.
pub fn project(w: &[f32], y: &[f32]) -> f64 {
    assert_eq!(w.len(), y.len());
    w.iter().zip(y).map(|(&a, &b)| a as f64 * b as f64).sum()
}

/// Compares `analytic[i]` with the central difference `(f(x + h·eᵢ) − f(x − h·eᵢ)) / 2h` for
/// every `i` and panics with the worst element when they disagree.
///
/// Tolerance: the ops run in f32, so `f` carries a rounding error of about `1e-7 · |f|` per
/// evaluation; with `h = 1e-2` that puts ~`1e-5 · |f|` of noise on each difference, and the
/// truncation error `h²·f'''/6` is ~`2e-5` for these smooth ops at O(1) inputs. Mismatches from
/// a wrong backward are O(1) relative. We accept `|g − fd| ≤ 2e-3 · max(|fd|) + 2e-2 · |fd|`,
/// two orders above the noise and two below a real bug.
pub fn check_grad(what: &str, x: &mut [f32], analytic: &[f32], h: f32, mut f: impl FnMut(&[f32]) -> f64) {
    assert_eq!(x.len(), analytic.len(), "{what}: gradient length");
    let mut fd = vec![0.0f64; x.len()];
    for i in 0..x.len() {
        let orig = x[i];
        x[i] = orig + h;
        let fp = f(x);
        x[i] = orig - h;
        let fm = f(x);
        x[i] = orig;
        fd[i] = (fp - fm) / (2.0 * h as f64);
    }
    let scale = fd.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    assert!(scale > 0.0, "{what}: all finite differences are zero; the check proves nothing");
    let mut worst = (0usize, 0.0f64);
    for i in 0..x.len() {
        let err = (analytic[i] as f64 - fd[i]).abs();
        let tol = 2e-3 * scale + 2e-2 * fd[i].abs();
        if err / tol > worst.1 {
            worst = (i, err / tol);
        }
    }
    let i = worst.0;
    assert!(
        worst.1 <= 1.0,
        "{what}: gradient mismatch at [{i}]: analytic {} vs finite difference {} (max |fd| {scale:.3e}, error/tolerance {:.2})",
        analytic[i],
        fd[i],
        worst.1
    );
}
