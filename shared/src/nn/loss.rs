//! Losses and the Gaussian policy's log-probability and entropy, each with its gradient.
//!
//! Conventions: every loss is a mean over the batch and is *minimised*. Each function returns
//! the loss value (or a stats struct holding it) unscaled, and **adds** `coef · dL/dx` into the
//! gradient buffers, so terms of a total loss accumulate into one [`HeadGradBuf`]
//! (zero it once per step). Chunk-level quantities are per sample: a sample's log π is the sum
//! over its k·8 action dimensions.
//!
//! PPO step with these pieces (all buffers `[B·…]`, reused):
//!
//! ```text
//! heads = model.forward_train(ws, obs, actions, false)
//! gaussian_log_prob(heads.mu, heads.log_std, actions, &mut logp)
//! d_logp.fill(0); d.zero()
//! ppo = ppo_clip_loss(&logp, logp_old, adv, 0.2, 1.0, &mut d_logp)
//! gaussian_log_prob_backward(heads.mu, heads.log_std, actions, &d_logp, &mut d.mu, &mut d.log_std)
//! ent = gaussian_entropy(heads.log_std, B, -entropy_coef, &mut d.log_std)   // bonus = −coef
//! vl = value_loss(heads.value, returns, Some((v_old, 0.2)), value_coef, &mut d.value)
//! model.backward(ws, &d.without_q(), &mut grads)
//! ```
//!
//! ArCHer offline step (IQL critics + AWR actor; `tgt` a Polyak copy of the model, DESIGN §6):
//!
//! ```text
//! tgt.value(iws, next_obs, &mut v_next)                       // V_target(s')
//! y[b] = R[b] + γ^k·(1 − done[b])·v_next[b]
//! q_t = tgt.forward_train(tws, obs, actions, true).q          // Q_target(s, A), copied out
//! h = model.forward_train(ws, obs, actions, true)
//! mse(h.q, y, 1.0, &mut d.q)                                  // Q by TD
//! expectile_loss(h.value, q_t, 0.8, 1.0, &mut d.value)        // V toward Q_target
//! gaussian_log_prob(h.mu, h.log_std, actions, &mut logp)
//! awr_loss(&logp, adv = q_t − h.value, β, 100.0, 1.0, &mut d_logp)
//! gaussian_log_prob_backward(h.mu, h.log_std, actions, &d_logp, &mut d.mu, &mut d.log_std)
//! model.backward(ws, &d.all(), &mut grads); opt.step(model.params_mut(), &mut grads)
//! polyak_update(tgt.params_mut(), model.params(), 0.005)   // and keep tgt's ObsNorm equal
//! ```
//!
//! BC: `mse(h.mu, demo_actions, 1.0, &mut d.mu)` (seed 1), or the NLL
//! `gaussian_log_prob` + `gaussian_log_prob_backward` with `d_logp = −1/B` (seed 2).
//!
//! [`HeadGradBuf`]: super::HeadGradBuf

use super::model::HALF_LN_2PI;
use super::simd::{exp_fast, padded, reduce, simd_fn, LANES};

simd_fn! {
    /// `logp[b] = Σ_j −(a−μ)²/(2σ²) − log σ − ln(2π)/2` over the `D = mu.len() / B` dimensions
    /// of sample b (a whole action chunk), the sum over j in [`LANES`] partial sums. Writes (does
    /// not add) `logp [B]`.
    pub fn gaussian_log_prob(mu: &[f32], log_std: &[f32], actions: &[f32], logp: &mut [f32]) {
        let d = mu.len() / logp.len().max(1);
        let half_ln_2pi = d as f32 * HALF_LN_2PI;
        for (b, lp) in logp.iter_mut().enumerate() {
            let mut acc = [0.0f32; LANES];
            for j0 in (b * d..(b + 1) * d).step_by(LANES) {
                // A zero-padded tail adds nothing: z = 0 and log σ = 0 there.
                let r = j0..(j0 + LANES).min((b + 1) * d);
                let (m, ls, a) = (padded(&mu[r.clone()]), padded(&log_std[r.clone()]), padded(&actions[r]));
                for l in 0..LANES {
                    let z = (a[l] - m[l]) * exp_fast(-ls[l]);
                    acc[l] += (0.5 * z).mul_add(z, ls[l]);
                }
            }
            *lp = -(reduce(acc) + half_ln_2pi);
        }
    }
}

simd_fn! {
    /// Backward of [`gaussian_log_prob`]: with `z = (a−μ)/σ`, adds `d_logp·z/σ` to `d_mu` and
    /// `d_logp·(z² − 1)` to `d_log_std`.
    pub fn gaussian_log_prob_backward(mu: &[f32], log_std: &[f32], actions: &[f32], d_logp: &[f32], d_mu: &mut [f32], d_log_std: &mut [f32]) {
        let d = mu.len() / d_logp.len().max(1);
        for (b, &g) in d_logp.iter().enumerate() {
            for j in b * d..(b + 1) * d {
                let inv = exp_fast(-log_std[j]);
                let z = (actions[j] - mu[j]) * inv;
                d_mu[j] += g * z * inv;
                d_log_std[j] += g * z.mul_add(z, -1.0);
            }
        }
    }
}

/// Mean over `batch` samples of the Gaussian entropy of a sample's chunk,
/// `Σ_j log σ_j + (1 + ln 2π)/2`. Adds `coef / batch` to every `d_log_std` (pass
/// `coef = −entropy_coef` for an entropy bonus).
pub fn gaussian_entropy(log_std: &[f32], batch: usize, coef: f32, d_log_std: &mut [f32]) -> f32 {
    if batch == 0 {
        return 0.0;
    }
    let g = coef / batch as f32;
    let mut s = 0.0f64;
    for (d, &l) in d_log_std.iter_mut().zip(log_std) {
        s += (l + 0.5 + HALF_LN_2PI) as f64;
        *d += g;
    }
    (s / batch as f64) as f32
}

/// Mean over `batch` samples of `KL(π ‖ π_prior)` on a sample's chunk, the sum over its
/// actions of the Gaussian KL per dimension,
/// `log σ_p − log σ + (σ² + (μ − μ_p)²) / (2σ_p²) − ½`. Adds `coef/batch` times its gradient:
/// `(μ − μ_p)/σ_p²` to `d_mu` and `σ²/σ_p² − 1` to `d_log_std` (the prior gets none: it is
/// frozen). The KL-to-prior term of the PPO loss (`ppo.kl_prior_coef`).
#[allow(clippy::too_many_arguments)]
pub fn kl_to_prior(
    mu: &[f32],
    log_std: &[f32],
    prior_mu: &[f32],
    prior_log_std: &[f32],
    batch: usize,
    coef: f32,
    d_mu: &mut [f32],
    d_log_std: &mut [f32],
) -> f32 {
    if batch == 0 {
        return 0.0;
    }
    let g = coef / batch as f32;
    let mut kl = 0.0f64;
    for j in 0..mu.len() {
        let (ls, lp) = (log_std[j], prior_log_std[j]);
        let inv_p2 = (-2.0 * lp).exp();
        let var = (2.0 * ls).exp();
        let dm = mu[j] - prior_mu[j];
        kl += (lp - ls + 0.5 * (var + dm * dm) * inv_p2 - 0.5) as f64;
        d_mu[j] += g * dm * inv_p2;
        d_log_std[j] += g * (var * inv_p2 - 1.0);
    }
    (kl / batch as f64) as f32
}

/// Statistics of a PPO minibatch.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PpoStats {
    /// The clipped surrogate loss `−mean(min(r·A, clip(r, 1±ε)·A))`.
    pub loss: f32,
    /// Fraction of samples with `|r − 1| > ε`.
    pub clip_frac: f32,
    /// `mean((r − 1) − log r)`, the low-variance estimator of KL(π_old ‖ π).
    pub approx_kl: f32,
    /// Mean ratio r.
    pub ratio_mean: f32,
}

/// PPO's clipped surrogate on chunk log-probabilities, `r = exp(logp − logp_old)`, as a mean
/// over `batch` samples of which the slices hold `logp.len() ≤ batch` (the whole minibatch, or
/// a part of it: the parts' gradients are then the whole's, bit for bit, and their statistics
/// add up to its). Adds `coef · dL/dlogp` into `d_logp`: `−r·A/B` where the unclipped term is
/// the minimum (or `r` is inside the clip range), 0 where clipping holds it constant.
pub fn ppo_clip_loss(logp: &[f32], logp_old: &[f32], adv: &[f32], clip: f32, coef: f32, batch: usize, d_logp: &mut [f32]) -> PpoStats {
    let n = logp.len();
    assert!(n <= batch, "ppo_clip_loss: {n} samples of a batch of {batch}");
    if n == 0 {
        return PpoStats::default();
    }
    let b = batch;
    let inv_b = 1.0 / b as f32;
    let (mut loss, mut clipped, mut kl, mut rs) = (0.0f64, 0usize, 0.0f64, 0.0f64);
    for i in 0..n {
        let lr = logp[i] - logp_old[i];
        let r = lr.exp();
        let rc = r.clamp(1.0 - clip, 1.0 + clip);
        let (u, c) = (r * adv[i], rc * adv[i]);
        loss -= u.min(c) as f64;
        if (r - 1.0).abs() > clip {
            clipped += 1;
        }
        kl += ((r - 1.0) - lr) as f64;
        rs += r as f64;
        if u <= c || rc == r {
            d_logp[i] += coef * -(u * inv_b);
        }
    }
    let bf = b as f64;
    PpoStats { loss: (loss / bf) as f32, clip_frac: clipped as f32 / b as f32, approx_kl: (kl / bf) as f32, ratio_mean: (rs / bf) as f32 }
}

/// Value regression `mean((v − R)²)` (rsl_rl's, no ½), or with `clipped = Some((v_old, ε))`
/// the clipped form `mean(max((v − R)², (v_old + clip(v − v_old, ±ε) − R)²))`, the mean over
/// `batch` samples of which the slices hold `v.len() ≤ batch` (see [`ppo_clip_loss`]). Adds
/// `coef · dL/dv` into `d_v`.
pub fn value_loss(v: &[f32], returns: &[f32], clipped: Option<(&[f32], f32)>, coef: f32, batch: usize, d_v: &mut [f32]) -> f32 {
    let n = v.len();
    assert!(n <= batch, "value_loss: {n} samples of a batch of {batch}");
    if n == 0 {
        return 0.0;
    }
    let b = batch;
    let g = 2.0 * coef / b as f32;
    let mut loss = 0.0f64;
    for i in 0..n {
        let e = v[i] - returns[i];
        match clipped {
            None => {
                loss += (e * e) as f64;
                d_v[i] += g * e;
            }
            Some((v_old, eps)) => {
                let dv = v[i] - v_old[i];
                let ec = v_old[i] + dv.clamp(-eps, eps) - returns[i];
                if e * e >= ec * ec {
                    loss += (e * e) as f64;
                    d_v[i] += g * e;
                } else {
                    loss += (ec * ec) as f64;
                    if dv.abs() < eps {
                        d_v[i] += g * ec;
                    }
                }
            }
        }
    }
    (loss / b as f64) as f32
}

/// `mean((pred − target)²)` over all elements (BC: predicted mean vs demo action). Adds
/// `coef · dL/dpred`.
pub fn mse(pred: &[f32], target: &[f32], coef: f32, d_pred: &mut [f32]) -> f32 {
    let n = pred.len();
    if n == 0 {
        return 0.0;
    }
    let g = 2.0 * coef / n as f32;
    let mut loss = 0.0f64;
    for i in 0..n {
        let e = pred[i] - target[i];
        loss += (e * e) as f64;
        d_pred[i] += g * e;
    }
    (loss / n as f64) as f32
}

/// IQL's expectile regression `mean(|τ − 1(u < 0)|·u²)` with `u = target − pred` (V toward
/// Q_target, τ ∈ (0, 1), 0.7–0.9 in DESIGN §6). Adds `coef · dL/dpred`.
pub fn expectile_loss(pred: &[f32], target: &[f32], tau: f32, coef: f32, d_pred: &mut [f32]) -> f32 {
    let n = pred.len();
    if n == 0 {
        return 0.0;
    }
    let g = 2.0 * coef / n as f32;
    let mut loss = 0.0f64;
    for i in 0..n {
        let u = target[i] - pred[i];
        let w = if u < 0.0 { 1.0 - tau } else { tau };
        loss += (w * u * u) as f64;
        d_pred[i] -= g * w * u;
    }
    (loss / n as f64) as f32
}

/// Statistics of an AWR minibatch.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct AwrStats {
    /// `−mean(w·logp)`.
    pub loss: f32,
    /// Mean weight w.
    pub weight_mean: f32,
    /// Fraction of weights cut at `max_weight`.
    pub clip_frac: f32,
}

/// Advantage-weighted regression: `−mean(w·logp)` with `w = min(exp(β·adv), max_weight)`
/// treated as a constant (ArCHer's actor, `adv = Q − V` from the critics). Adds
/// `coef · dL/dlogp = −coef·w/B` into `d_logp`.
pub fn awr_loss(logp: &[f32], adv: &[f32], beta: f32, max_weight: f32, coef: f32, d_logp: &mut [f32]) -> AwrStats {
    let b = logp.len();
    if b == 0 {
        return AwrStats::default();
    }
    let inv_b = 1.0 / b as f32;
    let (mut loss, mut ws, mut clipped) = (0.0f64, 0.0f64, 0usize);
    for i in 0..b {
        let raw = (beta * adv[i]).exp();
        let w = raw.min(max_weight);
        if raw > max_weight {
            clipped += 1;
        }
        loss -= (w * logp[i]) as f64;
        ws += w as f64;
        d_logp[i] -= coef * w * inv_b;
    }
    AwrStats { loss: (loss / b as f64) as f32, weight_mean: (ws / b as f64) as f32, clip_frac: clipped as f32 / b as f32 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::gradcheck::{check_grad, randn};

    #[test]
    fn log_prob_matches_closed_form_and_its_gradient() {
        let (b, d) = (3, 4);
        let mut mu = randn(b * d, 1.0, 40);
        let mut ls = randn(b * d, 0.3, 41);
        let a = randn(b * d, 1.0, 42);
        let w = randn(b, 1.0, 43);
        let mut lp = vec![0.0; b];
        gaussian_log_prob(&mu, &ls, &a, &mut lp);
        // Closed form in f64 for sample 0.
        let exact: f64 = (0..d)
            .map(|j| {
                let (m, s, x) = (mu[j] as f64, (ls[j] as f64).exp(), a[j] as f64);
                -((x - m) / s).powi(2) / 2.0 - s.ln() - (2.0 * std::f64::consts::PI).ln() / 2.0
            })
            .sum();
        assert!((lp[0] as f64 - exact).abs() < 1e-5);
        let f = |mu: &[f32], ls: &[f32]| {
            let mut lp = vec![0.0; b];
            gaussian_log_prob(mu, ls, &a, &mut lp);
            lp.iter().zip(&w).map(|(&l, &w)| l as f64 * w as f64).sum::<f64>()
        };
        let (mut dmu, mut dls) = (vec![0.0; b * d], vec![0.0; b * d]);
        gaussian_log_prob_backward(&mu, &ls, &a, &w, &mut dmu, &mut dls);
        let (mu0, ls0) = (mu.clone(), ls.clone());
        check_grad("log-prob dμ", &mut mu, &dmu, 1e-2, |m| f(m, &ls0));
        check_grad("log-prob dlogσ", &mut ls, &dls, 1e-2, |l| f(&mu0, l));
    }

    #[test]
    fn entropy_value_and_gradient() {
        let mut ls = randn(2 * 3, 0.5, 44);
        let mut d = vec![0.0; 6];
        let h = gaussian_entropy(&ls, 2, 1.0, &mut d);
        let exact: f64 = ls.iter().map(|&l| l as f64 + 0.5 * (1.0 + (2.0 * std::f64::consts::PI).ln())).sum::<f64>() / 2.0;
        assert!((h as f64 - exact).abs() < 1e-5);
        check_grad("entropy", &mut ls, &d, 1e-2, |l| gaussian_entropy(l, 2, 1.0, &mut [0.0; 6]) as f64);
    }

    #[test]
    fn kl_to_prior_value_and_gradient() {
        let (b, d) = (3, 4);
        let mut mu = randn(b * d, 1.0, 60);
        let mut ls = randn(b * d, 0.4, 61);
        let (pm, pl) = (randn(b * d, 1.0, 62), randn(b * d, 0.4, 63));
        let (mut dmu, mut dls) = (vec![0.0; b * d], vec![0.0; b * d]);
        let kl = kl_to_prior(&mu, &ls, &pm, &pl, b, 0.7, &mut dmu, &mut dls);
        // Closed form in f64.
        let exact: f64 = (0..b * d)
            .map(|j| {
                let (s, sp) = ((ls[j] as f64).exp(), (pl[j] as f64).exp());
                (sp / s).ln() + (s * s + (mu[j] as f64 - pm[j] as f64).powi(2)) / (2.0 * sp * sp) - 0.5
            })
            .sum::<f64>()
            / b as f64;
        assert!((kl as f64 - exact).abs() < 1e-5, "{kl} vs {exact}");
        // Zero against itself, positive otherwise.
        assert!(kl_to_prior(&pm, &pl, &pm, &pl, b, 1.0, &mut [0.0; 12], &mut [0.0; 12]).abs() < 1e-6);
        let f = |mu: &[f32], ls: &[f32]| 0.7 * kl_to_prior(mu, ls, &pm, &pl, b, 0.0, &mut [0.0; 12], &mut [0.0; 12]) as f64;
        let (mu0, ls0) = (mu.clone(), ls.clone());
        check_grad("kl-to-prior dμ", &mut mu, &dmu, 1e-2, |m| f(m, &ls0));
        check_grad("kl-to-prior dlogσ", &mut ls, &dls, 1e-2, |l| f(&mu0, l));
    }

    #[test]
    fn ppo_gradient_away_from_the_clip_kinks() {
        let b = 8;
        let old = randn(b, 1.0, 45);
        // Ratios spread over both sides of the clip range, none within 1e-2 of a kink.
        let mut lp: Vec<f32> = old.iter().enumerate().map(|(i, &o)| o + [-0.5, -0.1, 0.05, 0.4][i % 4]).collect();
        let adv: Vec<f32> = (0..b).map(|i| if i % 3 == 0 { -1.3 } else { 0.7 + i as f32 * 0.1 }).collect();
        let mut d = vec![0.0; b];
        let st = ppo_clip_loss(&lp, &old, &adv, 0.2, 1.0, 8, &mut d);
        assert_eq!(st.clip_frac, 0.5);
        assert!(st.approx_kl > 0.0);
        check_grad("ppo surrogate", &mut lp, &d, 1e-3, |l| ppo_clip_loss(l, &old, &adv, 0.2, 1.0, 8, &mut [0.0; 8]).loss as f64);
    }

    #[test]
    fn value_losses_gradients() {
        let b = 6;
        let ret = randn(b, 1.0, 46);
        let old = randn(b, 1.0, 47);
        let mut v: Vec<f32> = old.iter().enumerate().map(|(i, &o)| o + [-0.5, -0.1, 0.05, 0.4, 0.7, -0.3][i]).collect();
        let mut d = vec![0.0; b];
        value_loss(&v, &ret, None, 0.5, 6, &mut d);
        check_grad("value loss", &mut v, &d, 1e-2, |v| 0.5 * value_loss(v, &ret, None, 1.0, 6, &mut [0.0; 6]) as f64);
        let mut d = vec![0.0; b];
        value_loss(&v, &ret, Some((&old, 0.2)), 1.0, 6, &mut d);
        check_grad("clipped value loss", &mut v, &d, 1e-3, |v| value_loss(v, &ret, Some((&old, 0.2)), 1.0, 6, &mut [0.0; 6]) as f64);
    }

    /// A minibatch's losses taken in parts (the micro-shards of a fused training step) give the
    /// whole's gradients bit for bit, and their statistics add up to the whole's.
    #[test]
    fn losses_in_parts_are_the_whole() {
        let b = 11;
        let (old, adv, ret) = (randn(b, 1.0, 48), randn(b, 1.0, 49), randn(b, 1.0, 50));
        let lp: Vec<f32> = old.iter().enumerate().map(|(i, &o)| o + (i as f32 - 5.0) * 0.07).collect();
        let v: Vec<f32> = ret.iter().map(|r| r * 0.8 + 0.1).collect();
        let (mut dp, mut dv) = (vec![0.0; b], vec![0.0; b]);
        let whole = ppo_clip_loss(&lp, &old, &adv, 0.2, 1.0, b, &mut dp);
        let whole_v = value_loss(&v, &ret, Some((&old, 0.2)), 0.5, b, &mut dv);
        let (mut pp, mut pv) = (vec![0.0; b], vec![0.0; b]);
        let (mut loss, mut kl, mut vl) = (0.0, 0.0, 0.0);
        for r in [0..4, 4..5, 5..11] {
            let st = ppo_clip_loss(&lp[r.clone()], &old[r.clone()], &adv[r.clone()], 0.2, 1.0, b, &mut pp[r.clone()]);
            (loss, kl) = (loss + st.loss, kl + st.approx_kl);
            vl += value_loss(&v[r.clone()], &ret[r.clone()], Some((&old[r.clone()], 0.2)), 0.5, b, &mut pv[r]);
        }
        assert_eq!(pp.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), dp.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
        assert_eq!(pv.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), dv.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
        assert!((loss - whole.loss).abs() < 1e-6 && (kl - whole.approx_kl).abs() < 1e-6 && (vl - whole_v).abs() < 1e-6);
        assert!(dp.iter().any(|&x| x != 0.0) && dv.iter().any(|&x| x != 0.0));
    }

    #[test]
    fn mse_expectile_awr_gradients() {
        let n = 7;
        let t = randn(n, 1.0, 48);
        let mut p = randn(n, 1.0, 49);
        let mut d = vec![0.0; n];
        mse(&p, &t, 1.0, &mut d);
        check_grad("mse", &mut p, &d, 1e-2, |p| mse(p, &t, 1.0, &mut [0.0; 7]) as f64);
        let mut d = vec![0.0; n];
        expectile_loss(&p, &t, 0.8, 1.0, &mut d);
        check_grad("expectile", &mut p, &d, 1e-2, |p| expectile_loss(p, &t, 0.8, 1.0, &mut [0.0; 7]) as f64);
        // Asymmetry: under-prediction costs τ, over-prediction 1 − τ.
        assert!((expectile_loss(&[0.0], &[1.0], 0.8, 1.0, &mut [0.0]) - 0.8).abs() < 1e-6);
        assert!((expectile_loss(&[1.0], &[0.0], 0.8, 1.0, &mut [0.0]) - 0.2).abs() < 1e-6);
        let adv = [0.1f32, -2.0, 3.0, 0.0, 0.5, 5.0, -0.3];
        let mut lp = randn(n, 1.0, 50);
        let mut d = vec![0.0; n];
        let st = awr_loss(&lp, &adv, 1.0, 30.0, 1.0, &mut d);
        assert!((st.clip_frac - 1.0 / 7.0).abs() < 1e-6, "exp(5) > 30 only");
        check_grad("awr", &mut lp, &d, 1e-2, |l| awr_loss(l, &adv, 1.0, 30.0, 1.0, &mut [0.0; 7]).loss as f64);
    }
}
