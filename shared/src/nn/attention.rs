//! Multi-head scaled dot-product attention — self (full or causal) and cross — for the
//! teacher-forced training pass and the one-query-per-step KV-cache decode.
//!
//! Sequences are tiny (5 encoder tokens, at most k + 1 = 17 decoder tokens), so a per-sequence
//! matmul would be all overhead. Instead the kernels put **samples in SIMD lanes**: buffers
//! are feature-major with token-major rows (see [`super::ops`]), so feature `c` of token `t`
//! for samples `b .. b+16` is one contiguous run of 16 floats. For each (head, query token) and
//! each block of 16 samples, the scores against the ≤ 32 keys, the softmax and the weighted sum
//! are plain vertical vector arithmetic — no transposes, no horizontal reductions — with up to
//! eight independent sums in registers at a time ([`in_groups`]), for up to three query (or key)
//! tokens side by side ([`in_tiles`]), which share each load of the other operand.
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

use super::config::{ENC_TOKENS, MAX_CHUNK_LEN};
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

/// Widest group of independent sums the kernels keep in registers at once (see [`in_groups`]).
const GROUP: usize = 8;

/// The group width for this CPU: [`GROUP`] with AVX-512 (a group's sums are 8 of the 32 zmm
/// registers), half of it below (a block of 16 lanes is two ymm registers, and 8 blocks of
/// sums took all 16 and spilled: each pass ran 3–12 % faster at 4 on Zen 3). The width does
/// not change a bit of the results (each sum keeps its order).
#[inline]
fn group_width() -> usize {
    match super::simd::level() {
        super::simd::Level::V4 => GROUP,
        _ => GROUP / 2,
    }
}

/// Most (query, key) pairs of one call: decoder self-attention at the longest chunk.
const MAX_PAIRS: usize = (MAX_CHUNK_LEN + 1) * (MAX_CHUNK_LEN + 1);
const _: () = assert!(ENC_TOKENS <= MAX_CHUNK_LEN + 1 && MAX_CHUNK_LEN < MAX_KEYS);

/// Runs `$body` for consecutive runs `[$i0, $i0 + $w)` covering `0..$len`, each at most
/// `$width` wide, with `$w` a constant — one of the listed widths, or 1 — so that a run's
/// accumulators are registers. [`in_groups`] and [`in_tiles`] are this with their widths.
macro_rules! in_runs {
    ($width:expr, $len:expr, [$($n:literal),*], |$i0:ident, $w:ident| $body:expr) => {{
        let (width, len): (usize, usize) = ($width, $len);
        let mut $i0 = 0usize;
        while $i0 < len {
            let run = (len - $i0).min(width);
            match run {
                $($n => {
                    const $w: usize = $n;
                    $body
                })*
                _ => {
                    const $w: usize = 1;
                    $body
                }
            }
            $i0 += run;
        }
    }};
}

/// Runs `$body` for consecutive groups `[$j0, $j0 + $g)` covering `0..$len`, each at most
/// `$width` (≤ [`GROUP`]) wide, with `$g` a constant so the group's accumulators are registers.
///
/// Why groups: a sum `acc += a·b` over a head's 16 features is a chain of dependent adds (4
/// cycles each); one chain at a time ran the kernels at a quarter of the adder's rate. A group
/// runs G chains side by side — G keys' scores, or G features' outputs — each still summed in
/// the same order, so the results are the same bits as one chain at a time.
macro_rules! in_groups {
    ($width:expr, $len:expr, |$j0:ident, $g:ident| $body:expr) => {
        in_runs!($width, $len, [8, 7, 6, 5, 4, 3, 2], |$j0, $g| $body)
    };
}

/// Widest tile of queries (or keys) the kernels run side by side (see [`in_tiles`]).
const TILE: usize = 3;

/// The tile width for this CPU: [`TILE`] with AVX-512, where a tile of 3 tokens × a group of
/// 8 sums is 24 of the 32 zmm registers and each load of the other operand serves all three
/// (the kernels ran 1.1–1.5× faster than one token at a time on Zen 5; a tile of 4, 2 KB of
/// accumulators, 15–20× slower: LLVM no longer kept them in registers); one token below it,
/// where a group already takes the 16 ymm registers.
#[inline]
fn tile_width() -> usize {
    match super::simd::level() {
        super::simd::Level::V4 => TILE,
        _ => 1,
    }
}

/// Runs `$body` for consecutive tiles `[$i0, $i0 + $q)` covering `0..$len`, each at most
/// `$width` (≤ [`TILE`]) wide, `$q` a constant (as [`in_groups`]).
macro_rules! in_tiles {
    ($width:expr, $len:expr, |$i0:ident, $q:ident| $body:expr) => {
        in_runs!($width, $len, [3, 2], |$i0, $q| $body)
    };
}

/// One block of 16 samples of one head: where its rows sit. Feature `e` of token `t` of the
/// block is at `e·ld + t·n + b` in every buffer.
#[derive(Clone, Copy)]
struct Block {
    /// Samples per token.
    n: usize,
    /// The sample block.
    b: usize,
    /// The head's features `e0..e1`.
    e0: usize,
    e1: usize,
}

impl Block {
    fn at(&self, t: usize) -> usize {
        t * self.n + self.b
    }
}

/// Panics unless the blocks at `e·ld + off` for `e < rows` (and every smaller offset) lie in a
/// buffer of `len` floats: the one bounds check of a group kernel's loops, which then read
/// unchecked.
#[inline(always)]
fn check_span(len: usize, ld: usize, rows: usize, off: usize) {
    let end = (rows.max(1) - 1).checked_mul(ld).and_then(|x| x.checked_add(off + LANES));
    assert!(end.is_some_and(|end| end <= len), "attention: block out of bounds");
}

/// The block at `at`, unchecked. SAFETY: `at + LANES <= s.len()` (see [`check_span`]).
#[inline(always)]
unsafe fn get(s: &[f32], at: usize) -> [f32; LANES] {
    // SAFETY: in bounds by the caller's check; `[f32; LANES]` has `f32`'s alignment.
    unsafe { s.as_ptr().add(at).cast::<[f32; LANES]>().read() }
}

/// The block at `at`, writable, unchecked. SAFETY: as [`get`].
#[inline(always)]
unsafe fn get_mut(s: &mut [f32], at: usize) -> &mut [f32; LANES] {
    // SAFETY: as `get`; the borrow of `s` is exclusive.
    unsafe { &mut *s.as_mut_ptr().add(at).cast::<[f32; LANES]>() }
}

// The two group kernels index `e·ld + t·n + b` in their inner loops. Checked loads there cost
// more than the arithmetic (a compare per load, and the address registers they hold spilled),
// so each kernel checks its whole span once and then reads unchecked.

/// `s[r·ls + j] = Σ_e a_e(ta + r)·m_je` for the `Q` tokens `ta..ta+Q` of one buffer
/// (`a_e(t)` = feature `e` of token `t`) and the keys `j` in `j0..j0+G` of another (`m_j` =
/// token `j`): `Q × G` dot products over the head's features, each load of one operand
/// shared by the `G` (or `Q`) sums it enters.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn dots<const Q: usize, const G: usize>(
    s: &mut [[f32; LANES]],
    ls: usize,
    ta: usize,
    j0: usize,
    a: &[f32],
    lda: usize,
    m: &[f32],
    ldm: usize,
    bl: Block,
) {
    let (ao, mo) = (bl.at(ta), bl.at(j0));
    check_span(a.len(), lda, bl.e1, bl.at(ta + Q - 1));
    check_span(m.len(), ldm, bl.e1, bl.at(j0 + G - 1));
    let mut acc = [[[0.0f32; LANES]; G]; Q];
    for e in bl.e0..bl.e1 {
        // SAFETY: e < e1, ta + r < ta + Q and j0 + u < j0 + G lie within the spans checked.
        let ae: [[f32; LANES]; Q] = std::array::from_fn(|r| unsafe { get(a, e * lda + ao + r * bl.n) });
        for u in 0..G {
            let me = unsafe { get(m, e * ldm + mo + u * bl.n) };
            for r in 0..Q {
                for l in 0..LANES {
                    acc[r][u][l] += ae[r][l] * me[l];
                }
            }
        }
    }
    for r in 0..Q {
        s[r * ls + j0..][..G].copy_from_slice(&acc[r]);
    }
}

/// `out_e(to + r) = Σ_i w[r·lw + i]·m_e(t0 + i)`, `i < len`, for the `Q` tokens `to..to+Q` of
/// one buffer and the features `e` in `e0..e0+G` (`m_e(t)` = feature `e` of token `t` of
/// another): `Q` weighted sums of tokens side by side, each feature's sum over the tokens in
/// order.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn weighted<const Q: usize, const G: usize>(
    out: &mut [f32],
    ldo: usize,
    to: usize,
    e0: usize,
    w: &[[f32; LANES]],
    lw: usize,
    len: usize,
    m: &[f32],
    ldm: usize,
    t0: usize,
    bl: Block,
) {
    let (oo, mo) = (bl.at(to), bl.at(t0));
    check_span(out.len(), ldo, e0 + G, bl.at(to + Q - 1));
    check_span(m.len(), ldm, e0 + G, bl.at(t0 + len.max(1) - 1));
    assert!((Q - 1) * lw + len <= w.len(), "attention: weights out of bounds");
    let mut acc = [[[0.0f32; LANES]; G]; Q];
    for i in 0..len {
        // SAFETY: r·lw + i < (Q − 1)·lw + len (checked above).
        let wi: [[f32; LANES]; Q] = std::array::from_fn(|r| unsafe { *w.get_unchecked(r * lw + i) });
        for u in 0..G {
            // SAFETY: e0 + u < e0 + G and t0 + i < t0 + len lie within the span checked.
            let me = unsafe { get(m, (e0 + u) * ldm + mo + i * bl.n) };
            for r in 0..Q {
                for l in 0..LANES {
                    acc[r][u][l] += wi[r][l] * me[l];
                }
            }
        }
    }
    for r in 0..Q {
        for u in 0..G {
            // SAFETY: as above.
            *unsafe { get_mut(out, (e0 + u) * ldo + oo + r * bl.n) } = acc[r][u];
        }
    }
}

/// `y = softmax(q·kᵀ/√dh [+ causal mask]) · v` for every sample, head and query. If `att` is
/// not empty it receives the probabilities (zeros where masked) for the backward.
#[allow(clippy::too_many_arguments)]
pub fn attention_forward(
    y: &mut [f32],
    ldy: usize,
    q: &[f32],
    ldq: usize,
    k: &[f32],
    v: &[f32],
    ldkv: usize,
    att: &mut [f32],
    d: AttnDims,
) {
    forward_tiled(y, ldy, q, ldq, k, v, ldkv, att, d, tile_width());
}

simd_fn! {
    /// [`attention_forward`] with tiles of `tw` queries (≤ [`TILE`]; the same bits at every
    /// width).
    fn forward_tiled(
        y: &mut [f32], // [C, ldy]
        ldy: usize,
        q: &[f32], // [C, ldq]
        ldq: usize,
        k: &[f32], // [C, ldkv]
        v: &[f32], // [C, ldkv]
        ldkv: usize,
        att: &mut [f32], // [heads, tq, tk, n] or empty
        d: AttnDims,
        tw: usize,
    ) {
        let (n, dh) = (d.n, d.dh);
        debug_assert!(n % LANES == 0 && d.tk <= MAX_KEYS);
        let scale = 1.0 / (dh as f32).sqrt();
        let (gw, tk) = (group_width(), d.tk);
        assert!((1..=TILE).contains(&tw), "attention: tile width {tw}");
        // The scores, then probabilities, of one tile of queries: `s[r·tk + j]`.
        let mut s = [[0.0f32; LANES]; TILE * MAX_KEYS];
        // Head, then sample block, then query tile: one (head, block)'s q, k and v (16 features
        // × a few tokens × 64 bytes) stay in L1 for all its queries.
        for h in 0..d.heads {
            for b in (0..n).step_by(LANES) {
                let bl = Block { n, b, e0: h * dh, e1: (h + 1) * dh };
                in_tiles!(tw, d.tq, |i0, Q| {
                    // The keys the tile's last query sees (causal: the others see fewer).
                    let jt = d.visible(i0 + Q - 1);
                    // Scores: s[r·tk + j] = Σ_e q_e·k_je (scaled in the softmax), lanes = samples.
                    in_groups!(gw, jt, |j0, G| dots::<Q, G>(&mut s, tk, i0, j0, q, ldq, k, ldkv, bl));
                    for r in 0..Q {
                        let (jn, sr) = (d.visible(i0 + r), &mut s[r * tk..(r + 1) * tk]);
                        // Softmax over j, per lane.
                        let mut mx = [f32::NEG_INFINITY; LANES];
                        for sj in &sr[..jn] {
                            for l in 0..LANES {
                                mx[l] = mx[l].max(sj[l]);
                            }
                        }
                        let mut z = [0.0f32; LANES];
                        for sj in &mut sr[..jn] {
                            for l in 0..LANES {
                                sj[l] = exp_fast((sj[l] - mx[l]) * scale);
                                z[l] += sj[l];
                            }
                        }
                        for l in 0..LANES {
                            z[l] = 1.0 / z[l];
                        }
                        for sj in &mut sr[..jn] {
                            for l in 0..LANES {
                                sj[l] *= z[l];
                            }
                        }
                        // Masked keys: probability 0.
                        sr[jn..].fill([0.0; LANES]);
                        if !att.is_empty() {
                            for (j, p) in sr.iter().enumerate() {
                                *load_mut(att, ((h * d.tq + i0 + r) * tk + j) * n + b) = *p;
                            }
                        }
                    }
                    // y_e = Σ_j p_j v_je (+ 0 for the keys masked for the tile's first queries).
                    in_groups!(gw, dh, |e0, G| weighted::<Q, G>(y, ldy, i0, h * dh + e0, &s, tk, jt, v, ldkv, 0, bl));
                });
            }
        }
    }
}

/// Backward of [`attention_forward`] from the cached probabilities `att` and the forward's
/// inputs. With `p = att` and `dp_j = dy·v_j`: `dv_j = Σ_i p_ij dy_i`,
/// `ds_ij = p_ij (dp_ij − Σ_j' p_ij' dp_ij') / √dh`, `dq_i = Σ_j ds_ij k_j`,
/// `dk_j = Σ_i ds_ij q_i`. Replaces the first `tk` key tokens of `dk`, `dv` and all of `dq`
/// (`dq` has `q`'s layout, `dk`/`dv` have `k`'s).
///
/// Per (head, sample block) in two passes: by query tile (`ds` and `dq`), then by key tile
/// (`dk` and `dv` as sums over the queries in registers, each written once).
#[allow(clippy::too_many_arguments)]
pub fn attention_backward(
    dq: &mut [f32],
    dk: &mut [f32],
    dv: &mut [f32],
    dy: &[f32],
    ldy: usize,
    q: &[f32],
    ldq: usize,
    k: &[f32],
    v: &[f32],
    ldkv: usize,
    att: &[f32],
    d: AttnDims,
) {
    backward_tiled(dq, dk, dv, dy, ldy, q, ldq, k, v, ldkv, att, d, tile_width());
}

simd_fn! {
    /// [`attention_backward`] with tiles of `tw` queries, then keys (≤ [`TILE`]; the same bits
    /// at every width).
    fn backward_tiled(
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
        tw: usize,
    ) {
        let (n, dh, tq, tk) = (d.n, d.dh, d.tq, d.tk);
        assert!(n % LANES == 0 && tk <= MAX_KEYS && tq * tk <= MAX_PAIRS);
        let scale = 1.0 / (dh as f32).sqrt();
        let gw = group_width();
        assert!((1..=TILE).contains(&tw), "attention: tile width {tw}");
        // p and ds of one (head, block), key-major (`[j·tq + i]`): the by-key pass reads a
        // key's column over the queries as one slice.
        let mut pt = [[0.0f32; LANES]; MAX_PAIRS];
        let mut dst = [[0.0f32; LANES]; MAX_PAIRS];
        // p and ds of one tile of queries, `[r·tk + j]`.
        let (mut p, mut ds) = ([[0.0f32; LANES]; TILE * MAX_KEYS], [[0.0f32; LANES]; TILE * MAX_KEYS]);
        for h in 0..d.heads {
            for b in (0..n).step_by(LANES) {
                let bl = Block { n, b, e0: h * dh, e1: (h + 1) * dh };
                in_tiles!(tw, tq, |i0, Q| {
                    let jt = d.visible(i0 + Q - 1);
                    for r in 0..Q {
                        for (j, pj) in p[r * tk..(r + 1) * tk].iter_mut().enumerate() {
                            *pj = *load(att, ((h * tq + i0 + r) * tk + j) * n + b);
                        }
                    }
                    // dp_j = Σ_e dy_e·v_je (into ds).
                    in_groups!(gw, jt, |j0, G| dots::<Q, G>(&mut ds, tk, i0, j0, dy, ldy, v, ldkv, bl));
                    for r in 0..Q {
                        let (i, jn) = (i0 + r, d.visible(i0 + r));
                        let (pr, dsr) = (&p[r * tk..(r + 1) * tk], &mut ds[r * tk..(r + 1) * tk]);
                        // ds_j = p_j (dp_j − Σ p·dp) / √dh, 0 where masked.
                        let mut sp = [0.0f32; LANES];
                        for j in 0..jn {
                            for l in 0..LANES {
                                sp[l] += pr[j][l] * dsr[j][l];
                            }
                        }
                        for j in 0..jn {
                            for l in 0..LANES {
                                dsr[j][l] = pr[j][l] * (dsr[j][l] - sp[l]) * scale;
                            }
                        }
                        dsr[jn..].fill([0.0; LANES]);
                        for j in 0..tk {
                            pt[j * tq + i] = pr[j];
                            dst[j * tq + i] = dsr[j];
                        }
                    }
                    // dq_e = Σ_j ds_j k_je.
                    in_groups!(gw, dh, |e0, G| weighted::<Q, G>(dq, ldq, i0, h * dh + e0, &ds, tk, jt, k, ldkv, 0, bl));
                });
                // dv_je = Σ_i p_ij dy_ie, dk_je = Σ_i ds_ij q_ie over the queries that see key j
                // (i ≥ j when causal; a tile of keys from the first one's, where the others' p
                // and ds are 0), in query order.
                in_tiles!(tw, tk, |j0, Q| {
                    let i0 = if d.causal { j0 } else { 0 };
                    let (pj, dsj) = (&pt[j0 * tq + i0..], &dst[j0 * tq + i0..]);
                    in_groups!(gw, dh, |e0, G| weighted::<Q, G>(dv, ldkv, j0, h * dh + e0, pj, tq, tq - i0, dy, ldy, i0, bl));
                    in_groups!(gw, dh, |e0, G| weighted::<Q, G>(dk, ldkv, j0, h * dh + e0, dsj, tq, tq - i0, q, ldq, i0, bl));
                });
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

    /// Plain per-sample attention in f64, `[C, rows]` layout with `rows = t·n` (self-attention).
    fn reference(qkv: &[f32], n: usize, t: usize, heads: usize, dh: usize, causal: bool) -> Vec<f64> {
        let (c, rows) = (heads * dh, n * t);
        let at = |part: usize, e: usize, tok: usize, b: usize| qkv[(part * c + e) * rows + tok * n + b] as f64;
        let mut y = vec![0.0f64; c * rows];
        for b in 0..n {
            for h in 0..heads {
                for i in 0..t {
                    let keys = if causal { i + 1 } else { t };
                    let s: Vec<f64> = (0..keys)
                        .map(|j| (h * dh..(h + 1) * dh).map(|e| at(0, e, i, b) * at(1, e, j, b)).sum::<f64>() / (dh as f64).sqrt())
                        .collect();
                    let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let z: f64 = s.iter().map(|x| (x - mx).exp()).sum();
                    for e in h * dh..(h + 1) * dh {
                        y[e * rows + i * n + b] = (0..keys).map(|j| (s[j] - mx).exp() / z * at(2, e, j, b)).sum();
                    }
                }
            }
        }
        y
    }

    /// The longest decoder sequence (17 tokens: key groups of 8 + 8 + 1) with heads 8 wide (one
    /// feature group of 8), against the f64 reference and finite differences, full and causal.
    #[test]
    fn long_sequences_match_reference_and_gradients() {
        for causal in [false, true] {
            let (n, t, heads, dh) = (16, crate::nn::MAX_CHUNK_LEN + 1, 2, 8);
            let (c, nn) = (heads * dh, n * t);
            let d = AttnDims { n, tq: t, tk: t, heads, dh, causal };
            let mut qkv = randn(3 * c * nn, 1.0, 26);
            let mut y = vec![0.0; c * nn];
            let mut att = vec![0.0; heads * t * t * n];
            {
                let (q, kv) = qkv.split_at(c * nn);
                attention_forward(&mut y, nn, q, nn, kv, &kv[c * nn..], nn, &mut att, d);
            }
            let want = reference(&qkv, n, t, heads, dh, causal);
            let worst = y.iter().zip(&want).map(|(&a, &b)| (a as f64 - b).abs()).fold(0.0, f64::max);
            assert!(worst < 1e-5, "causal {causal}: forward differs from the reference by {worst:e}");
            let wy = randn(c * nn, 1.0, 27);
            let mut g = vec![f32::NAN; qkv.len()];
            {
                let (dq, dkv) = g.split_at_mut(c * nn);
                let (dk, dv) = dkv.split_at_mut(c * nn);
                let (q, kv) = qkv.split_at(c * nn);
                attention_backward(dq, dk, dv, &wy, nn, q, nn, kv, &kv[c * nn..], nn, &att, d);
            }
            assert!(g.iter().all(|x| x.is_finite()), "causal {causal}: the backward left a gradient unwritten");
            let f = |qkv: &[f32]| {
                let mut y = vec![0.0; c * nn];
                let (q, kv) = qkv.split_at(c * nn);
                attention_forward(&mut y, nn, q, nn, kv, &kv[c * nn..], nn, &mut [], d);
                project(&wy, &y)
            };
            check_grad(&format!("17-token attention, causal {causal}"), &mut qkv, &g, 1e-2, f);
        }
    }

    /// Tiles of 2 and 3 tokens give the bits of one token at a time, forward and backward —
    /// full, causal (the tiles' masked pairs) and cross, with remainders of a tile — whatever
    /// width this CPU runs.
    #[test]
    fn tiles_are_one_token_at_a_time_bit_for_bit() {
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for (tq, tk, causal) in [(5, 5, false), (5, 5, true), (4, 5, false), (2, 2, true), (7, 7, true), (17, 17, true), (1, 5, false)] {
            let (n, heads, dh) = (32, 2, 16);
            let c = heads * dh;
            let (nq, nk) = (n * tq, n * tk);
            let d = AttnDims { n, tq, tk, heads, dh, causal };
            let (q, kv, dy) = (randn(c * nq, 1.0, 40), randn(2 * c * nk, 1.0, 41), randn(c * nq, 1.0, 42));
            let run = |tw: usize| {
                let (mut y, mut att) = (vec![0.0; c * nq], vec![f32::NAN; heads * tq * tk * n]);
                forward_tiled(&mut y, nq, &q, nq, &kv, &kv[c * nk..], nk, &mut att, d, tw);
                let (mut dq, mut dkv) = (vec![f32::NAN; c * nq], vec![f32::NAN; 2 * c * nk]);
                let (dk, dv) = dkv.split_at_mut(c * nk);
                backward_tiled(&mut dq, dk, dv, &dy, nq, &q, nq, &kv, &kv[c * nk..], nk, &att, d, tw);
                [bits(&y), bits(&att), bits(&dq), bits(&dkv)]
            };
            let one = run(1);
            assert!(one.iter().all(|b| b.iter().all(|&x| f32::from_bits(x).is_finite())), "{tq}x{tk}: a value left unwritten");
            for tw in 2..=TILE {
                let got = run(tw);
                for (what, (a, b)) in ["y", "att", "dq", "dk, dv"].iter().zip(got.iter().zip(&one)) {
                    assert!(a == b, "{tq}x{tk} causal {causal}, tiles of {tw}: {what} differs from one token at a time");
                }
            }
        }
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
