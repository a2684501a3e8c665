//! [`AdamW`] over the flat parameter slab: per-group learning rates (policy path, V head,
//! Q head), gradient-norm clipping, a per-tensor freeze mask, and [`polyak_update`] for target
//! networks.
//!
//! The update is PyTorch's `torch.optim.AdamW` (decoupled weight decay, bias correction with a
//! per-tensor step count). A frozen tensor is skipped entirely — no moment update, no decay,
//! no step count, excluded from the gradient norm — exactly like a PyTorch parameter with
//! `requires_grad = False`, so a frozen actor's outputs stay bit-identical.

use serde::{Deserialize, Serialize};

use super::params::{ParamEntry, ParamGroup, ParamLayout};
use super::simd::simd_fn;

/// AdamW hyper-parameters (defaults: PyTorch's betas/eps, no weight decay, rsl_rl's
/// `max_grad_norm = 1.0`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdamWConfig {
    /// Learning rate of every group until [`AdamW::set_lr`] changes it (default: `1e-4`).
    pub lr: f32,
    /// First-moment decay (default: `0.9`).
    pub beta1: f32,
    /// Second-moment decay (default: `0.999`).
    pub beta2: f32,
    /// Denominator epsilon (default: `1e-8`).
    pub eps: f32,
    /// Decoupled weight decay, applied to matrices only (default: `0.0`).
    pub weight_decay: f32,
    /// Clip the global L2 norm of the trainable gradients to this (default: `Some(1.0)`;
    /// `None` disables).
    pub max_grad_norm: Option<f32>,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self { lr: 1e-4, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.0, max_grad_norm: Some(1.0) }
    }
}

/// The gradient could not be used; parameters and moments are untouched.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum OptimError {
    /// NaN or infinity in a trainable gradient.
    #[error("optimiser refused the step: non-finite gradient in `{tensor}` (check the losses and learning rate)")]
    NonFiniteGradient {
        /// First tensor with a non-finite gradient.
        tensor: String,
    },
    /// Slabs of the wrong size.
    #[error("optimiser error: {what} has {found} floats, the layout has {expected}")]
    Length {
        /// `params` or `grads`.
        what: &'static str,
        /// Layout size.
        expected: usize,
        /// Given size.
        found: usize,
    },
}

/// What one [`AdamW::step`] did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepStats {
    /// L2 norm of the trainable gradients before clipping.
    pub grad_norm: f32,
    /// Factor the gradients were scaled by (1 when not clipped).
    pub clip_scale: f32,
}

/// AdamW state for one [`ParamLayout`].
#[derive(Clone, Debug, PartialEq)]
pub struct AdamW {
    cfg: AdamWConfig,
    layout: ParamLayout,
    lr: [f32; 3],      // per ParamGroup
    frozen: Vec<bool>, // per tensor
    steps: Vec<u64>,   // per tensor: updates applied
    m: Vec<f32>,       // first moment, slab layout
    v: Vec<f32>,       // second moment, slab layout
}

impl AdamW {
    /// Zero moments, nothing frozen, every group at `cfg.lr`.
    pub fn new(layout: &ParamLayout, cfg: AdamWConfig) -> Self {
        let n = layout.len();
        let t = layout.entries().len();
        Self { lr: [cfg.lr; 3], cfg, layout: layout.clone(), frozen: vec![false; t], steps: vec![0; t], m: vec![0.0; n], v: vec![0.0; n] }
    }

    /// Hyper-parameters.
    pub fn config(&self) -> &AdamWConfig {
        &self.cfg
    }
    /// The layout the state belongs to.
    pub fn layout(&self) -> &ParamLayout {
        &self.layout
    }
    /// Learning rate of a group.
    pub fn lr(&self, g: ParamGroup) -> f32 {
        self.lr[g.index()]
    }
    /// Sets a group's learning rate, effective from the next step (ramps, adaptive KL).
    pub fn set_lr(&mut self, g: ParamGroup, lr: f32) {
        self.lr[g.index()] = lr;
    }
    /// Sets every group's learning rate.
    pub fn set_lr_all(&mut self, lr: f32) {
        self.lr = [lr; 3];
    }
    /// Changes the maximum gradient norm (`None`: no clipping).
    pub fn set_max_grad_norm(&mut self, max: Option<f32>) {
        self.cfg.max_grad_norm = max;
    }

    /// Freezes exactly the tensors `pred` selects (and unfreezes all others).
    pub fn set_frozen(&mut self, pred: impl Fn(&ParamEntry) -> bool) {
        for (f, e) in self.frozen.iter_mut().zip(self.layout.entries()) {
            *f = pred(e);
        }
    }
    /// Freezes everything outside `trainable` (e.g. `&[Value]`: "actor frozen, critic
    /// learns").
    pub fn freeze_all_except(&mut self, trainable: &[ParamGroup]) {
        self.set_frozen(|e| !trainable.contains(&e.group));
    }
    /// Unfreezes every tensor.
    pub fn unfreeze_all(&mut self) {
        self.set_frozen(|_| false);
    }
    /// Whether the tensor at this layout index is frozen.
    pub fn is_frozen(&self, tensor: usize) -> bool {
        self.frozen[tensor]
    }
    /// Per-tensor freeze flags, layout order.
    pub fn frozen(&self) -> &[bool] {
        &self.frozen
    }
    /// Per-tensor update counts, layout order.
    pub fn steps(&self) -> &[u64] {
        &self.steps
    }
    /// First and second moments (slab layout).
    pub fn moments(&self) -> (&[f32], &[f32]) {
        (&self.m, &self.v)
    }

    /// Restores saved state; lengths are the caller's to validate (the checkpoint loader
    /// does).
    pub(crate) fn restore(&mut self, lr: [f32; 3], frozen: Vec<bool>, steps: Vec<u64>, m: Vec<f32>, v: Vec<f32>) {
        (self.lr, self.frozen, self.steps, self.m, self.v) = (lr, frozen, steps, m, v);
    }

    /// One update: checks the trainable gradients are finite, clips their global norm (scaling
    /// `grads` in place), then applies AdamW to every unfrozen tensor. On error nothing
    /// changes.
    pub fn step(&mut self, params: &mut [f32], grads: &mut [f32]) -> Result<StepStats, OptimError> {
        let n = self.layout.len();
        for (what, len) in [("params", params.len()), ("grads", grads.len())] {
            if len != n {
                return Err(OptimError::Length { what, expected: n, found: len });
            }
        }
        let mut sq = 0.0f64;
        for (e, &frozen) in self.layout.entries().iter().zip(&self.frozen) {
            if frozen {
                continue;
            }
            let s = sum_sq(&grads[e.range()]);
            if !s.is_finite() {
                return Err(OptimError::NonFiniteGradient { tensor: e.name.clone() });
            }
            sq += s;
        }
        let grad_norm = sq.sqrt() as f32;
        let clip_scale = match self.cfg.max_grad_norm {
            Some(max) if grad_norm > max => max / (grad_norm + 1e-6),
            _ => 1.0,
        };
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        for (i, e) in self.layout.entries().iter().enumerate() {
            if self.frozen[i] {
                continue;
            }
            self.steps[i] += 1;
            let t = self.steps[i] as i32;
            let lr = self.lr[e.group.index()];
            let bc1 = 1.0 - (b1 as f64).powi(t);
            let bc2 = 1.0 - (b2 as f64).powi(t);
            let k = Coeffs {
                b1,
                b2,
                step: (lr as f64 / bc1) as f32,
                inv_sqrt_bc2: (1.0 / bc2.sqrt()) as f32,
                eps: self.cfg.eps,
                decay: if e.decay { 1.0 - lr * self.cfg.weight_decay } else { 1.0 },
                scale: clip_scale,
            };
            let r = e.range();
            adamw_update(&mut params[r.clone()], &mut grads[r.clone()], &mut self.m[r.clone()], &mut self.v[r], k);
        }
        Ok(StepStats { grad_norm, clip_scale })
    }
}

/// Per-tensor constants of one AdamW update.
#[derive(Clone, Copy)]
struct Coeffs {
    b1: f32,
    b2: f32,
    step: f32,         // lr / (1 − β1^t)
    inv_sqrt_bc2: f32, // 1 / sqrt(1 − β2^t)
    eps: f32,
    decay: f32, // 1 − lr·wd, or 1
    scale: f32, // gradient clip factor
}

simd_fn! {
    /// PyTorch's AdamW for one tensor: `p *= 1 − lr·wd`; `m = β1 m + (1−β1) g`;
    /// `v = β2 v + (1−β2) g²`; `p −= lr/bc1 · m / (sqrt(v)/sqrt(bc2) + eps)`.
    fn adamw_update(p: &mut [f32], g: &mut [f32], m: &mut [f32], v: &mut [f32], k: Coeffs) {
        for i in 0..p.len() {
            let gi = g[i] * k.scale;
            g[i] = gi;
            m[i] = k.b1 * m[i] + (1.0 - k.b1) * gi;
            v[i] = k.b2 * v[i] + (1.0 - k.b2) * gi * gi;
            let denom = v[i].sqrt() * k.inv_sqrt_bc2 + k.eps;
            p[i] = p[i] * k.decay - k.step * m[i] / denom;
        }
    }
}

simd_fn! {
    fn sum_sq(g: &[f32]) -> f64 {
        (super::simd::dot(g, g)) as f64
    }
}

/// Target-network update `target ← target + tau·(source − target)`.
pub fn polyak_update(target: &mut [f32], source: &[f32], tau: f32) {
    for (t, &s) in target.iter_mut().zip(source) {
        *t += tau * (s - *t);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::ModelConfig;

    #[test]
    fn documented_defaults() {
        let c = AdamWConfig::default();
        assert_eq!((c.lr, c.beta1, c.beta2, c.eps, c.weight_decay, c.max_grad_norm), (1e-4, 0.9, 0.999, 1e-8, 0.0, Some(1.0)));
    }

    /// Two steps against PyTorch's AdamW formulas evaluated in f64 by hand.
    #[test]
    fn matches_torch_adamw_formulas() {
        let (layout, _) = ParamLayout::build(&ModelConfig::default());
        let cfg = AdamWConfig { lr: 1e-2, weight_decay: 0.1, max_grad_norm: None, ..Default::default() };
        let mut opt = AdamW::new(&layout, cfg.clone());
        let n = layout.len();
        let mut p: Vec<f32> = (0..n).map(|i| ((i % 13) as f32 - 6.0) * 0.01).collect();
        let g1: Vec<f32> = (0..n).map(|i| ((i % 7) as f32 - 3.0) * 0.1).collect();
        let g2: Vec<f32> = (0..n).map(|i| ((i % 5) as f32 - 2.0) * 0.2).collect();
        let mut reference: Vec<(f64, f64, f64)> = p.iter().map(|&x| (x as f64, 0.0, 0.0)).collect();
        for (t, g) in [(1, &g1), (2, &g2)] {
            opt.step(&mut p, &mut g.clone()).unwrap();
            for (i, e) in layout.entries().iter().enumerate() {
                let _ = i;
                for j in e.range() {
                    let (x, m, v) = &mut reference[j];
                    let gj = g[j] as f64;
                    if e.decay {
                        *x *= 1.0 - 1e-2 * 0.1;
                    }
                    *m = 0.9 * *m + 0.1 * gj;
                    *v = 0.999 * *v + 0.001 * gj * gj;
                    let bc1 = 1.0 - 0.9f64.powi(t);
                    let bc2 = 1.0 - 0.999f64.powi(t);
                    *x -= 1e-2 / bc1 * *m / ((*v).sqrt() / bc2.sqrt() + 1e-8);
                }
            }
        }
        for j in 0..n {
            assert!((p[j] as f64 - reference[j].0).abs() < 1e-6, "element {j}: {} vs {}", p[j], reference[j].0);
        }
    }

    #[test]
    fn clipping_freezing_and_nan_refusal() {
        let (layout, _) = ParamLayout::build(&ModelConfig::default());
        let mut opt = AdamW::new(&layout, AdamWConfig { max_grad_norm: Some(0.5), ..Default::default() });
        opt.freeze_all_except(&[ParamGroup::Value]);
        let n = layout.len();
        let mut p = vec![0.5f32; n];
        let mut g = vec![1.0f32; n];
        let st = opt.step(&mut p, &mut g).unwrap();
        let value_floats: usize = layout.group(ParamGroup::Value).map(|e| e.len()).sum();
        assert!((st.grad_norm - (value_floats as f32).sqrt()).abs() < 1e-2, "only trainable tensors count");
        assert!(st.clip_scale < 1.0);
        for e in layout.entries() {
            let changed = p[e.range()].iter().any(|&x| x != 0.5);
            assert_eq!(changed, e.group == ParamGroup::Value, "{}", e.name);
        }
        let before = p.clone();
        let v0 = layout.group(ParamGroup::Value).next().unwrap().offset;
        g[v0] = f32::NAN;
        let err = opt.step(&mut p, &mut g).unwrap_err();
        assert!(err.to_string().contains("head.v.fc1.weight"), "{err}");
        assert_eq!(p, before);
        // A NaN in a frozen tensor is not the optimiser's business.
        g[v0] = 0.0;
        g[0] = f32::NAN;
        opt.step(&mut p, &mut g).unwrap();
    }

    #[test]
    fn per_group_learning_rates_and_polyak() {
        let (layout, _) = ParamLayout::build(&ModelConfig::default());
        let mut opt = AdamW::new(&layout, AdamWConfig { max_grad_norm: None, ..Default::default() });
        opt.set_lr(ParamGroup::Policy, 0.0);
        opt.set_lr(ParamGroup::Q, 1e-3);
        assert_eq!((opt.lr(ParamGroup::Value), opt.lr(ParamGroup::Q)), (1e-4, 1e-3));
        let n = layout.len();
        let mut p = vec![0.0f32; n];
        opt.step(&mut p, &mut vec![1.0; n]).unwrap();
        // First Adam step moves each parameter by −lr (m̂/sqrt(v̂) = 1).
        for e in layout.entries() {
            let want = -opt.lr(e.group);
            assert!(p[e.range()].iter().all(|&x| (x - want).abs() < 1e-7), "{}", e.name);
        }
        let mut t = vec![1.0f32, 2.0];
        polyak_update(&mut t, &[3.0, 2.0], 0.25);
        assert_eq!(t, [1.5, 2.0]);
    }
}
