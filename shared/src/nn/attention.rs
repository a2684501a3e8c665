//! Multi-head scaled dot-product attention: self (full or causal) and cross, for the
//! teacher-forced training pass and for the one-query-per-step KV-cache decode.
//!
//! Sequences here are tiny (5 encoder tokens, at most k + 1 = 17 decoder tokens), so the
//! kernels are hand-written loops per (sequence, head, query) rather than batched matmuls: the
//! scores of one query fit in a stack array and the head dimension (16–32) is one or two SIMD
//! registers. The projections around attention (QKV, output) are the big matmuls, done by
//! [`super::ops::Linear`] over all tokens at once.
//!
//! Buffers are row-major rows of width C = heads · dh, in three roles:
//! - queries: row `b·tq + i` of `q` (row stride `ldq`), head `h` at columns `h·dh..(h+1)·dh`;
//! - keys / values: row `b·kv_rows + j` of `k` / `v` (row stride `ldkv`); `kv_rows ≥ tk` lets the
//!   decode step read a KV cache that reserves room for the whole chunk;
//! - output: row `b·tq + i` of `y`, contiguous `[n·tq, C]`.
//!
//! For self-attention `q`, `k`, `v` are the three thirds of one `[N, 3C]` QKV buffer (sub-slices
//! starting at column 0, C, 2C, all with stride 3C); for cross-attention `q` is `[N, C]` and
//! `k`, `v` the halves of a `[N_enc, 2C]` KV buffer.

use super::simd::{axpy, dot, simd_fn};

/// Most keys one query can see (`max(ENC_TOKENS, MAX_CHUNK_LEN + 1)`, rounded up).
pub const MAX_KEYS: usize = 32;

/// Geometry of one attention call.
#[derive(Clone, Copy, Debug)]
pub struct AttnDims {
    /// Sequences (samples).
    pub n: usize,
    /// Queries per sequence.
    pub tq: usize,
    /// Keys per sequence.
    pub tk: usize,
    /// Rows per sequence in the key/value buffers (`≥ tk`).
    pub kv_rows: usize,
    /// Heads.
    pub heads: usize,
    /// Width of one head.
    pub dh: usize,
    /// Query `i` sees keys `0..=i` only (requires `tq == tk`).
    pub causal: bool,
}

impl AttnDims {
    fn c(&self) -> usize {
        self.heads * self.dh
    }
    fn visible(&self, i: usize) -> usize {
        if self.causal {
            i + 1
        } else {
            self.tk
        }
    }
    /// Multiply-adds of the forward (scores + weighted sum), exact for the causal case.
    pub fn macs(&self) -> usize {
        let pairs: usize = (0..self.tq).map(|i| self.visible(i)).sum();
        2 * self.n * self.heads * pairs * self.dh
    }
}

simd_fn! {
    /// `y = softmax(q·kᵀ/√dh [+ causal mask]) · v`, per sequence and head. If `att` is not empty
    /// it receives the probabilities `[n, heads, tq, tk]` (zeros where masked) for the backward.
    pub fn attention_forward(
        y: &mut [f32], // [n·tq, C]
        q: &[f32],     // rows b·tq + i, stride ldq
        ldq: usize,
        k: &[f32], // rows b·kv_rows + j, stride ldkv
        v: &[f32], // rows b·kv_rows + j, stride ldkv
        ldkv: usize,
        att: &mut [f32], // [n, heads, tq, tk] or empty
        d: AttnDims,
    ) {
        let (c, dh) = (d.c(), d.dh);
        let scale = 1.0 / (dh as f32).sqrt();
        let mut s = [0.0f32; MAX_KEYS];
        for b in 0..d.n {
            for h in 0..d.heads {
                for i in 0..d.tq {
                    let qrow = (b * d.tq + i) * ldq + h * dh;
                    let qi = &q[qrow..qrow + dh];
                    let jn = d.visible(i);
                    let mut mx = f32::NEG_INFINITY;
                    for j in 0..jn {
                        let kr = (b * d.kv_rows + j) * ldkv + h * dh;
                        s[j] = dot(qi, &k[kr..kr + dh]) * scale;
                        mx = mx.max(s[j]);
                    }
                    let mut z = 0.0;
                    for sj in &mut s[..jn] {
                        *sj = (*sj - mx).exp();
                        z += *sj;
                    }
                    let inv = 1.0 / z;
                    let yrow = (b * d.tq + i) * c + h * dh;
                    let yi = &mut y[yrow..yrow + dh];
                    yi.fill(0.0);
                    for j in 0..jn {
                        s[j] *= inv;
                        let vr = (b * d.kv_rows + j) * ldkv + h * dh;
                        axpy(yi, s[j], &v[vr..vr + dh]);
                    }
                    if !att.is_empty() {
                        let a = &mut att[((b * d.heads + h) * d.tq + i) * d.tk..][..d.tk];
                        a[..jn].copy_from_slice(&s[..jn]);
                        a[jn..].fill(0.0);
                    }
                }
            }
        }
    }
}

/// Where [`attention_backward`] writes dq, dk, dv (replacing what was there).
pub enum AttnGrad<'a> {
    /// Self-attention: one `[n·t, 3C]` buffer, `dq | dk | dv` per row (the QKV layout).
    Fused(&'a mut [f32]),
    /// Cross-attention: `dq [n·tq, C]` and `dkv [n·kv_rows, 2C]` (`dk | dv` per row).
    Split {
        /// Query gradients.
        dq: &'a mut [f32],
        /// Key | value gradients.
        dkv: &'a mut [f32],
    },
}

impl AttnGrad<'_> {
    fn zero(&mut self) {
        match self {
            AttnGrad::Fused(g) => g.fill(0.0),
            AttnGrad::Split { dkv, .. } => dkv.fill(0.0),
        }
    }
    fn q(&mut self, row: usize, col: usize, c: usize, dh: usize) -> &mut [f32] {
        match self {
            AttnGrad::Fused(g) => &mut g[row * 3 * c + col..][..dh],
            AttnGrad::Split { dq, .. } => &mut dq[row * c + col..][..dh],
        }
    }
    /// Key (`part` 0) or value (`part` 1) gradient slot.
    fn kv(&mut self, part: usize, row: usize, col: usize, c: usize, dh: usize) -> &mut [f32] {
        match self {
            AttnGrad::Fused(g) => &mut g[row * 3 * c + (1 + part) * c + col..][..dh],
            AttnGrad::Split { dkv, .. } => &mut dkv[row * 2 * c + part * c + col..][..dh],
        }
    }
}

simd_fn! {
    /// Backward of [`attention_forward`] from the cached probabilities `att` and the forward's
    /// inputs. With `p = att` and `dp_j = dy·v_j`: `dv_j = Σ_i p_ij dy_i`,
    /// `ds_ij = p_ij (dp_ij − Σ_j' p_ij' dp_ij') / √dh`, `dq_i = Σ_j ds_ij k_j`,
    /// `dk_j = Σ_i ds_ij q_i`. Replaces the contents of `g`.
    pub fn attention_backward(
        g: AttnGrad<'_>,
        dy: &[f32], // [n·tq, C]
        q: &[f32],
        ldq: usize,
        k: &[f32],
        v: &[f32],
        ldkv: usize,
        att: &[f32], // [n, heads, tq, tk]
        d: AttnDims,
    ) {
        let mut g = g;
        let (c, dh) = (d.c(), d.dh);
        let scale = 1.0 / (dh as f32).sqrt();
        g.zero();
        let mut dp = [0.0f32; MAX_KEYS];
        for b in 0..d.n {
            for h in 0..d.heads {
                for i in 0..d.tq {
                    let jn = d.visible(i);
                    let p = &att[((b * d.heads + h) * d.tq + i) * d.tk..][..jn];
                    let yrow = (b * d.tq + i) * c + h * dh;
                    let dyi = &dy[yrow..yrow + dh];
                    let mut sp = 0.0;
                    for j in 0..jn {
                        let vr = (b * d.kv_rows + j) * ldkv + h * dh;
                        dp[j] = dot(dyi, &v[vr..vr + dh]);
                        sp += p[j] * dp[j];
                        axpy(g.kv(1, b * d.kv_rows + j, h * dh, c, dh), p[j], dyi);
                    }
                    for j in 0..jn {
                        dp[j] = p[j] * (dp[j] - sp) * scale; // now ds_ij
                    }
                    let qrow = (b * d.tq + i) * ldq + h * dh;
                    let qi = &q[qrow..qrow + dh];
                    let dqi = g.q(b * d.tq + i, h * dh, c, dh);
                    dqi.fill(0.0);
                    for j in 0..jn {
                        let kr = (b * d.kv_rows + j) * ldkv + h * dh;
                        axpy(dqi, dp[j], &k[kr..kr + dh]);
                    }
                    for j in 0..jn {
                        axpy(g.kv(0, b * d.kv_rows + j, h * dh, c, dh), dp[j], qi);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testutil::{check_grad, project, randn};

    /// Self-attention through a fused QKV buffer, full and causal.
    #[test]
    fn self_attention_gradients() {
        for causal in [false, true] {
            let (n, t, heads, dh) = (2, 4, 2, 3);
            let c = heads * dh;
            let d = AttnDims {
                n,
                tq: t,
                tk: t,
                kv_rows: t,
                heads,
                dh,
                causal,
            };
            let mut qkv = randn(n * t * 3 * c, 1.0, 20);
            let wy = randn(n * t * c, 1.0, 21);
            let fwd = |qkv: &[f32]| {
                let mut y = vec![0.0; n * t * c];
                attention_forward(
                    &mut y,
                    qkv,
                    3 * c,
                    &qkv[c..],
                    &qkv[2 * c..],
                    3 * c,
                    &mut [],
                    d,
                );
                project(&wy, &y)
            };
            let mut y = vec![0.0; n * t * c];
            let mut att = vec![0.0; n * heads * t * t];
            attention_forward(
                &mut y,
                &qkv,
                3 * c,
                &qkv[c..],
                &qkv[2 * c..],
                3 * c,
                &mut att,
                d,
            );
            let mut dqkv = vec![f32::NAN; qkv.len()];
            attention_backward(
                AttnGrad::Fused(&mut dqkv),
                &wy,
                &qkv,
                3 * c,
                &qkv[c..],
                &qkv[2 * c..],
                3 * c,
                &att,
                d,
            );
            check_grad(
                if causal {
                    "causal self-attention"
                } else {
                    "self-attention"
                },
                &mut qkv,
                &dqkv,
                1e-2,
                fwd,
            );
        }
    }

    /// Cross-attention with separate q and kv buffers and a padded key buffer (kv_rows > tk).
    #[test]
    fn cross_attention_gradients() {
        let (n, tq, tk, kv_rows, heads, dh) = (3, 2, 5, 6, 2, 4);
        let c = heads * dh;
        let d = AttnDims {
            n,
            tq,
            tk,
            kv_rows,
            heads,
            dh,
            causal: false,
        };
        let mut q = randn(n * tq * c, 1.0, 22);
        let mut kv = randn(n * kv_rows * 2 * c, 1.0, 23);
        let wy = randn(n * tq * c, 1.0, 24);
        let fwd = |q: &[f32], kv: &[f32]| {
            let mut y = vec![0.0; n * tq * c];
            attention_forward(&mut y, q, c, kv, &kv[c..], 2 * c, &mut [], d);
            project(&wy, &y)
        };
        let mut y = vec![0.0; n * tq * c];
        let mut att = vec![0.0; n * heads * tq * tk];
        attention_forward(&mut y, &q, c, &kv, &kv[c..], 2 * c, &mut att, d);
        let (mut dq, mut dkv) = (vec![f32::NAN; q.len()], vec![f32::NAN; kv.len()]);
        attention_backward(
            AttnGrad::Split {
                dq: &mut dq,
                dkv: &mut dkv,
            },
            &wy,
            &q,
            c,
            &kv,
            &kv[c..],
            2 * c,
            &att,
            d,
        );
        let (q0, kv0) = (q.clone(), kv.clone());

        check_grad("cross-attention dq", &mut q, &dq, 1e-2, |q| fwd(q, &kv0));
        // The padding rows (j = tk..kv_rows) are never read: their gradient must be exactly 0.
        for b in 0..n {
            for x in &dkv[(b * kv_rows + tk) * 2 * c..(b + 1) * kv_rows * 2 * c] {
                assert_eq!(*x, 0.0);
            }
        }
        // Finite differences on the padding rows are 0 too, so the whole buffer can be checked.
        check_grad("cross-attention dkv", &mut kv, &dkv, 1e-2, |kv| {
            fwd(&q0, kv)
        });
    }

    /// Probabilities sum to one and the causal ones vanish above the diagonal.
    #[test]
    fn causal_probabilities() {
        let (n, t, heads, dh) = (1, 5, 1, 4);
        let c = heads * dh;
        let d = AttnDims {
            n,
            tq: t,
            tk: t,
            kv_rows: t,
            heads,
            dh,
            causal: true,
        };
        let qkv = randn(n * t * 3 * c, 1.0, 25);
        let mut y = vec![0.0; n * t * c];
        let mut att = vec![0.0; t * t];
        attention_forward(
            &mut y,
            &qkv,
            3 * c,
            &qkv[c..],
            &qkv[2 * c..],
            3 * c,
            &mut att,
            d,
        );
        for i in 0..t {
            let row = &att[i * t..(i + 1) * t];
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-6);
            assert!(row[i + 1..].iter().all(|&p| p == 0.0));
        }
    }
}
