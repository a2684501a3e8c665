//! The residual MLP both generators are built from (SynthER's denoiser shape, Lu et al. 2023):
//! `Linear(in → W)`, then `B` pre-LN blocks `h += fc2(gelu(fc1(LN(h))))` (W → W → W), then
//! `LN → Linear(W → out)`. The diffusion model uses one as its ε-network; each RealNVP coupling
//! uses one for its scale and shift.
//!
//! It is made of the neural core's layers ([`Linear`], [`LayerNorm`], GELU) on the same
//! feature-major `[features, rows]` buffers (see [`shared::nn::ops`]), with a hand-written
//! backward checked against finite differences. A [`MlpCache`] holds every activation the
//! backward reads, sized once for a maximum number of rows.

use shared::nn::ops::{fm, gelu_backward, gelu_forward};
use shared::nn::{LayerNorm, LayoutBuilder, Linear, ParamGroup};

/// The shape of one residual MLP.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MlpShape {
    /// Input features.
    pub inp: usize,
    /// Hidden width W.
    pub width: usize,
    /// Residual blocks B.
    pub blocks: usize,
    /// Output features.
    pub out: usize,
}

#[derive(Clone, Debug)]
struct Block {
    ln: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

/// Where one residual MLP's tensors sit in its model's slab.
#[derive(Clone, Debug)]
pub struct ResMlp {
    shape: MlpShape,
    input: Linear,
    blocks: Vec<Block>,
    ln_f: LayerNorm,
    head: Linear,
}

/// The activations of one forward pass over at most `rows` rows, and the backward's scratch.
#[derive(Clone, Debug)]
pub struct MlpCache {
    rows: usize,
    /// `h[l]`: the residual stream entering block l (`h[B]` leaves the last), `[W, n]`.
    h: Vec<Vec<f32>>,
    /// Per block: LN output, fc1 output (GELU's derivative after the forward), GELU output.
    a: Vec<Vec<f32>>,
    u: Vec<Vec<f32>>,
    g: Vec<Vec<f32>>,
    /// Per LayerNorm (blocks, then the final one): mean and rstd per row.
    mean: Vec<Vec<f32>>,
    rstd: Vec<Vec<f32>>,
    f: Vec<f32>,
    y: Vec<f32>,
    dh: Vec<f32>,
    da: Vec<f32>,
    dg: Vec<f32>,
    scratch: Vec<f32>,
}

impl MlpCache {
    /// Buffers for `mlp` over up to `rows` rows.
    pub fn new(mlp: &ResMlp, rows: usize) -> Self {
        let (w, b, o) = (mlp.shape.width, mlp.shape.blocks, mlp.shape.out);
        let v = |n: usize| vec![0.0f32; n];
        Self {
            rows,
            h: (0..=b).map(|_| v(w * rows)).collect(),
            a: (0..b).map(|_| v(w * rows)).collect(),
            u: (0..b).map(|_| v(w * rows)).collect(),
            g: (0..b).map(|_| v(w * rows)).collect(),
            mean: (0..=b).map(|_| v(rows)).collect(),
            rstd: (0..=b).map(|_| v(rows)).collect(),
            f: v(w * rows),
            y: v(o * rows),
            dh: v(w * rows),
            da: v(w * rows),
            dg: v(w * rows),
            scratch: v(2 * rows),
        }
    }

    /// The rows these buffers hold.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// The last forward's output, `[out, n]` feature-major.
    pub fn output(&self, n: usize) -> &[f32] {
        &self.y[..self.y.len() / self.rows * n]
    }
}

impl ResMlp {
    /// Adds the tensors of one residual MLP, named `<prefix>.in`, `<prefix>.<l>.{ln,fc1,fc2}`,
    /// `<prefix>.ln_f` and `<prefix>.out`, to `b`. Initialisation: `N(0, 1/fan_in)` for the
    /// input and first block layers, the second block layers scaled by `1/√(2B)` (GPT-2's
    /// residual scaling), and the output layer `N(0, out_std)` (0: the MLP starts at exactly
    /// zero output, a RealNVP coupling at the identity).
    pub fn build(b: &mut LayoutBuilder, prefix: &str, shape: MlpShape, out_std: f32) -> Self {
        let g = ParamGroup::Policy;
        let w = shape.width;
        let hid = 1.0 / (w as f32).sqrt();
        let resid = hid / ((2 * shape.blocks.max(1)) as f32).sqrt();
        let input = b.linear(&format!("{prefix}.in"), shape.inp, w, true, 1.0 / (shape.inp as f32).sqrt(), g);
        let blocks = (0..shape.blocks)
            .map(|l| Block {
                ln: b.layernorm(&format!("{prefix}.{l}.ln"), w, 1e-5, g),
                fc1: b.linear(&format!("{prefix}.{l}.fc1"), w, w, true, hid, g),
                fc2: b.linear(&format!("{prefix}.{l}.fc2"), w, w, true, resid, g),
            })
            .collect();
        let ln_f = b.layernorm(&format!("{prefix}.ln_f"), w, 1e-5, g);
        let head = b.linear(&format!("{prefix}.out"), w, shape.out, true, out_std, g);
        Self { shape, input, blocks, ln_f, head }
    }

    /// The shape.
    pub fn shape(&self) -> MlpShape {
        self.shape
    }

    /// Multiply-adds per row of one forward pass (×2 for FLOPs; the backward is about twice).
    pub fn macs_per_row(&self) -> usize {
        let s = self.shape;
        s.inp * s.width + s.blocks * 2 * s.width * s.width + s.width * s.out
    }

    /// Forward over `n ≤ cache.rows()` rows of the feature-major input `x [inp, n]`; the
    /// output is [`MlpCache::output`].
    pub fn forward(&self, p: &[f32], c: &mut MlpCache, x: &[f32], n: usize) {
        assert!(n <= c.rows, "{n} rows, the cache holds {}", c.rows);
        let (w, inp) = (self.shape.width, self.shape.inp);
        let len = w * n;
        self.input.forward(p, &mut c.h[0][..len], n, fm(x, n, inp, n), false);
        for (l, blk) in self.blocks.iter().enumerate() {
            let (lo, hi) = c.h.split_at_mut(l + 1);
            let (h, next) = (&lo[l][..len], &mut hi[0][..len]);
            blk.ln.forward(p, &mut c.a[l][..len], h, &mut c.mean[l], &mut c.rstd[l], n);
            blk.fc1.forward(p, &mut c.u[l][..len], n, fm(&c.a[l], n, w, n), false);
            gelu_forward(&mut c.g[l][..len], &mut c.u[l][..len]);
            next.copy_from_slice(h);
            blk.fc2.forward(p, next, n, fm(&c.g[l], n, w, n), true);
        }
        let b = self.blocks.len();
        self.ln_f.forward(p, &mut c.f[..len], &c.h[b][..len], &mut c.mean[b], &mut c.rstd[b], n);
        self.head.forward(p, &mut c.y[..self.shape.out * n], n, fm(&c.f, n, w, n), false);
    }

    /// Backward of the last [`forward`](Self::forward) from `dy [out, n]`: accumulates the
    /// parameter gradients into `g` (the slab's layout) and, with `dx`, writes the input
    /// gradient `[inp, n]` (replacing what was there).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(&self, p: &[f32], g: &mut [f32], c: &mut MlpCache, x: &[f32], dy: &[f32], n: usize, dx: Option<&mut [f32]>) {
        let (w, inp) = (self.shape.width, self.shape.inp);
        let len = w * n;
        // dF = dY · W_out; dH = LN_f backward.
        self.head.backward(p, g, Some((&mut c.da[..len], n, false)), dy, n, fm(&c.f, n, w, n));
        let b = self.blocks.len();
        c.dh[..len].fill(0.0);
        self.ln_f.backward(p, g, &mut c.dh[..len], &c.da[..len], &c.h[b][..len], &c.mean[b], &c.rstd[b], &mut c.scratch, n);
        for (l, blk) in self.blocks.iter().enumerate().rev() {
            // h[l+1] = h[l] + fc2(gelu(fc1(LN(h[l])))): dh[l] = dh[l+1] + the branch's gradient.
            blk.fc2.backward(p, g, Some((&mut c.dg[..len], n, false)), &c.dh[..len], n, fm(&c.g[l], n, w, n));
            gelu_backward(&mut c.dg[..len], &c.u[l][..len]);
            blk.fc1.backward(p, g, Some((&mut c.da[..len], n, false)), &c.dg[..len], n, fm(&c.a[l], n, w, n));
            blk.ln.backward(p, g, &mut c.dh[..len], &c.da[..len], &c.h[l][..len], &c.mean[l], &c.rstd[l], &mut c.scratch, n);
        }
        self.input.backward(p, g, dx.map(|d| (&mut d[..inp * n], n, false)), &c.dh[..len], n, fm(x, n, inp, n));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use shared::nn::gradcheck::{check_grad, project, randn};

    #[test]
    fn gradients_match_finite_differences() {
        let shape = MlpShape { inp: 5, width: 8, blocks: 2, out: 3 };
        let mut b = LayoutBuilder::new();
        let mlp = ResMlp::build(&mut b, "m", shape, 0.3);
        let layout = b.finish();
        let mut p = vec![0.0; layout.len()];
        layout.init(&mut p, &mut rand_pcg::Pcg64::seed_from_u64(3), |_| true);
        // Perturb the LayerNorm parameters away from 1/0 so their gradients are exercised.
        for (i, v) in p.iter_mut().enumerate() {
            *v += 0.05 * ((i * 7919 % 13) as f32 - 6.0) / 6.0;
        }
        let n = 6;
        let mut x = randn(shape.inp * n, 1.0, 4);
        let wy = randn(shape.out * n, 1.0, 5);
        let mut cache = MlpCache::new(&mlp, n);
        let f = |p: &[f32], x: &[f32]| {
            let mut c = MlpCache::new(&mlp, n);
            mlp.forward(p, &mut c, x, n);
            project(&wy, c.output(n))
        };
        mlp.forward(&p, &mut cache, &x, n);
        let mut g = vec![0.0; p.len()];
        let mut dx = vec![0.0; x.len()];
        mlp.backward(&p, &mut g, &mut cache, &x, &wy, n, Some(&mut dx));
        let (p0, x0) = (p.clone(), x.clone());
        check_grad("res-mlp dx", &mut x, &dx, 1e-2, |x| f(&p0, x));
        check_grad("res-mlp params", &mut p, &g, 1e-2, |p| f(p, &x0));
    }

    #[test]
    fn a_zero_output_layer_gives_zero() {
        let shape = MlpShape { inp: 4, width: 8, blocks: 1, out: 2 };
        let mut b = LayoutBuilder::new();
        let mlp = ResMlp::build(&mut b, "m", shape, 0.0);
        let layout = b.finish();
        let mut p = vec![0.0; layout.len()];
        layout.init(&mut p, &mut rand_pcg::Pcg64::seed_from_u64(1), |_| true);
        let mut c = MlpCache::new(&mlp, 3);
        mlp.forward(&p, &mut c, &randn(12, 1.0, 2), 3);
        assert!(c.output(3).iter().all(|&v| v == 0.0));
    }
}
