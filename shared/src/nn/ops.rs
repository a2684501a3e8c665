//! Dense ops as `*_forward` / `*_backward` pairs, and the parameter handles ([`Linear`],
//! [`LayerNorm`]) that apply them to tensors of the parameter slab.
//!
//! Conventions (all ops):
//! - Activations are row-major `[N, C]`: N rows (tokens), C contiguous features, row stride `ld`
//!   (`ld ≥ C`; a stride larger than C views every E-th token of an `[N·E, C]` buffer). In faer's
//!   column-major terms this is a `C × N` matrix with column stride `ld`, so a linear layer
//!   `y = x·Wᵀ + b` is the product `Y(out×N) = W(out×in) · X(in×N)`.
//! - Weights are PyTorch-shaped `[out, in]`, row-major.
//! - Forwards cache nothing themselves; the caller keeps the buffers a backward reads (named in
//!   each backward's doc).
//! - Backwards accumulate (`+=`) into parameter gradients, and either replace or accumulate
//!   into input gradients, as each doc says.

use std::ops::Range;

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use super::simd::{add_assign, simd_fn, sum};

/// Row-major `[rows, cols]` with row stride `ld`, as faer's column-major `cols × rows`.
fn view(s: &[f32], rows: usize, cols: usize, ld: usize) -> MatRef<'_, f32> {
    if rows == 0 {
        return MatRef::from_column_major_slice(&[], cols, 0);
    }
    MatRef::from_column_major_slice_with_stride(s, cols, rows, ld)
}

fn view_mut(s: &mut [f32], rows: usize, cols: usize, ld: usize) -> MatMut<'_, f32> {
    if rows == 0 {
        return MatMut::from_column_major_slice_mut(&mut [], cols, 0);
    }
    MatMut::from_column_major_slice_with_stride_mut(s, cols, rows, ld)
}

// ---------------------------------------------------------------------------------------------
// linear: y[N, out] = x[N, in] · w[out, in]ᵀ + b[out]
// ---------------------------------------------------------------------------------------------

/// `y (=|+=) x · wᵀ + b`. `accum` adds into `y` (residual connections) instead of replacing it.
/// One faer matmul over all N rows (`Par::Seq`: policy-sized products lose to rayon overhead).
pub fn linear_forward(
    y: &mut [f32], // [N, out], row stride ldy
    ldy: usize,
    x: &[f32], // [N, in], row stride ldx
    ldx: usize,
    w: &[f32],         // [out, in]
    b: Option<&[f32]>, // [out]
    n: usize,
    inp: usize,
    out: usize,
    accum: bool,
) {
    let beta = if accum { Accum::Add } else { Accum::Replace };
    matmul(
        view_mut(y, n, out, ldy),
        beta,
        MatRef::from_row_major_slice(w, out, inp),
        view(x, n, inp, ldx),
        1.0f32,
        Par::Seq,
    );
    if let Some(b) = b {
        add_bias(y, ldy, b, n);
    }
}

simd_fn! {
    /// `y[r, :] += b` for each of the `n` rows (row stride `ld`).
    pub fn add_bias(y: &mut [f32], ld: usize, b: &[f32], n: usize) {
        for r in 0..n {
            add_assign(&mut y[r * ld..r * ld + b.len()], b);
        }
    }
}

simd_fn! {
    /// `db += Σ_rows dy[r, :]` over `n` rows of stride `ld`.
    pub fn bias_grad(db: &mut [f32], dy: &[f32], ld: usize, n: usize) {
        for r in 0..n {
            add_assign(db, &dy[r * ld..r * ld + db.len()]);
        }
    }
}

/// Backward of [`linear_forward`], given `dy` and the forward's input `x`:
/// `dw += dyᵀ·x`, `db += Σ_rows dy`, and, if asked, `dx (=|+=) dy·w` (`dx.2` = accumulate).
pub fn linear_backward(
    dx: Option<(&mut [f32], usize, bool)>, // [N, in], row stride, accumulate?
    dw: &mut [f32],                        // [out, in]
    db: Option<&mut [f32]>,                // [out]
    dy: &[f32],                            // [N, out], row stride ldy
    ldy: usize,
    x: &[f32], // [N, in], row stride ldx
    ldx: usize,
    w: &[f32], // [out, in]
    n: usize,
    inp: usize,
    out: usize,
) {
    let dyv = view(dy, n, out, ldy);
    if let Some((dx, lddx, accum)) = dx {
        let beta = if accum { Accum::Add } else { Accum::Replace };
        // dX(in×N) = Wᵀ(in×out) · dY(out×N)
        matmul(
            view_mut(dx, n, inp, lddx),
            beta,
            MatRef::from_row_major_slice(w, out, inp).transpose(),
            dyv,
            1.0f32,
            Par::Seq,
        );
    }
    // dW(out×in) += dY(out×N) · Xᵀ(N×in)
    matmul(
        MatMut::from_row_major_slice_mut(dw, out, inp),
        Accum::Add,
        dyv,
        view(x, n, inp, ldx).transpose(),
        1.0f32,
        Par::Seq,
    );
    if let Some(db) = db {
        bias_grad(db, dy, ldy, n);
    }
}

// ---------------------------------------------------------------------------------------------
// layernorm over the last dim C: y = (x − mean)·rstd·w + b
// ---------------------------------------------------------------------------------------------

simd_fn! {
    /// LayerNorm of each row of `x [N, C]`. Caches `mean [N]` and `rstd [N]` (1/sqrt(var+eps),
    /// biased variance, as PyTorch) for the backward.
    pub fn layernorm_forward(
        y: &mut [f32],    // [N, C]
        x: &[f32],        // [N, C]
        w: &[f32],        // [C]
        b: &[f32],        // [C]
        mean: &mut [f32], // [N]
        rstd: &mut [f32], // [N]
        n: usize,
        c: usize,
        eps: f32,
    ) {
        let inv_c = 1.0 / c as f32;
        for r in 0..n {
            let xr = &x[r * c..(r + 1) * c];
            let m = sum(xr) * inv_c;
            let yr = &mut y[r * c..(r + 1) * c];
            for i in 0..c {
                yr[i] = xr[i] - m;
            }
            let var = super::simd::dot(yr, yr) * inv_c;
            let s = 1.0 / (var + eps).sqrt();
            for i in 0..c {
                yr[i] = yr[i] * s * w[i] + b[i];
            }
            mean[r] = m;
            rstd[r] = s;
        }
    }
}

simd_fn! {
    /// Backward of [`layernorm_forward`] from its input `x` and cached `mean`, `rstd`:
    /// `dx += rstd·(dŷ − mean(dŷ) − x̂·mean(dŷ·x̂))` with `dŷ = dy·w`, `dw += Σ dy·x̂`, `db += Σ dy`.
    pub fn layernorm_backward(
        dx: &mut [f32], // [N, C], accumulated
        dw: &mut [f32], // [C]
        db: &mut [f32], // [C]
        dy: &[f32],     // [N, C]
        x: &[f32],      // [N, C]
        w: &[f32],      // [C]
        mean: &[f32],   // [N]
        rstd: &[f32],   // [N]
        n: usize,
        c: usize,
    ) {
        let inv_c = 1.0 / c as f32;
        let mut xhat = [0.0f32; MAX_LN_DIM];
        let mut dxhat = [0.0f32; MAX_LN_DIM];
        let (xhat, dxhat) = (&mut xhat[..c], &mut dxhat[..c]);
        for r in 0..n {
            let (xr, dyr) = (&x[r * c..(r + 1) * c], &dy[r * c..(r + 1) * c]);
            let (m, s) = (mean[r], rstd[r]);
            for i in 0..c {
                xhat[i] = (xr[i] - m) * s;
                dxhat[i] = dyr[i] * w[i];
            }
            let mean_d = sum(dxhat) * inv_c;
            let mean_dx = super::simd::dot(dxhat, xhat) * inv_c;
            let dxr = &mut dx[r * c..(r + 1) * c];
            for i in 0..c {
                dxr[i] += (dxhat[i] - mean_d - xhat[i] * mean_dx) * s;
                dw[i] += dyr[i] * xhat[i];
                db[i] += dyr[i];
            }
        }
    }
}

/// Widest LayerNorm the backward's stack scratch supports (the model config is checked
/// against it).
pub const MAX_LN_DIM: usize = 1024;

// ---------------------------------------------------------------------------------------------
// GELU, tanh approximation (PyTorch `nn.GELU(approximate="tanh")`)
// ---------------------------------------------------------------------------------------------

const SQRT_2_OVER_PI: f32 = 0.797_884_6;
const GELU_C: f32 = 0.044_715;

/// tanh as a rational function, Eigen's `generic_fast_tanh_float` (max error a few ulp against
/// `f64::tanh`, see the test). Unlike libm's `tanhf` it inlines and vectorises.
#[inline(always)]
pub(crate) fn tanh_fast(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    let xc = x.clamp(-CLAMP, CLAMP);
    let x2 = xc * xc;
    let p = ((((((-2.760_768_5e-16f32 * x2 + 2.000_188e-13) * x2 - 8.604_672e-11) * x2
        + 5.122_297e-8)
        * x2
        + 1.485_722_4e-5)
        * x2
        + 6.372_619_3e-4)
        * x2
        + 4.893_524_6e-3)
        * xc;
    let q = ((1.198_258_4e-6f32 * x2 + 1.185_347e-4) * x2 + 2.268_434_6e-3) * x2 + 4.893_525e-3;
    if x.abs() < 4e-4 {
        x
    } else {
        p / q
    }
}

#[inline(always)]
fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + tanh_fast(SQRT_2_OVER_PI * (x + GELU_C * x * x * x)))
}

#[inline(always)]
fn gelu_grad(x: f32) -> f32 {
    let t = tanh_fast(SQRT_2_OVER_PI * (x + GELU_C * x * x * x));
    0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * SQRT_2_OVER_PI * (1.0 + 3.0 * GELU_C * x * x)
}

simd_fn! {
    /// `y = gelu(x)` elementwise.
    pub fn gelu_forward(y: &mut [f32], x: &[f32]) {
        for (y, &x) in y.iter_mut().zip(x) {
            *y = gelu(x);
        }
    }
}

simd_fn! {
    /// `x = gelu(x)` in place (inference: the pre-activation is not needed afterwards).
    pub fn gelu_inplace(x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = gelu(*v);
        }
    }
}

simd_fn! {
    /// Backward of [`gelu_forward`] from its input `x`: `d = d · gelu'(x)`, in place (the
    /// gradient with respect to the output becomes the gradient with respect to the input).
    pub fn gelu_backward(d: &mut [f32], x: &[f32]) {
        for (d, &x) in d.iter_mut().zip(x) {
            *d *= gelu_grad(x);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Parameter handles: where a layer's tensors sit in the flat slab
// ---------------------------------------------------------------------------------------------

/// Two disjoint mutable ranges of one slice.
pub(crate) fn two_mut(s: &mut [f32], a: Range<usize>, b: Range<usize>) -> (&mut [f32], &mut [f32]) {
    assert!(
        a.end <= b.start || b.end <= a.start,
        "overlapping ranges {a:?} and {b:?}"
    );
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
pub(crate) struct Linear {
    pub w: usize,
    pub b: Option<usize>,
    pub inp: usize,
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
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        p: &[f32],
        y: &mut [f32],
        ldy: usize,
        x: &[f32],
        ldx: usize,
        n: usize,
        accum: bool,
    ) {
        let b = self.b_range().map(|r| &p[r]);
        linear_forward(
            y,
            ldy,
            x,
            ldx,
            &p[self.w_range()],
            b,
            n,
            self.inp,
            self.out,
            accum,
        );
    }

    /// [`linear_backward`], accumulating this layer's gradients into `g` (same layout as `p`).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        p: &[f32],
        g: &mut [f32],
        dx: Option<(&mut [f32], usize, bool)>,
        dy: &[f32],
        ldy: usize,
        x: &[f32],
        ldx: usize,
        n: usize,
    ) {
        let w = &p[self.w_range()];
        match self.b_range() {
            Some(br) => {
                let (dw, db) = two_mut(g, self.w_range(), br);
                linear_backward(dx, dw, Some(db), dy, ldy, x, ldx, w, n, self.inp, self.out);
            }
            None => linear_backward(
                dx,
                &mut g[self.w_range()],
                None,
                dy,
                ldy,
                x,
                ldx,
                w,
                n,
                self.inp,
                self.out,
            ),
        }
    }
}

/// A LayerNorm: weight `[dim]` at `w`, bias `[dim]` at `b`.
#[derive(Clone, Debug)]
pub(crate) struct LayerNorm {
    pub w: usize,
    pub b: usize,
    pub dim: usize,
    pub eps: f32,
}

impl LayerNorm {
    /// [`layernorm_forward`] over `n` contiguous rows.
    pub fn forward(
        &self,
        p: &[f32],
        y: &mut [f32],
        x: &[f32],
        mean: &mut [f32],
        rstd: &mut [f32],
        n: usize,
    ) {
        let c = self.dim;
        layernorm_forward(
            y,
            x,
            &p[self.w..self.w + c],
            &p[self.b..self.b + c],
            mean,
            rstd,
            n,
            c,
            self.eps,
        );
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
        n: usize,
    ) {
        let c = self.dim;
        let (dw, db) = two_mut(g, self.w..self.w + c, self.b..self.b + c);
        layernorm_backward(dx, dw, db, dy, x, &p[self.w..self.w + c], mean, rstd, n, c);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testutil::{check_grad, project, randn};

    #[test]
    fn tanh_fast_matches_f64() {
        let mut worst = 0.0f64;
        for i in -200_000..=200_000 {
            let x = i as f32 * 1e-4;
            let e = (tanh_fast(x) as f64 - (x as f64).tanh()).abs();
            worst = worst.max(e);
        }
        assert!(worst < 5e-7, "max |tanh_fast − tanh| = {worst:e}");
        assert_eq!(tanh_fast(50.0), 1.0);
        assert_eq!(tanh_fast(-50.0), -1.0);
    }

    #[test]
    fn linear_gradients() {
        // Strided rows on both sides: every 3rd row of x, every 2nd row of y.
        let (n, inp, out, ldx, ldy) = (5, 4, 3, 3 * 4, 2 * 3);
        let mut x = randn(n * ldx, 1.0, 1);
        let mut w = randn(out * inp, 0.5, 2);
        let mut b = randn(out, 0.5, 3);
        let wy = randn(n * ldy, 1.0, 4);
        let fwd = |x: &[f32], w: &[f32], b: &[f32]| {
            let mut y = vec![0.0; n * ldy];
            linear_forward(&mut y, ldy, x, ldx, w, Some(b), n, inp, out, false);
            // Only the rows the op writes carry weight.
            (0..n)
                .map(|r| project(&wy[r * ldy..r * ldy + out], &y[r * ldy..r * ldy + out]))
                .sum::<f64>()
        };
        let mut dx = vec![0.0; n * ldx];
        let (mut dw, mut db) = (vec![0.0; out * inp], vec![0.0; out]);
        linear_backward(
            Some((&mut dx, ldx, false)),
            &mut dw,
            Some(&mut db),
            &wy,
            ldy,
            &x,
            ldx,
            &w,
            n,
            inp,
            out,
        );
        let (w0, b0, x0) = (w.clone(), b.clone(), x.clone());
        check_grad("linear dx", &mut x, &dx, 1e-2, |x| fwd(x, &w0, &b0));
        check_grad("linear dw", &mut w, &dw, 1e-2, |w| fwd(&x0, w, &b0));
        check_grad("linear db", &mut b, &db, 1e-2, |b| fwd(&x0, &w0, b));
    }

    #[test]
    fn linear_accumulates() {
        let (n, inp, out) = (3, 2, 2);
        let x = randn(n * inp, 1.0, 5);
        let w = randn(out * inp, 1.0, 6);
        let mut y1 = vec![0.0; n * out];
        linear_forward(&mut y1, out, &x, inp, &w, None, n, inp, out, false);
        let mut y2 = vec![1.0; n * out];
        linear_forward(&mut y2, out, &x, inp, &w, None, n, inp, out, true);
        for (a, b) in y1.iter().zip(&y2) {
            assert!((a + 1.0 - b).abs() < 1e-6);
        }
    }

    #[test]
    fn layernorm_gradients() {
        let (n, c) = (4, 24);
        let mut x = randn(n * c, 1.5, 7);
        for (i, v) in x.iter_mut().enumerate() {
            *v += (i / c) as f32; // different mean per row
        }
        let mut w = randn(c, 0.5, 8).iter().map(|v| v + 1.0).collect::<Vec<_>>();
        let mut b = randn(c, 0.5, 9);
        let wy = randn(n * c, 1.0, 10);
        let fwd = |x: &[f32], w: &[f32], b: &[f32]| {
            let (mut y, mut m, mut s) = (vec![0.0; n * c], vec![0.0; n], vec![0.0; n]);
            layernorm_forward(&mut y, x, w, b, &mut m, &mut s, n, c, 1e-5);
            project(&wy, &y)
        };
        let (mut y, mut m, mut s) = (vec![0.0; n * c], vec![0.0; n], vec![0.0; n]);
        layernorm_forward(&mut y, &x, &w, &b, &mut m, &mut s, n, c, 1e-5);
        let (mut dx, mut dw, mut db) = (vec![0.0; n * c], vec![0.0; c], vec![0.0; c]);
        layernorm_backward(&mut dx, &mut dw, &mut db, &wy, &x, &w, &m, &s, n, c);
        let (w0, b0, x0) = (w.clone(), b.clone(), x.clone());
        check_grad("layernorm dx", &mut x, &dx, 1e-2, |x| fwd(x, &w0, &b0));
        check_grad("layernorm dw", &mut w, &dw, 1e-2, |w| fwd(&x0, w, &b0));
        check_grad("layernorm db", &mut b, &db, 1e-2, |b| fwd(&x0, &w0, b));
    }

    #[test]
    fn gelu_gradient_and_reference_values() {
        let mut x = randn(64, 2.0, 11);
        let wy = randn(64, 1.0, 12);
        let fwd = |x: &[f32]| {
            let mut y = vec![0.0; x.len()];
            gelu_forward(&mut y, x);
            project(&wy, &y)
        };
        let mut d = wy.clone();
        gelu_backward(&mut d, &x);
        check_grad("gelu", &mut x, &d, 1e-2, fwd);
        // torch.nn.functional.gelu(torch.tensor([-3., -1., 0.5, 2.]), approximate="tanh")
        let mut y = [0.0f32; 4];
        gelu_forward(&mut y, &[-3.0, -1.0, 0.5, 2.0]);
        for (a, b) in y
            .iter()
            .zip([-0.003_637_392_6f32, -0.158_808, 0.345_714, 1.954_598])
        {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        let mut z = [-3.0f32, -1.0, 0.5, 2.0];
        gelu_inplace(&mut z);
        assert_eq!(z, y);
    }
}
