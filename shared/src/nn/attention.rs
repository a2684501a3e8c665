//! Multi-head scaled dot-product attention — self (full or causal) and cross — for the
//! teacher-forced training pass and the one-query-per-step KV-cache decode.
//!
//! Sequences are tiny (5 encoder tokens, at most k + 1 = 17 decoder tokens), so a per-sequence
//! matmul would be all overhead. Instead the kernels put **samples in SIMD lanes**: buffers
//! are feature-major with token-major rows (see [`super::ops`]), so feature `c` of token `t`
//! for samples `b .. b+16` is one contiguous run of 16 floats. For each (head, query token) and
//! each block of 16 samples, the scores against the ≤ 32 keys, the softmax and the weighted sum
//! are plain vertical vector arithmetic — no transposes, no horizontal reductions.
//!
//! Addressing (feature stride `ld`, `n` samples per token, `n` a multiple of [`LANES`]):
//! - queries `q[c·ldq + i·n + b]`, `i < tq`;
//! - keys / values `k[c·ldkv + j·n + b]`, `j < tk` (the KV cache reserves more tokens than
//!   `tk`; only the first `tk` are read);
//! - output `y[c·ldy + i·n + b]`;
//! - probabilities `att[((h·tq + i)·tk + j)·n + b]`.
//!
//! For self-attention `q`, `k`, `v` are the three `[C, N]` thirds of one `[3C, N]` QKV buffer,
//! for cross-attention `q` is `[C, N_dec]` and `k`, `v` the halves of a `[2C, N_enc]` buffer.

// The lane loops index several fixed-size arrays in lockstep; iterator zips would hide that.
#![allow(clippy::needless_range_loop)]

use super::simd::{exp_fast, load, load_mut, simd_fn};

/// Samples per SIMD block; the sample count of every call must be a multiple of it (the model
/// pads batches).
pub const LANES: usize = super::simd::LANES;

/// Most keys one query can see (`max(ENC_TOKENS, MAX_CHUNK_LEN + 1)`, rounded up).
pub const MAX_KEYS: usize = 32;

/// Geometry of one attention call.
#[derive(Clone, Copy, Debug)]
pub struct AttnDims {
    /// Samples per token (a multiple of [`LANES`]).
    pub n: usize,
    /// Query tokens.
    pub tq: usize,
    /// Key tokens.
    pub tk: usize,
    /// Heads.
    pub heads: usize,
    /// Width of one head.
    pub dh: usize,
    /// Query `i` sees keys `0..=i` only (requires `tq == tk`).
    pub causal: bool,
}

impl AttnDims {
    fn visible(&self, i: usize) -> usize {
        if self.causal {
            i + 1
        } else {
            self.tk
        }
    }
    /// Multiply-adds of the forward per sample (scores + weighted sum), exact for causal.
    pub fn macs_per_sample(&self) -> usize {
        let pairs: usize = (0..self.tq).map(|i| self.visible(i)).sum();
        2 * self.heads * pairs * self.dh
    }
}

simd_fn! {
    /// `y = softmax(q·kᵀ/√dh [+ causal mask]) · v` for every sample, head and query. If `att`
    /// is not empty it receives the probabilities (zeros where masked) for the backward.
    pub fn attention_forward(
        y: &mut [f32], // [C, ldy]
        ldy: usize,
        q: &[f32], // [C, ldq]
        ldq: usize,
        k: &[f32], // [C, ldkv]
        v: &[f32], // [C, ldkv]
        ldkv: usize,
        att: &mut [f32], // [heads, tq, tk, n] or empty
        d: AttnDims,
    ) {
        let (n, dh) = (d.n, d.dh);
        debug_assert!(n % LANES == 0 && d.tk <= MAX_KEYS);
        let scale = 1.0 / (dh as f32).sqrt();
        let mut s = [[0.0f32; LANES]; MAX_KEYS];
        for h in 0..d.heads {
            for i in 0..d.tq {
                let jn = d.visible(i);
                for b in (0..n).step_by(LANES) {
                    // Scores: s[j] = Σ_e q_e·k_je (scaled in the softmax), lanes = samples;
                    // j outer so the accumulator stays in a register.
                    for (j, sj) in s[..jn].iter_mut().enumerate() {
                        let mut acc = [0.0f32; LANES];
                        for e in h * dh..(h + 1) * dh {
                            let (qe, ke) = (load(q, e * ldq + i * n + b), load(k, e * ldkv + j * n + b));
                            for l in 0..LANES {
                                acc[l] += qe[l] * ke[l];
                            }
                        }
                        *sj = acc;
                    }
                    // Softmax over j, per lane.
                    let mut mx = [f32::NEG_INFINITY; LANES];
                    for sj in &s[..jn] {
                        for l in 0..LANES {
                            mx[l] = mx[l].max(sj[l]);
                        }
                    }
                    let mut z = [0.0f32; LANES];
                    for sj in &mut s[..jn] {
                        for l in 0..LANES {
                            sj[l] = exp_fast((sj[l] - mx[l]) * scale);
                            z[l] += sj[l];
                        }
                    }
                    for l in 0..LANES {
                        z[l] = 1.0 / z[l];
                    }
                    for sj in &mut s[..jn] {
                        for l in 0..LANES {
                            sj[l] *= z[l];
                        }
                    }
                    // y_i = Σ_j p_j v_j.
                    for e in h * dh..(h + 1) * dh {
                        let mut acc = [0.0f32; LANES];
                        for (j, pj) in s[..jn].iter().enumerate() {
                            let ve = load(v, e * ldkv + j * n + b);
                            for l in 0..LANES {
                                acc[l] += pj[l] * ve[l];
                            }
                        }
                        *load_mut(y, e * ldy + i * n + b) = acc;
                    }
                    if !att.is_empty() {
                        for j in 0..d.tk {
                            let p = if j < jn { s[j] } else { [0.0; LANES] };
                            *load_mut(att, ((h * d.tq + i) * d.tk + j) * n + b) = p;
                        }
                    }
                }
            }
        }
    }
}

simd_fn! {
    /// Backward of [`attention_forward`] from the cached probabilities `att` and the forward's
    /// inputs. With `p = att` and `dp_j = dy·v_j`: `dv_j = Σ_i p_ij dy_i`,
    /// `ds_ij = p_ij (dp_ij − Σ_j' p_ij' dp_ij') / √dh`, `dq_i = Σ_j ds_ij k_j`,
    /// `dk_j = Σ_i ds_ij q_i`. Replaces the first `tk` key tokens of `dk`, `dv` and all of `dq`
    /// (`dq` has `q`'s layout, `dk`/`dv` have `k`'s).
    pub fn attention_backward(
        dq: &mut [f32],
        dk: &mut [f32],
        dv: &mut [f32],
        dy: &[f32], // [C, ldy]
        ldy: usize,
        q: &[f32],
        ldq: usize,
        k: &[f32],
        v: &[f32],
        ldkv: usize,
        att: &[f32], // [heads, tq, tk, n]
        d: AttnDims,
    ) {
        let (n, dh) = (d.n, d.dh);
        debug_assert!(n % LANES == 0 && d.tk <= MAX_KEYS);
        let scale = 1.0 / (dh as f32).sqrt();
        let c = d.heads * dh;
        for e in 0..c {
            for j in 0..d.tk {
                dk[e * ldkv + j * n..e * ldkv + (j + 1) * n].fill(0.0);
                dv[e * ldkv + j * n..e * ldkv + (j + 1) * n].fill(0.0);
            }
        }
        let mut p = [[0.0f32; LANES]; MAX_KEYS];
        let mut ds = [[0.0f32; LANES]; MAX_KEYS];
        for h in 0..d.heads {
            for i in 0..d.tq {
                let jn = d.visible(i);
                for b in (0..n).step_by(LANES) {
                    for (j, pj) in p[..jn].iter_mut().enumerate() {
                        *pj = *load(att, ((h * d.tq + i) * d.tk + j) * n + b);
                    }
                    // dp_j = Σ_e dy_e·v_je (into ds), dv_je += p_j·dy_e; j outer so dp_j and
                    // p_j stay in registers.
                    for j in 0..jn {
                        let (pj, mut acc) = (p[j], [0.0f32; LANES]);
                        for e in h * dh..(h + 1) * dh {
                            let (dye, ve) = (load(dy, e * ldy + i * n + b), load(v, e * ldkv + j * n + b));
                            for l in 0..LANES {
                                acc[l] += dye[l] * ve[l];
                            }
                            let dve = load_mut(dv, e * ldkv + j * n + b);
                            for l in 0..LANES {
                                dve[l] += pj[l] * dye[l];
                            }
                        }
                        ds[j] = acc;
                    }
                    // ds_j = p_j (dp_j − Σ p·dp) / √dh.
                    let mut sp = [0.0f32; LANES];
                    for j in 0..jn {
                        for l in 0..LANES {
                            sp[l] += p[j][l] * ds[j][l];
                        }
                    }
                    for j in 0..jn {
                        for l in 0..LANES {
                            ds[j][l] = p[j][l] * (ds[j][l] - sp[l]) * scale;
                        }
                    }
                    // dq_e = Σ_j ds_j k_je, dk_je += ds_j q_e.
                    for e in h * dh..(h + 1) * dh {
                        let qe = *load(q, e * ldq + i * n + b);
                        let mut acc = [0.0f32; LANES];
                        for j in 0..jn {
                            let ke = load(k, e * ldkv + j * n + b);
                            for l in 0..LANES {
                                acc[l] += ds[j][l] * ke[l];
                            }
                            let dke = load_mut(dk, e * ldkv + j * n + b);
                            for l in 0..LANES {
                                dke[l] += ds[j][l] * qe[l];
                            }
                        }
                        *load_mut(dq, e * ldq + i * n + b) = acc;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::gradcheck::{check_grad, project, randn};

    /// Self-attention through a `[3C, N]` QKV buffer, full and causal.
    #[test]
    fn self_attention_gradients() {
        for causal in [false, true] {
            let (n, t, heads, dh) = (16, 4, 2, 3);
            let (c, nn) = (heads * dh, n * t);
            let d = AttnDims { n, tq: t, tk: t, heads, dh, causal };
            let mut qkv = randn(3 * c * nn, 1.0, 20);
            let wy = randn(c * nn, 1.0, 21);
            let f = |qkv: &[f32]| {
                let mut y = vec![0.0; c * nn];
                let (q, kv) = qkv.split_at(c * nn);
                attention_forward(&mut y, nn, q, nn, kv, &kv[c * nn..], nn, &mut [], d);
                project(&wy, &y)
            };
            let mut y = vec![0.0; c * nn];
            let mut att = vec![0.0; heads * t * t * n];
            {
                let (q, kv) = qkv.split_at(c * nn);
                attention_forward(&mut y, nn, q, nn, kv, &kv[c * nn..], nn, &mut att, d);
            }
            let mut g = vec![f32::NAN; qkv.len()];
            {
                let (dq, dkv) = g.split_at_mut(c * nn);
                let (dk, dv) = dkv.split_at_mut(c * nn);
                let (q, kv) = qkv.split_at(c * nn);
                attention_backward(dq, dk, dv, &wy, nn, q, nn, kv, &kv[c * nn..], nn, &att, d);
            }
            let what = if causal { "causal self-attention" } else { "self-attention" };
            check_grad(what, &mut qkv, &g, 1e-2, f);
        }
    }

    /// Cross-attention with separate q and kv buffers, and a key buffer with more tokens than
    /// the call reads (as the KV cache).
    #[test]
    fn cross_attention_gradients() {
        let (n, tq, tk, kv_tokens, heads, dh) = (32, 2, 5, 6, 2, 4);
        let c = heads * dh;
        let (nq, nk) = (n * tq, n * kv_tokens);
        let d = AttnDims { n, tq, tk, heads, dh, causal: false };
        let mut q = randn(c * nq, 1.0, 22);
        let mut kv = randn(2 * c * nk, 1.0, 23);
        let wy = randn(c * nq, 1.0, 24);
        let f = |q: &[f32], kv: &[f32]| {
            let mut y = vec![0.0; c * nq];
            attention_forward(&mut y, nq, q, nq, kv, &kv[c * nk..], nk, &mut [], d);
            project(&wy, &y)
        };
        let mut y = vec![0.0; c * nq];
        let mut att = vec![0.0; heads * tq * tk * n];
        attention_forward(&mut y, nq, &q, nq, &kv, &kv[c * nk..], nk, &mut att, d);
        let (mut dq, mut dkv) = (vec![f32::NAN; q.len()], vec![0.0; kv.len()]);
        {
            let (dk, dv) = dkv.split_at_mut(c * nk);
            attention_backward(&mut dq, dk, dv, &wy, nq, &q, nq, &kv, &kv[c * nk..], nk, &att, d);
        }
        let (q0, kv0) = (q.clone(), kv.clone());
        check_grad("cross-attention dq", &mut q, &dq, 1e-2, |q| f(q, &kv0));
        // The key token beyond tk is never read: finite differences there are 0, and so is the
        // (untouched, zero-initialised) gradient, so the whole buffer can be checked.
        check_grad("cross-attention dkv", &mut kv, &dkv, 1e-2, |kv| f(&q0, kv));
    }

    /// Probabilities sum to one per lane and the causal ones vanish above the diagonal.
    #[test]
    fn causal_probabilities() {
        let (n, t, heads, dh) = (16, 5, 1, 4);
        let (c, nn) = (heads * dh, n * t);
        let d = AttnDims { n, tq: t, tk: t, heads, dh, causal: true };
        let qkv = randn(3 * c * nn, 1.0, 25);
        let mut y = vec![0.0; c * nn];
        let mut att = vec![0.0; t * t * n];
        let (q, kv) = qkv.split_at(c * nn);
        attention_forward(&mut y, nn, q, nn, kv, &kv[c * nn..], nn, &mut att, d);
        for i in 0..t {
            for b in 0..n {
                let p: Vec<f32> = (0..t).map(|j| att[(i * t + j) * n + b]).collect();
                assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-6);
                assert!(p[i + 1..].iter().all(|&x| x == 0.0));
            }
        }
    }
}
