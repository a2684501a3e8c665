//! Dense ops as `*_forward` / `*_backward` pairs, and the parameter handles (`Linear`,
//! `LayerNorm`) that apply them to tensors of the parameter slab.
//!
//! Layout (all activations): **feature-major** `[C, N]` — feature `c` of row `r` at `c·ld + r`,
//! rows (tokens × samples) contiguous within a feature. The model orders rows token-major,
//! `r = t·B + b` (every sample's token 0, then token 1, …), so one token of all samples is a
//! contiguous run of B rows and a per-token view is an offset with the same `ld`. This puts
//! samples in SIMD lanes: LayerNorm, attention and GELU vectorise across samples with no
//! horizontal reductions. In faer's terms a buffer is a column-major `N × C` matrix with column
//! stride `ld` ([`fm`]); the raw inputs (observations, action chunks) are sample-major
//! row-major and enter through [`sm`] views. A linear layer is `Y(N×out) = X(N×in) · Wᵀ`.
//!
//! Weights are PyTorch-shaped `[out, in]`, row-major. Forwards cache nothing themselves; the
//! caller keeps what a backward reads (named in each backward's doc). Backwards accumulate
//! (`+=`) into parameter gradients, and replace or accumulate into input gradients as each doc
//! says.

use std::ops::Range;

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use super::simd::{load, load_mut, simd_fn, LANES};

/// Feature-major view: `rows × cols` (rows contiguous), feature stride `ld`.
pub fn fm(s: &[f32], rows: usize, cols: usize, ld: usize) -> MatRef<'_, f32> {
    if rows == 0 || cols == 0 {
        return MatRef::from_column_major_slice(&[], rows, cols);
    }
    MatRef::from_column_major_slice_with_stride(s, rows, cols, ld)
}

fn fm_mut(s: &mut [f32], rows: usize, cols: usize, ld: usize) -> MatMut<'_, f32> {
    if rows == 0 || cols == 0 {
        return MatMut::from_column_major_slice_mut(&mut [], rows, cols);
    }
    MatMut::from_column_major_slice_with_stride_mut(s, rows, cols, ld)
}

/// Sample-major view: `rows × cols` with each row contiguous, row stride `ld` (observations
/// `[B, 36]`, a group of their columns, one action of `[B, k, 8]`).
pub fn sm(s: &[f32], rows: usize, cols: usize, ld: usize) -> MatRef<'_, f32> {
    if rows == 0 || cols == 0 {
        return MatRef::from_row_major_slice(&[], rows, cols);
    }
    MatRef::from_row_major_slice_with_stride(s, rows, cols, ld)
}

// ---------------------------------------------------------------------------------------------
// linear: Y[N, out] = X[N, in] · W[out, in]ᵀ + b[out]
// ---------------------------------------------------------------------------------------------

/// `y (=|+=) x · wᵀ + b` over `n` rows, `y` feature-major `[out, ldy]`. `accum` adds into `y`
/// (residual connections). One faer matmul (`Par::Seq`: policy-sized products lose to rayon
/// overhead).
pub fn linear_forward(
    y: &mut [f32], // [out, ldy] feature-major
    ldy: usize,
    x: MatRef<'_, f32>, // n × in
    w: &[f32],          // [out, in]
    b: Option<&[f32]>,  // [out]
    out: usize,
    accum: bool,
) {
    let (n, inp) = (x.nrows(), x.ncols());
    let beta = if accum { Accum::Add } else { Accum::Replace };
    matmul(fm_mut(y, n, out, ldy), beta, x, MatRef::from_row_major_slice(w, out, inp).transpose(), 1.0f32, Par::Seq);
    if let Some(b) = b {
        add_bias(y, ldy, b, n);
    }
}

simd_fn! {
    /// `y[o, r] += b[o]` for rows `r < n` of the feature-major `y` (feature stride `ld`).
    pub fn add_bias(y: &mut [f32], ld: usize, b: &[f32], n: usize) {
        for (o, &bo) in b.iter().enumerate() {
            for v in &mut y[o * ld..o * ld + n] {
                *v += bo;
            }
        }
    }
}

simd_fn! {
    /// `db[o] += Σ_{r<n} dy[o, r]` over the feature-major `dy` (feature stride `ld`).
    pub fn bias_grad(db: &mut [f32], dy: &[f32], ld: usize, n: usize) {
        // Four features at a time: four independent sums (each in `simd::sum`'s order).
        let mut o = 0;
        while o + 4 <= db.len() {
            let s = super::simd::sum4(std::array::from_fn(|u| &dy[(o + u) * ld..(o + u) * ld + n]));
            for u in 0..4 {
                db[o + u] += s[u];
            }
            o += 4;
        }
        for o in o..db.len() {
            db[o] += super::simd::sum(&dy[o * ld..o * ld + n]);
        }
    }
}

/// `y = res + x · wᵀ + b` over `n` rows (a residual connection), `y` and `res` feature-major
/// `[out, ld]`. The product goes into `y` by itself and one pass then adds `res` and `b`:
/// the same sums in the same order as copying `res` into `y`, accumulating the product and
/// adding the bias (three passes over `y` before), so the same bits.
#[allow(clippy::too_many_arguments)]
pub fn linear_forward_residual(
    y: &mut [f32], // [out, ld] feature-major
    res: &[f32],   // [out, ld] feature-major
    ld: usize,
    x: MatRef<'_, f32>, // n × in
    w: &[f32],          // [out, in]
    b: Option<&[f32]>,  // [out]
    out: usize,
) {
    linear_forward(y, ld, x, w, None, out, false);
    add_residual_bias(y, res, ld, b.unwrap_or(&[]), out, x.nrows());
}

simd_fn! {
    /// `y[o, r] = (res[o, r] + y[o, r]) + b[o]` for features `o < out` and rows `r < n` of
    /// the feature-major `y`, `res` (feature stride `ld`); an empty `b` adds no bias.
    pub fn add_residual_bias(y: &mut [f32], res: &[f32], ld: usize, b: &[f32], out: usize, n: usize) {
        for o in 0..out {
            let (yo, ro) = (&mut y[o * ld..o * ld + n], &res[o * ld..o * ld + n]);
            match b.get(o) {
                Some(&bo) => {
                    for (v, &r) in yo.iter_mut().zip(ro) {
                        *v = (r + *v) + bo;
                    }
                }
                None => {
                    for (v, &r) in yo.iter_mut().zip(ro) {
                        *v += r;
                    }
                }
            }
        }
    }
}

/// Backward of [`linear_forward`], given `dy` and the forward's input `x`:
/// `dw += dyᵀ·x`, `db += Σ_rows dy`, and, if asked, `dx (=|+=) dy·w` (feature-major, `dx.2` =
/// accumulate).
#[allow(clippy::too_many_arguments)]
pub fn linear_backward(
    dx: Option<(&mut [f32], usize, bool)>, // [in, ld] feature-major, accumulate?
    dw: &mut [f32],                        // [out, in]
    db: Option<&mut [f32]>,                // [out]
    dy: &[f32],                            // [out, ldy] feature-major
    ldy: usize,
    x: MatRef<'_, f32>, // n × in
    w: &[f32],          // [out, in]
    out: usize,
) {
    let (n, inp) = (x.nrows(), x.ncols());
    let dyv = fm(dy, n, out, ldy);
    if let Some((dx, lddx, accum)) = dx {
        let beta = if accum { Accum::Add } else { Accum::Replace };
        // dX(N×in) = dY(N×out) · W(out×in)
        matmul(fm_mut(dx, n, inp, lddx), beta, dyv, MatRef::from_row_major_slice(w, out, inp), 1.0f32, Par::Seq);
    }
    // dW(out×in) += dYᵀ(out×N) · X(N×in)
    matmul(MatMut::from_row_major_slice_mut(dw, out, inp), Accum::Add, dyv.transpose(), x, 1.0f32, Par::Seq);
    if let Some(db) = db {
        bias_grad(db, dy, ldy, n);
    }
}

// ---------------------------------------------------------------------------------------------
// layernorm over the features of each row: y = (x − mean)·rstd·w + b
// ---------------------------------------------------------------------------------------------

/// Runs `$body` for `$r0` over the rows `0..$full` (a multiple of [`LANES`]) in steps of `$wide`
/// blocks of 16 rows while they fit, then of one block, with `$g` the step's block count as a
/// constant.
macro_rules! row_blocks {
    ($full:expr, $wide:literal, |$r0:ident, $g:ident| $body:expr) => {{
        let full: usize = $full;
        let mut $r0 = 0usize;
        while $r0 + $wide * LANES <= full {
            const $g: usize = $wide;
            $body;
            $r0 += $wide * LANES;
        }
        while $r0 < full {
            const $g: usize = 1;
            $body;
            $r0 += LANES;
        }
    }};
}

/// [`layernorm_forward`] of the `R` blocks of 16 rows from `r0`: their sums side by side (each
/// row's still over the features in order), so the adds of `R` chains overlap.
#[inline(always)]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)] // blocks and lanes in lockstep
fn ln_forward_blocks<const R: usize>(
    y: &mut [f32],
    x: &[f32],
    w: &[f32],
    b: &[f32],
    mean: &mut [f32],
    rstd: &mut [f32],
    n: usize,
    c: usize,
    eps: f32,
    r0: usize,
) {
    let inv_c = 1.0 / c as f32;
    let mut m = [[0.0f32; LANES]; R];
    for f in 0..c {
        for u in 0..R {
            let xs = load(x, f * n + r0 + u * LANES);
            for l in 0..LANES {
                m[u][l] += xs[l];
            }
        }
    }
    for v in m.iter_mut().flatten() {
        *v *= inv_c;
    }
    let mut s = [[0.0f32; LANES]; R];
    for f in 0..c {
        for u in 0..R {
            let xs = load(x, f * n + r0 + u * LANES);
            for l in 0..LANES {
                let d = xs[l] - m[u][l];
                s[u][l] += d * d;
            }
        }
    }
    for v in s.iter_mut().flatten() {
        *v = 1.0 / (*v * inv_c + eps).sqrt();
    }
    for f in 0..c {
        let (wf, bf) = (w[f], b[f]);
        for u in 0..R {
            let xs = *load(x, f * n + r0 + u * LANES);
            let ys = load_mut(y, f * n + r0 + u * LANES);
            for l in 0..LANES {
                ys[l] = (xs[l] - m[u][l]) * s[u][l] * wf + bf;
            }
        }
    }
    for (u, (m, s)) in m.iter().zip(&s).enumerate() {
        *load_mut(mean, r0 + u * LANES) = *m;
        *load_mut(rstd, r0 + u * LANES) = *s;
    }
}

simd_fn! {
    /// LayerNorm of each of the `n` rows of the feature-major `x [C, n]`, across its C features.
    /// Caches `mean [n]` and `rstd [n]` (1/sqrt(var + eps), biased variance, as PyTorch) for the
    /// backward. Two passes for the variance. Rows go in blocks of 16 (the SIMD lanes), all
    /// three passes over one block before the next: a block's C features are C cache lines,
    /// in L1, and its mean and rstd stay in registers (each row's sums run over the features in
    /// order, so the numbers are those of the pass-by-pass loops).
    pub fn layernorm_forward(
        y: &mut [f32],    // [C, n]
        x: &[f32],        // [C, n]
        w: &[f32],        // [C]
        b: &[f32],        // [C]
        mean: &mut [f32], // [n]
        rstd: &mut [f32], // [n]
        n: usize,
        c: usize,
        eps: f32,
    ) {
        let inv_c = 1.0 / c as f32;
        let full = n - n % LANES;
        row_blocks!(full, 4, |r0, R| ln_forward_blocks::<R>(y, x, w, b, mean, rstd, n, c, eps, r0));
        for r in full..n {
            let mut m = 0.0f32;
            for f in 0..c {
                m += x[f * n + r];
            }
            m *= inv_c;
            let mut s = 0.0f32;
            for f in 0..c {
                let d = x[f * n + r] - m;
                s += d * d;
            }
            s = 1.0 / (s * inv_c + eps).sqrt();
            for f in 0..c {
                y[f * n + r] = (x[f * n + r] - m) * s * w[f] + b[f];
            }
            (mean[r], rstd[r]) = (m, s);
        }
    }
}

/// The per-row sums of [`layernorm_backward`] (`Σ_f dx̂`, `Σ_f dx̂·x̂`) for the `R` blocks of 16
/// rows from `r0`, side by side as in [`ln_forward_blocks`].
#[inline(always)]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)] // blocks and lanes in lockstep
fn ln_backward_sums<const R: usize>(
    sum_d: &mut [f32],
    sum_dx: &mut [f32],
    dy: &[f32],
    x: &[f32],
    w: &[f32],
    mean: &[f32],
    rstd: &[f32],
    n: usize,
    c: usize,
    r0: usize,
) {
    let ms: [[f32; LANES]; R] = std::array::from_fn(|u| *load(mean, r0 + u * LANES));
    let rs: [[f32; LANES]; R] = std::array::from_fn(|u| *load(rstd, r0 + u * LANES));
    let (mut sd, mut sx) = ([[0.0f32; LANES]; R], [[0.0f32; LANES]; R]);
    for (f, &wf) in w[..c].iter().enumerate() {
        for u in 0..R {
            let (xs, ds) = (load(x, f * n + r0 + u * LANES), load(dy, f * n + r0 + u * LANES));
            for l in 0..LANES {
                let xh = (xs[l] - ms[u][l]) * rs[u][l];
                let d = ds[l] * wf;
                sd[u][l] += d;
                sx[u][l] += d * xh;
            }
        }
    }
    for u in 0..R {
        *load_mut(sum_d, r0 + u * LANES) = sd[u];
        *load_mut(sum_dx, r0 + u * LANES) = sx[u];
    }
}

simd_fn! {
    /// Backward of [`layernorm_forward`] from its input `x` and cached `mean`, `rstd`: with
    /// `x̂ = (x − mean)·rstd` and `dx̂ = dy·w`, `dx += rstd·(dx̂ − mean_c(dx̂) − x̂·mean_c(dx̂·x̂))`,
    /// `dw += Σ_rows dy·x̂`, `db += Σ_rows dy`. `scratch` holds `2n` floats.
    ///
    /// Two passes: the per-row sums over the features, block by block of 16 rows in registers;
    /// then, feature by feature, `dx` and the weight/bias sums (16 lanes of partial sums, then a
    /// tail).
    pub fn layernorm_backward(
        dx: &mut [f32], // [C, n], accumulated
        dw: &mut [f32], // [C]
        db: &mut [f32], // [C]
        dy: &[f32],     // [C, n]
        x: &[f32],      // [C, n]
        w: &[f32],      // [C]
        mean: &[f32],   // [n]
        rstd: &[f32],   // [n]
        scratch: &mut [f32], // [2n]
        n: usize,
        c: usize,
    ) {
        let inv_c = 1.0 / c as f32;
        let (mean, rstd) = (&mean[..n], &rstd[..n]);
        let (sum_d, sum_dx) = scratch[..2 * n].split_at_mut(n);
        let full = n - n % LANES;
        row_blocks!(full, 2, |r0, R| ln_backward_sums::<R>(sum_d, sum_dx, dy, x, w, mean, rstd, n, c, r0));
        for r in full..n {
            let (mut sd, mut sx) = (0.0f32, 0.0f32);
            for f in 0..c {
                let xh = (x[f * n + r] - mean[r]) * rstd[r];
                let d = dy[f * n + r] * w[f];
                sd += d;
                sx += d * xh;
            }
            (sum_d[r], sum_dx[r]) = (sd, sx);
        }
        for f in 0..c {
            let wf = w[f];
            let (xf, dyf, dxf) = (&x[f * n..(f + 1) * n], &dy[f * n..(f + 1) * n], &mut dx[f * n..(f + 1) * n]);
            let mut gw = [0.0f32; LANES];
            let mut gb = [0.0f32; LANES];
            for r0 in (0..full).step_by(LANES) {
                let (xs, ds, ms, rs) = (load(xf, r0), load(dyf, r0), load(mean, r0), load(rstd, r0));
                let (sd, sx) = (load(sum_d, r0), load(sum_dx, r0));
                let dxs = load_mut(dxf, r0);
                for l in 0..LANES {
                    let xh = (xs[l] - ms[l]) * rs[l];
                    gw[l] += ds[l] * xh;
                    gb[l] += ds[l];
                    dxs[l] += (ds[l] * wf - sd[l] * inv_c - xh * sx[l] * inv_c) * rs[l];
                }
            }
            for r in full..n {
                let xh = (xf[r] - mean[r]) * rstd[r];
                gw[0] += dyf[r] * xh;
                gb[0] += dyf[r];
                dxf[r] += (dyf[r] * wf - sum_d[r] * inv_c - xh * sum_dx[r] * inv_c) * rstd[r];
            }
            dw[f] += super::simd::sum(&gw);
            db[f] += super::simd::sum(&gb);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// GELU, tanh approximation (PyTorch `nn.GELU(approximate="tanh")`)
// ---------------------------------------------------------------------------------------------

const SQRT_2_OVER_PI: f32 = 0.797_884_6;
const GELU_C: f32 = 0.044_715;

/// tanh as a rational function, Eigen's `generic_fast_tanh_float` (max error a few ulp against
/// `f64::tanh`, see the test), its two polynomials in fused multiply-adds. Unlike libm's
/// `tanhf` it inlines and vectorises.
#[inline(always)]
pub(crate) fn tanh_fast(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    let xc = x.clamp(-CLAMP, CLAMP);
    let x2 = xc * xc;
    let mut p = -2.760_768_5e-16f32;
    for c in [2.000_188e-13, -8.604_672e-11, 5.122_297e-8, 1.485_722_4e-5, 6.372_619_3e-4, 4.893_524_6e-3] {
        p = p.mul_add(x2, c);
    }
    let mut q = 1.198_258_4e-6f32;
    for c in [1.185_347e-4, 2.268_434_6e-3, 4.893_525e-3] {
        q = q.mul_add(x2, c);
    }
    if x.abs() < 4e-4 {
        x
    } else {
        p * xc / q
    }
}

/// `√(2/π) · (v + 0.044715 v³)`, the argument of GELU's tanh, from `v` and `v²`.
#[inline(always)]
fn gelu_arg(v: f32, v2: f32) -> f32 {
    v * (SQRT_2_OVER_PI * GELU_C).mul_add(v2, SQRT_2_OVER_PI)
}

/// GELU alone: [`gelu_with_grad`]'s value (the derivative's arithmetic is dead code once
/// inlined), so that training and inference compute the same bits by construction.
#[inline(always)]
fn gelu(x: f32) -> f32 {
    gelu_with_grad(x).0
}

/// `(gelu(v), gelu'(v))` with one tanh: with `t = tanh(u)`, `gelu = v/2 · (1 + t)` and
/// `gelu' = (1 + t)/2 + v/2 · (1 − t²) · du/dv`.
#[inline(always)]
fn gelu_with_grad(v: f32) -> (f32, f32) {
    let (h, v2) = (0.5 * v, v * v);
    let t = tanh_fast(gelu_arg(v, v2));
    let du = (3.0 * SQRT_2_OVER_PI * GELU_C).mul_add(v2, SQRT_2_OVER_PI);
    let grad = (h * (-t).mul_add(t, 1.0)).mul_add(du, 0.5f32.mul_add(t, 0.5));
    (h.mul_add(t, h), grad)
}

simd_fn! {
    /// Training forward: `y = gelu(x)`, and `x` is overwritten with `gelu'(x)` — the only thing
    /// the backward needs (one tanh per element in total, none in the backward).
    pub fn gelu_forward(y: &mut [f32], x: &mut [f32]) {
        for (y, x) in y.iter_mut().zip(x.iter_mut()) {
            (*y, *x) = gelu_with_grad(*x);
        }
    }
}

simd_fn! {
    /// `x = gelu(x)` in place (inference: nothing is kept for a backward).
    pub fn gelu_inplace(x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = gelu(*v);
        }
    }
}

simd_fn! {
    /// [`gelu_inplace`] of `x + b`: `x[o, r] = gelu(x[o, r] + b[o])` over the contiguous
    /// feature-major `[out, n]` buffer (`out = b.len()`; inference: the bias of the linear layer
    /// before the GELU in the same pass, the same bits as adding it first).
    pub fn bias_gelu_inplace(x: &mut [f32], b: &[f32]) {
        let n = x.len() / b.len().max(1);
        for (xo, &bo) in x.chunks_exact_mut(n).zip(b) {
            for v in xo.iter_mut() {
                *v = gelu(*v + bo);
            }
        }
    }
}

simd_fn! {
    /// Backward of [`gelu_forward`] from the derivative it left behind: `d *= gelu'(x)`, in
    /// place (dL/d output becomes dL/d input).
    pub fn gelu_backward(d: &mut [f32], grad: &[f32]) {
        for (d, &g) in d.iter_mut().zip(grad) {
            *d *= g;
        }
    }
}

simd_fn! {
    /// [`gelu_forward`] of `x + b`: `y[o, r] = gelu(x[o, r] + b[o])`, and `x` overwritten with
    /// `gelu'(x[o, r] + b[o])`, over the contiguous feature-major `[out, n]` buffers
    /// (`out = b.len()`). The bias of the linear layer before the GELU, added in the same pass
    /// (the same bits as adding it first).
    pub fn bias_gelu_forward(y: &mut [f32], x: &mut [f32], b: &[f32]) {
        let n = x.len() / b.len().max(1);
        for ((yo, xo), &bo) in y.chunks_exact_mut(n).zip(x.chunks_exact_mut(n)).zip(b) {
            for (y, x) in yo.iter_mut().zip(xo.iter_mut()) {
                (*y, *x) = gelu_with_grad(*x + bo);
            }
        }
    }
}

simd_fn! {
    /// [`gelu_backward`] and the bias gradient of the linear layer before the GELU in one pass:
    /// `d *= gelu'(x)` over the contiguous feature-major `[out, n]` buffers
    /// (`out = db.len()`), then [`bias_grad`] of every four rows while they are in L1 (its
    /// sums are four rows at a time, so the same bits as one call over all of them).
    pub fn gelu_backward_bias_grad(d: &mut [f32], grad: &[f32], db: &mut [f32]) {
        let n = d.len() / db.len().max(1);
        if n == 0 {
            return;
        }
        for ((dc, gc), dbc) in d.chunks_mut(4 * n).zip(grad.chunks(4 * n)).zip(db.chunks_mut(4)) {
            for (d, &g) in dc.iter_mut().zip(gc) {
                *d *= g;
            }
            bias_grad(dbc, dc, n, n);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Parameter handles: where a layer's tensors sit in the flat slab
// ---------------------------------------------------------------------------------------------

/// Two disjoint mutable ranges of one slice.
pub(crate) fn two_mut(s: &mut [f32], a: Range<usize>, b: Range<usize>) -> (&mut [f32], &mut [f32]) {
    assert!(a.end <= b.start || b.end <= a.start, "overlapping ranges {a:?} and {b:?}");
    if a.start < b.start {
        let (lo, hi) = s.split_at_mut(b.start);
        (&mut lo[a], &mut hi[..b.end - b.start])
    } else {
        let (lo, hi) = s.split_at_mut(a.start);
        (&mut hi[..a.end - a.start], &mut lo[b])
    }
}

/// A linear layer: weight `[out, in]` at slab offset `w`, optional bias `[out]` at `b`.
#[derive(Clone, Debug)]
pub struct Linear {
    /// Slab offset of the weight `[out, in]`.
    pub w: usize,
    /// Slab offset of the bias `[out]`, if there is one.
    pub b: Option<usize>,
    /// Input features.
    pub inp: usize,
    /// Output features.
    pub out: usize,
}

impl Linear {
    fn w_range(&self) -> Range<usize> {
        self.w..self.w + self.out * self.inp
    }
    fn b_range(&self) -> Option<Range<usize>> {
        self.b.map(|b| b..b + self.out)
    }

    /// [`linear_forward`] with this layer's tensors from `p`.
    pub fn forward(&self, p: &[f32], y: &mut [f32], ldy: usize, x: MatRef<'_, f32>, accum: bool) {
        debug_assert_eq!(x.ncols(), self.inp);
        let b = self.b_range().map(|r| &p[r]);
        linear_forward(y, ldy, x, &p[self.w_range()], b, self.out, accum);
    }

    /// `y = res + x · wᵀ + b` ([`linear_forward_residual`]).
    pub fn forward_residual(&self, p: &[f32], y: &mut [f32], res: &[f32], ld: usize, x: MatRef<'_, f32>) {
        debug_assert_eq!(x.ncols(), self.inp);
        let b = self.b_range().map(|r| &p[r]);
        linear_forward_residual(y, res, ld, x, &p[self.w_range()], b, self.out);
    }

    /// `act = gelu(x · wᵀ + b)` over the `n = x.nrows()` rows, with `pre` (`[out, n]`) left
    /// holding `gelu'` of the pre-activation for [`backward_gelu`](Self::backward_gelu).
    pub fn forward_gelu(&self, p: &[f32], act: &mut [f32], pre: &mut [f32], x: MatRef<'_, f32>) {
        let len = self.out * x.nrows();
        linear_forward(pre, x.nrows(), x, &p[self.w_range()], None, self.out, false);
        let (act, pre) = (&mut act[..len], &mut pre[..len]);
        match self.b_range() {
            Some(r) => bias_gelu_forward(act, pre, &p[r]),
            None => gelu_forward(act, pre),
        }
    }

    /// `y = gelu(x · wᵀ + b)` into the contiguous `[out, n]` buffer `y`, keeping nothing for a
    /// backward (inference): the product, then the bias and the GELU in one pass.
    pub fn forward_gelu_inplace(&self, p: &[f32], y: &mut [f32], x: MatRef<'_, f32>) {
        let len = self.out * x.nrows();
        linear_forward(y, x.nrows(), x, &p[self.w_range()], None, self.out, false);
        match self.b_range() {
            Some(r) => bias_gelu_inplace(&mut y[..len], &p[r]),
            None => gelu_inplace(&mut y[..len]),
        }
    }

    /// Backward of [`forward_gelu`](Self::forward_gelu) from `d` = dL/d act (`[out, n]`,
    /// overwritten with dL/d pre-activation) and the `pre` it left: the GELU and the bias
    /// gradient in one pass, then [`linear_backward`].
    pub fn backward_gelu(
        &self,
        p: &[f32],
        g: &mut [f32],
        dx: Option<(&mut [f32], usize, bool)>,
        d: &mut [f32],
        pre: &[f32],
        x: MatRef<'_, f32>,
    ) {
        let n = x.nrows();
        let len = self.out * n;
        let d = &mut d[..len];
        match self.b_range() {
            Some(br) => gelu_backward_bias_grad(d, &pre[..len], &mut g[br]),
            None => gelu_backward(d, &pre[..len]),
        }
        linear_backward(dx, &mut g[self.w_range()], None, d, n, x, &p[self.w_range()], self.out);
    }

    /// [`linear_backward`], accumulating this layer's gradients into `g` (same layout as `p`).
    pub fn backward(&self, p: &[f32], g: &mut [f32], dx: Option<(&mut [f32], usize, bool)>, dy: &[f32], ldy: usize, x: MatRef<'_, f32>) {
        let w = &p[self.w_range()];
        match self.b_range() {
            Some(br) => {
                let (dw, db) = two_mut(g, self.w_range(), br);
                linear_backward(dx, dw, Some(db), dy, ldy, x, w, self.out);
            }
            None => linear_backward(dx, &mut g[self.w_range()], None, dy, ldy, x, w, self.out),
        }
    }
}

/// A LayerNorm: weight `[dim]` at `w`, bias `[dim]` at `b`.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    /// Slab offset of the weight `[dim]`.
    pub w: usize,
    /// Slab offset of the bias `[dim]`.
    pub b: usize,
    /// Features.
    pub dim: usize,
    /// Variance epsilon.
    pub eps: f32,
}

impl LayerNorm {
    /// [`layernorm_forward`] over the `n` rows of a feature-major `[dim, n]` buffer.
    pub fn forward(&self, p: &[f32], y: &mut [f32], x: &[f32], mean: &mut [f32], rstd: &mut [f32], n: usize) {
        let c = self.dim;
        layernorm_forward(y, x, &p[self.w..self.w + c], &p[self.b..self.b + c], mean, rstd, n, c, self.eps);
    }

    /// [`layernorm_backward`], accumulating into `dx` and into this layer's gradients in `g`.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        p: &[f32],
        g: &mut [f32],
        dx: &mut [f32],
        dy: &[f32],
        x: &[f32],
        mean: &[f32],
        rstd: &[f32],
        scratch: &mut [f32],
        n: usize,
    ) {
        let c = self.dim;
        let (dw, db) = two_mut(g, self.w..self.w + c, self.b..self.b + c);
        layernorm_backward(dx, dw, db, dy, x, &p[self.w..self.w + c], mean, rstd, scratch, n, c);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::gradcheck::{check_grad, project, randn};

    #[test]
    fn tanh_fast_matches_f64() {
        let mut worst = 0.0f64;
        for i in -200_000..=200_000 {
            let x = i as f32 * 1e-4;
            let e = (tanh_fast(x) as f64 - (x as f64).tanh()).abs();
            worst = worst.max(e);
        }
        assert!(worst < 5e-7, "max |tanh_fast − tanh| = {worst:e}");
        // Saturated: within an ulp of ±1 (1 − 2⁻²³ with the fused multiply-adds), never beyond.
        for x in [8.0f32, 50.0, f32::MAX] {
            let (t, m) = (tanh_fast(x), tanh_fast(-x));
            assert!((1.0 - 1.2e-7..=1.0).contains(&t) && m == -t, "tanh_fast(±{x}) = {t}, {m}");
        }
    }

    #[test]
    fn linear_gradients() {
        // Feature-major input with a padded feature stride, output with another; 6 outputs:
        // the bias gradient's group of 4 and 2 single ones.
        let (n, inp, out, ldx, ldy) = (5, 4, 6, 7, 6);
        let mut x = randn(inp * ldx, 1.0, 1);
        let mut w = randn(out * inp, 0.5, 2);
        let mut b = randn(out, 0.5, 3);
        let wy = randn(out * ldy, 1.0, 4);
        // Only the rows the op writes carry weight.
        let f = |x: &[f32], w: &[f32], b: &[f32]| {
            let mut y = vec![0.0; out * ldy];
            linear_forward(&mut y, ldy, fm(x, n, inp, ldx), w, Some(b), out, false);
            (0..out).map(|o| project(&wy[o * ldy..o * ldy + n], &y[o * ldy..o * ldy + n])).sum::<f64>()
        };
        let mut dy = vec![0.0; out * ldy];
        for o in 0..out {
            dy[o * ldy..o * ldy + n].copy_from_slice(&wy[o * ldy..o * ldy + n]);
        }
        let mut dx = vec![0.0; inp * ldx];
        let (mut dw, mut db) = (vec![0.0; out * inp], vec![0.0; out]);
        linear_backward(Some((&mut dx, ldx, false)), &mut dw, Some(&mut db), &dy, ldy, fm(&x, n, inp, ldx), &w, out);
        let (w0, b0, x0) = (w.clone(), b.clone(), x.clone());
        check_grad("linear dx", &mut x, &dx, 1e-2, |x| f(x, &w0, &b0));
        check_grad("linear dw", &mut w, &dw, 1e-2, |w| f(&x0, w, &b0));
        check_grad("linear db", &mut b, &db, 1e-2, |b| f(&x0, &w0, b));
    }

    /// A sample-major input (every 2nd group of 3 columns of a [n, 9] matrix) and
    /// accumulation into the output.
    #[test]
    fn linear_sample_major_input_and_accumulate() {
        let (n, inp, out) = (4, 3, 2);
        let x = randn(n * 9, 1.0, 5);
        let w = randn(out * inp, 1.0, 6);
        let mut y = vec![1.0; out * n];
        linear_forward(&mut y, n, sm(&x[3..], n, inp, 9), &w, None, out, true);
        for r in 0..n {
            for o in 0..out {
                let want: f32 = 1.0 + (0..inp).map(|i| w[o * inp + i] * x[r * 9 + 3 + i]).sum::<f32>();
                assert!((y[o * n + r] - want).abs() < 1e-5);
            }
        }
    }

    /// The fused passes give the bits of the passes they replace: a residual linear layer
    /// (copy, accumulate, bias), bias + GELU (training's and inference's), and GELU's backward
    /// with the bias gradient — at the model's widths and with feature counts that leave a
    /// remainder of `sum4`'s four.
    #[test]
    fn fused_passes_are_the_separate_passes_bit_for_bit() {
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for (n, inp, out) in [(448, 64, 64), (560, 128, 64), (96, 64, 128), (32, 5, 7)] {
            let ld = n + 16; // a feature stride past the rows the layer writes
            let x = randn(inp * ld, 1.0, 40);
            let (w, b) = (randn(out * inp, 0.3, 41), randn(out, 1.0, 42));
            let res = randn(out * ld, 1.0, 43);
            let xv = fm(&x, n, inp, ld);
            let mut want = res.clone();
            linear_forward(&mut want, ld, xv, &w, Some(&b), out, true);
            let mut got = vec![f32::NAN; out * ld];
            linear_forward_residual(&mut got, &res, ld, xv, &w, Some(&b), out);
            let rows = |v: &[f32]| (0..out).flat_map(|o| bits(&v[o * ld..o * ld + n])).collect::<Vec<_>>();
            assert_eq!(rows(&got), rows(&want), "residual linear, {n} rows, {inp} → {out}");

            let pre = randn(out * n, 2.0, 44);
            let (mut want_y, mut want_g) = (vec![0.0; out * n], pre.clone());
            add_bias(&mut want_g, n, &b, n);
            gelu_forward(&mut want_y, &mut want_g);
            let (mut got_y, mut got_g) = (vec![0.0; out * n], pre.clone());
            bias_gelu_forward(&mut got_y, &mut got_g, &b);
            assert_eq!((bits(&got_y), bits(&got_g)), (bits(&want_y), bits(&want_g)), "bias + GELU, {out} × {n}");
            let mut got_inf = pre.clone();
            bias_gelu_inplace(&mut got_inf, &b);
            assert_eq!(bits(&got_inf), bits(&want_y), "bias + GELU in place (inference), {out} × {n}");

            let d0 = randn(out * n, 1.0, 45);
            let (mut want_d, mut want_db) = (d0.clone(), randn(out, 1.0, 46));
            let mut got_db = want_db.clone();
            gelu_backward(&mut want_d, &want_g);
            bias_grad(&mut want_db, &want_d, n, n);
            let mut got_d = d0.clone();
            gelu_backward_bias_grad(&mut got_d, &want_g, &mut got_db);
            assert_eq!((bits(&got_d), bits(&got_db)), (bits(&want_d), bits(&want_db)), "GELU backward + bias gradient, {out} × {n}");
        }
    }

    #[test]
    fn layernorm_gradients() {
        // n = 117 rows: the forward's group of 4 blocks, 3 single blocks and a tail of 5; the
        // backward's 3 pairs of blocks, a single one and the tail.
        let (n, c) = (117, 12);
        let mut x = randn(c * n, 1.5, 7);
        for (i, v) in x.iter_mut().enumerate() {
            *v += (i % n) as f32 * 0.1; // a different mean per row
        }
        let mut w = randn(c, 0.5, 8).iter().map(|v| v + 1.0).collect::<Vec<_>>();
        let mut b = randn(c, 0.5, 9);
        let wy = randn(c * n, 1.0, 10);
        let f = |x: &[f32], w: &[f32], b: &[f32]| {
            let (mut y, mut m, mut s) = (vec![0.0; c * n], vec![0.0; n], vec![0.0; n]);
            layernorm_forward(&mut y, x, w, b, &mut m, &mut s, n, c, 1e-5);
            project(&wy, &y)
        };
        let (mut y, mut m, mut s) = (vec![0.0; c * n], vec![0.0; n], vec![0.0; n]);
        layernorm_forward(&mut y, &x, &w, &b, &mut m, &mut s, n, c, 1e-5);
        // Rows of each path against a direct computation.
        for r in [3, 50, 80, 114] {
            let row: Vec<f64> = (0..c).map(|f| x[f * n + r] as f64).collect();
            let mu = row.iter().sum::<f64>() / c as f64;
            let var = row.iter().map(|v| (v - mu) * (v - mu)).sum::<f64>() / c as f64;
            let want = (row[5] - mu) / (var + 1e-5).sqrt() * w[5] as f64 + b[5] as f64;
            assert!((y[5 * n + r] as f64 - want).abs() < 1e-5, "row {r}");
        }
        let (mut dx, mut dw, mut db) = (vec![0.0; c * n], vec![0.0; c], vec![0.0; c]);
        let mut scratch = vec![0.0; 2 * n];
        layernorm_backward(&mut dx, &mut dw, &mut db, &wy, &x, &w, &m, &s, &mut scratch, n, c);
        let (w0, b0, x0) = (w.clone(), b.clone(), x.clone());
        check_grad("layernorm dx", &mut x, &dx, 1e-2, |x| f(x, &w0, &b0));
        check_grad("layernorm dw", &mut w, &dw, 1e-2, |w| f(&x0, w, &b0));
        check_grad("layernorm db", &mut b, &db, 1e-2, |b| f(&x0, &w0, b));
    }

    #[test]
    fn gelu_gradient_and_reference_values() {
        let mut x = randn(64, 2.0, 11);
        let wy = randn(64, 1.0, 12);
        let f = |x: &[f32]| {
            let mut y = x.to_vec();
            gelu_inplace(&mut y);
            project(&wy, &y)
        };
        let (mut y, mut grad) = (vec![0.0; 64], x.clone());
        gelu_forward(&mut y, &mut grad);
        let mut d = wy.clone();
        gelu_backward(&mut d, &grad);
        check_grad("gelu", &mut x, &d, 1e-2, f);
        // torch.nn.functional.gelu(torch.tensor([-3., -1., 0.5, 2.]), approximate="tanh")
        let mut z = [-3.0f32, -1.0, 0.5, 2.0];
        let (mut y, mut g) = ([0.0f32; 4], z);
        gelu_forward(&mut y, &mut g);
        for (a, b) in y.iter().zip([-0.003_637_392_f32, -0.158_808_01, 0.345_714, 1.954_597_7]) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        gelu_inplace(&mut z);
        assert_eq!(z, y, "training and inference GELU agree bit for bit");
    }
}
