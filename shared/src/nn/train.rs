//! The teacher-forced training pass: [`ActorCritic::forward_train`] caches every activation the
//! backward needs, [`ActorCritic::backward`] walks the same layers in reverse;
//! [`ActorCritic::train_step`] does both with a loss in between, one micro-shard at a time (a
//! shard's activations wait in cache for its backward, not behind the whole batch's), with the
//! same results for a loss that is a sum over samples (PPO's minibatch step runs it).
//!
//! Shapes, per shard of `n` samples padded to `np` (a multiple of [`LANES`]; padding samples
//! have zero inputs and zero head gradients, so they contribute nothing): E = 5 encoder tokens,
//! T decoder tokens (start, a₁ … a_{T−1}), C = d_model, F = d_ff, H heads, A = act_dim,
//! k = chunk_len, Hh = head_hidden. Encoder buffers are feature-major `[·, ne]` with
//! `ne = E·np` rows, decoder buffers `[·, nt]` with `nt = T·np` rows, rows token-major (row
//! `t·np + b`). T = k when Q is not wanted (the token of a_k only feeds Q), T = k + 1 with Q.
//!
//! Micro-shards and threads: the batch is cut into contiguous micro-shards of at most
//! [`MICRO_BATCH`] samples, each running the whole pass on its own buffers (in the fused step,
//! on one buffer set per thread, reused from micro-shard to micro-shard). On several threads
//! every micro-shard's forward is a task of its own, and the backward's tasks are groups of
//! consecutive micro-shards, each accumulating into its own gradient slab (group 0 into the
//! caller's), summed in group order at the end: the result does not depend on which thread ran
//! what (see `Plan`).

use std::sync::Mutex;

use rayon::prelude::*;

use super::attention::{attention_backward, attention_forward, AttnDims, LANES};
use super::config::ENC_TOKENS as E;
use super::model::{shard_size, sigmoid, ActorCritic, Dims, HeadGrads, Heads, NnError};
use super::ops::{add_bias, bias_grad, fm, sm, LayerNorm, Linear};
use super::simd::add_assign;
use crate::layout::{OBS_DIM, OBS_GROUPS};

/// Cached LayerNorm statistics.
struct LnStats {
    mean: Vec<f32>, // [rows]
    rstd: Vec<f32>, // [rows]
}

impl LnStats {
    fn new(rows: usize) -> Self {
        Self { mean: vec![0.0; rows], rstd: vec![0.0; rows] }
    }
}

/// Activations of a pre-LN self-attention sub-block (encoder, or the first part of a decoder
/// block) over `rows` = np·tokens rows.
struct SelfActs {
    ln: LnStats,
    h: Vec<f32>,     // [C, rows]   LN output
    qkv: Vec<f32>,   // [3C, rows]  queries | keys | values
    att: Vec<f32>,   // [H, T, T, np] probabilities
    y: Vec<f32>,     // [C, rows]   attention output, before the out projection
    x_mid: Vec<f32>, // [C, rows]   residual stream after the sub-block
}

/// Activations of a decoder block's pre-LN cross-attention sub-block.
struct CrossActs {
    ln: LnStats,
    h: Vec<f32>,     // [C, nt]
    q: Vec<f32>,     // [C, nt]
    kv: Vec<f32>,    // [2C, ne]  keys | values of the encoder output
    att: Vec<f32>,   // [H, T, E, np]
    y: Vec<f32>,     // [C, nt]
    x_mid: Vec<f32>, // [C, nt]
}

/// Activations of a pre-LN GELU feed-forward sub-block.
struct FfActs {
    ln: LnStats,
    h: Vec<f32>,       // [C, rows]
    ff_grad: Vec<f32>, // [F, rows]  gelu'(pre-activation), left by Linear::forward_gelu
    ff_act: Vec<f32>,  // [F, rows]
}

/// One shard's cached activations, outputs and backward scratch, for up to `cap` samples.
pub(crate) struct TrainShard {
    cap: usize,
    n: usize,
    np: usize,
    t: usize,
    with_q: bool,
    // encoder
    xn: Vec<f32>,         // [np, OBS] sample-major, normalised observations
    enc_x: Vec<Vec<f32>>, // (Le+1) × [C, ne]  residual stream entering block l
    enc_sa: Vec<SelfActs>,
    enc_ff: Vec<FfActs>,
    enc_lnf: LnStats,
    enc_out: Vec<f32>, // [C, ne]
    v_grad: Vec<f32>,  // [Hh, np]  gelu'(pre-activation)
    v_act: Vec<f32>,   // [Hh, np]
    v_out: Vec<f32>,   // [1, np]
    // decoder
    actions: Vec<f32>,    // [np, k, A] sample-major, the teacher-forced actions
    dec_x: Vec<Vec<f32>>, // (Ld+1) × [C, nt]
    dec_sa: Vec<SelfActs>,
    dec_ca: Vec<CrossActs>,
    dec_ff: Vec<FfActs>,
    dec_lnf: LnStats,
    dec_out: Vec<f32>, // [C, nt]
    pi: Vec<f32>,      // [2A, nt]  raw μ | log σ head output
    q_grad: Vec<f32>,  // [Hh, np]  gelu'(pre-activation)
    q_act: Vec<f32>,   // [Hh, np]
    q_out: Vec<f32>,   // [1, np]
    // outputs (real samples only)
    mu: Vec<f32>,      // [n, k, A]
    log_std: Vec<f32>, // [n, k, A]
    value: Vec<f32>,   // [n]
    q: Vec<f32>,       // [n]
    // backward scratch
    d_x: Vec<f32>,        // [C, max(ne, nt)]  residual-stream gradient
    d_h: Vec<f32>,        // [C, max(ne, nt)]
    d_wide: Vec<f32>,     // [max(3C, F), max(ne, nt)]
    d_y: Vec<f32>,        // [C, max(ne, nt)]
    d_enc_out: Vec<f32>,  // [C, ne]
    d_cq: Vec<f32>,       // [C, nt]
    d_ckv: Vec<f32>,      // [2C, ne]
    d_pi: Vec<f32>,       // [2A, nt]
    d_hid: Vec<f32>,      // [Hh, np]
    d_scalar: Vec<f32>,   // [1, np]  dV or dQ, padded
    ln_scratch: Vec<f32>, // [2·max(ne, nt)]
    // the loss's part of a fused step (`ActorCritic::train_step`)
    loss: LossBufs,
}

/// The head gradients and scratch a micro-shard's loss fills in a fused step.
#[derive(Default)]
struct LossBufs {
    d_mu: Vec<f32>,      // [n, k, A]
    d_log_std: Vec<f32>, // [n, k, A]
    d_value: Vec<f32>,   // [n]
    scratch: Vec<f32>,   // [2n]
}

/// One micro-shard's part of a fused training step ([`ActorCritic::train_step`]): its rows of
/// the batch, its heads, and the head gradients its loss adds into (zeroed before the call),
/// with `2·n` floats of scratch for the loss's own use.
pub struct ShardLoss<'a> {
    /// The shard's samples: rows `rows` of the batch (`n = rows.len()`).
    pub rows: std::ops::Range<usize>,
    /// μ, log σ `[n, k, 8]` and V `[n]` of those samples (no Q).
    pub heads: Heads<'a>,
    /// dL/dμ `[n, k, 8]`.
    pub d_mu: &'a mut [f32],
    /// dL/d log σ `[n, k, 8]`.
    pub d_log_std: &'a mut [f32],
    /// dL/dV `[n]`.
    pub d_value: &'a mut [f32],
    /// `2·n` floats for the loss.
    pub scratch: &'a mut [f32],
}

impl TrainShard {
    /// Copies the last forward's sample count and heads (μ, log σ, V, and Q if it ran) into
    /// `dst`.
    fn copy_heads_to(&self, dst: &mut TrainShard) {
        let (n, ka) = (self.n, self.mu.len() / self.cap.max(1));
        dst.n = n;
        dst.mu[..n * ka].copy_from_slice(&self.mu[..n * ka]);
        dst.log_std[..n * ka].copy_from_slice(&self.log_std[..n * ka]);
        dst.value[..n].copy_from_slice(&self.value[..n]);
        if self.with_q {
            dst.q[..n].copy_from_slice(&self.q[..n]);
        }
    }

    /// Runs `f` on a free buffer set of `compute` (one per thread; see `train_step`) and copies
    /// its heads into `self`, or on `self` when none is free.
    fn run_in(&mut self, compute: &[Mutex<TrainShard>], f: impl FnOnce(&mut TrainShard)) {
        match compute.iter().find_map(|c| c.try_lock().ok()) {
            Some(mut c) => {
                f(&mut c);
                c.copy_heads_to(self);
            }
            None => f(self),
        }
    }

    fn new(d: &Dims, cap: usize) -> Self {
        let (c, f) = (d.c, d.f);
        let tmax = d.k + 1;
        let (re, rt, rmax) = (cap * E, cap * tmax, cap * E.max(tmax));
        let sa = |rows: usize, t: usize| SelfActs {
            ln: LnStats::new(rows),
            h: vec![0.0; c * rows],
            qkv: vec![0.0; 3 * c * rows],
            att: vec![0.0; d.h * t * t * cap],
            y: vec![0.0; c * rows],
            x_mid: vec![0.0; c * rows],
        };
        let ff = |rows: usize| FfActs {
            ln: LnStats::new(rows),
            h: vec![0.0; c * rows],
            ff_grad: vec![0.0; f * rows],
            ff_act: vec![0.0; f * rows],
        };
        Self {
            cap,
            n: 0,
            np: 0,
            t: 0,
            with_q: false,
            xn: vec![0.0; cap * OBS_DIM],
            enc_x: (0..=d.enc_layers).map(|_| vec![0.0; c * re]).collect(),
            enc_sa: (0..d.enc_layers).map(|_| sa(re, E)).collect(),
            enc_ff: (0..d.enc_layers).map(|_| ff(re)).collect(),
            enc_lnf: LnStats::new(re),
            enc_out: vec![0.0; c * re],
            v_grad: vec![0.0; d.hh * cap],
            v_act: vec![0.0; d.hh * cap],
            v_out: vec![0.0; cap],
            actions: vec![0.0; cap * d.k * d.a],
            dec_x: (0..=d.dec_layers).map(|_| vec![0.0; c * rt]).collect(),
            dec_sa: (0..d.dec_layers).map(|_| sa(rt, tmax)).collect(),
            dec_ca: (0..d.dec_layers)
                .map(|_| CrossActs {
                    ln: LnStats::new(rt),
                    h: vec![0.0; c * rt],
                    q: vec![0.0; c * rt],
                    kv: vec![0.0; 2 * c * re],
                    att: vec![0.0; d.h * tmax * E * cap],
                    y: vec![0.0; c * rt],
                    x_mid: vec![0.0; c * rt],
                })
                .collect(),
            dec_ff: (0..d.dec_layers).map(|_| ff(rt)).collect(),
            dec_lnf: LnStats::new(rt),
            dec_out: vec![0.0; c * rt],
            pi: vec![0.0; 2 * d.a * rt],
            q_grad: vec![0.0; d.hh * cap],
            q_act: vec![0.0; d.hh * cap],
            q_out: vec![0.0; cap],
            mu: vec![0.0; cap * d.k * d.a],
            log_std: vec![0.0; cap * d.k * d.a],
            value: vec![0.0; cap],
            q: vec![0.0; cap],
            d_x: vec![0.0; c * rmax],
            d_h: vec![0.0; c * rmax],
            d_wide: vec![0.0; (3 * c).max(f) * rmax],
            d_y: vec![0.0; c * rmax],
            d_enc_out: vec![0.0; c * re],
            d_cq: vec![0.0; c * rt],
            d_ckv: vec![0.0; 2 * c * re],
            d_pi: vec![0.0; 2 * d.a * rt],
            d_hid: vec![0.0; d.hh * cap],
            d_scalar: vec![0.0; cap],
            ln_scratch: vec![0.0; 2 * rmax],
            loss: LossBufs {
                d_mu: vec![0.0; cap * d.k * d.a],
                d_log_std: vec![0.0; cap * d.k * d.a],
                d_value: vec![0.0; cap],
                scratch: vec![0.0; 2 * cap],
            },
        }
    }

    /// Forward over `n = obs.len() / OBS` samples (`n ≤ cap`), caching for the backward.
    fn forward(&mut self, m: &ActorCritic, obs: &[f32], actions: &[f32], with_q: bool) {
        let d = m.dims();
        let n = obs.len() / OBS_DIM;
        debug_assert!(n <= self.cap);
        self.n = n;
        self.np = n.next_multiple_of(LANES);
        self.with_q = with_q;
        self.t = if with_q { d.k + 1 } else { d.k };
        if n == 0 {
            return;
        }
        let (np, ka) = (self.np, d.k * d.a);
        m.obs_norm().normalize(obs, &mut self.xn[..n * OBS_DIM]);
        self.xn[n * OBS_DIM..np * OBS_DIM].fill(0.0);
        self.actions[..n * ka].copy_from_slice(actions);
        self.actions[n * ka..np * ka].fill(0.0);
        self.encoder_forward(m);
        self.decoder_forward(m);
    }

    fn encoder_forward(&mut self, m: &ActorCritic) {
        let (p, net, d) = (m.params(), m.net(), m.dims());
        let (n, np, c, f, hh) = (self.n, self.np, d.c, d.f, d.hh);
        let ne = E * np;
        // Token g of every sample: W_g · x̂[b, group g] + type_embed[g].
        let x0 = &mut self.enc_x[0];
        for (g, grp) in OBS_GROUPS.iter().enumerate() {
            let x = sm(&self.xn[grp.offset..], np, grp.len, OBS_DIM);
            net.embed[g].forward(p, &mut x0[g * np..], ne, x, false);
            add_bias(&mut x0[g * np..], ne, &p[net.type_embed + g * c..][..c], np);
        }
        let dims = AttnDims { n: np, tq: E, tk: E, heads: d.h, dh: d.dh, causal: false };
        for (l, blk) in net.enc.iter().enumerate() {
            let (xs, rest) = self.enc_x.split_at_mut(l + 1);
            let (xin, xout) = (&xs[l][..c * ne], &mut rest[0][..c * ne]);
            let (sa, ff) = (&mut self.enc_sa[l], &mut self.enc_ff[l]);
            self_forward(p, sa, &blk.ln1, &blk.qkv, &blk.out, xin, ne, c, dims);
            ff_forward(p, ff, &blk.ln2, &blk.fc1, &blk.fc2, &sa.x_mid[..c * ne], xout, ne, c, f);
        }
        let x_last = &self.enc_x[d.enc_layers][..c * ne];
        net.enc_ln.forward(p, &mut self.enc_out, x_last, &mut self.enc_lnf.mean, &mut self.enc_lnf.rstd, ne);
        // V(s) from encoder token 0 (the first np rows).
        net.v.fc1.forward_gelu(p, &mut self.v_act, &mut self.v_grad, fm(&self.enc_out, np, c, ne));
        net.v.fc2.forward(p, &mut self.v_out, np, fm(&self.v_act, np, hh, np), false);
        self.value[..n].copy_from_slice(&self.v_out[..n]);
    }

    fn decoder_forward(&mut self, m: &ActorCritic) {
        let (p, net, d) = (m.params(), m.net(), m.dims());
        let (n, np, t, c, f, k, a, hh) = (self.n, self.np, self.t, d.c, d.f, d.k, d.a, d.hh);
        let (ne, nt) = (E * np, t * np);
        // Tokens: start; then W_act·a_i + pos_embed[i−1].
        let x0 = &mut self.dec_x[0];
        for (fi, &s) in p[net.start..net.start + c].iter().enumerate() {
            x0[fi * nt..fi * nt + np].fill(s);
        }
        for i in 1..t {
            let acts = sm(&self.actions[(i - 1) * a..], np, a, k * a);
            net.act_embed.forward(p, &mut x0[i * np..], nt, acts, false);
            add_bias(&mut x0[i * np..], nt, &p[net.pos_embed + (i - 1) * c..][..c], np);
        }
        let self_dims = AttnDims { n: np, tq: t, tk: t, heads: d.h, dh: d.dh, causal: true };
        let cross_dims = AttnDims { n: np, tq: t, tk: E, heads: d.h, dh: d.dh, causal: false };
        for (l, blk) in net.dec.iter().enumerate() {
            let (xs, rest) = self.dec_x.split_at_mut(l + 1);
            let (xin, xout) = (&xs[l][..c * nt], &mut rest[0][..c * nt]);
            let (sa, ca, ff) = (&mut self.dec_sa[l], &mut self.dec_ca[l], &mut self.dec_ff[l]);
            self_forward(p, sa, &blk.ln1, &blk.qkv, &blk.out, xin, nt, c, self_dims);
            // Cross-attention: queries from the decoder, keys/values from the encoder output.
            let x_mid1 = &sa.x_mid[..c * nt];
            blk.ln2.forward(p, &mut ca.h, x_mid1, &mut ca.ln.mean, &mut ca.ln.rstd, nt);
            blk.cq.forward(p, &mut ca.q, nt, fm(&ca.h, nt, c, nt), false);
            blk.ckv.forward(p, &mut ca.kv, ne, fm(&self.enc_out, ne, c, ne), false);
            let (ck, cv) = ca.kv[..2 * c * ne].split_at(c * ne);
            attention_forward(&mut ca.y, nt, &ca.q, nt, ck, cv, ne, &mut ca.att, cross_dims);
            blk.cout.forward_residual(p, &mut ca.x_mid, x_mid1, nt, fm(&ca.y, nt, c, nt));
            ff_forward(p, ff, &blk.ln3, &blk.fc1, &blk.fc2, &ca.x_mid[..c * nt], xout, nt, c, f);
        }
        let x_last = &self.dec_x[d.dec_layers][..c * nt];
        net.dec_ln.forward(p, &mut self.dec_out, x_last, &mut self.dec_lnf.mean, &mut self.dec_lnf.rstd, nt);
        // Policy head on every token (the one after a_k, if present, is ignored).
        net.pi.forward(p, &mut self.pi, nt, fm(&self.dec_out, nt, c, nt), false);
        let (lo, span) = (d.log_std_min, d.log_std_max - d.log_std_min);
        for i in 0..k {
            for j in 0..a {
                let (mu_row, ls_row) = (&self.pi[j * nt + i * np..][..n], &self.pi[(a + j) * nt + i * np..][..n]);
                for b in 0..n {
                    self.mu[(b * k + i) * a + j] = mu_row[b];
                    self.log_std[(b * k + i) * a + j] = lo + span * sigmoid(ls_row[b]);
                }
            }
        }
        if self.with_q {
            // Q(s, a₁..a_k) from the token after a_k (rows k·np ..).
            net.q.fc1.forward_gelu(p, &mut self.q_act, &mut self.q_grad, fm(&self.dec_out[k * np..], np, c, nt));
            net.q.fc2.forward(p, &mut self.q_out, np, fm(&self.q_act, np, hh, np), false);
            self.q[..n].copy_from_slice(&self.q_out[..n]);
        }
    }

    /// One micro-shard of a fused step: the forward (without Q), the loss on its heads, and the
    /// backward of what the loss asked, accumulating into `g`.
    #[allow(clippy::too_many_arguments)]
    fn forward_loss_backward(
        &mut self,
        m: &ActorCritic,
        obs: &[f32],
        actions: &[f32],
        rows: std::ops::Range<usize>,
        loss: &(dyn Fn(ShardLoss<'_>) + Sync),
        g: &mut [f32],
        scope: BackwardScope,
    ) {
        self.forward(m, obs, actions, false);
        let (n, ka) = (self.n, m.dims().k * m.dims().a);
        let mut lb = std::mem::take(&mut self.loss);
        let (d_mu, d_log_std, d_value) = (&mut lb.d_mu[..n * ka], &mut lb.d_log_std[..n * ka], &mut lb.d_value[..n]);
        d_mu.fill(0.0);
        d_log_std.fill(0.0);
        d_value.fill(0.0);
        let heads = Heads { mu: &self.mu[..n * ka], log_std: &self.log_std[..n * ka], value: &self.value[..n], q: &[] };
        loss(ShardLoss { rows, heads, d_mu, d_log_std, d_value, scratch: &mut lb.scratch[..2 * n] });
        let d = HeadGrads { mu: &lb.d_mu[..n * ka], log_std: &lb.d_log_std[..n * ka], value: &lb.d_value[..n], q: &[] };
        self.backward(m, &d, g, scope);
        self.loss = lb;
    }

    /// Backward of the last forward, accumulating into `g`.
    fn backward(&mut self, m: &ActorCritic, dh: &HeadGrads<'_>, g: &mut [f32], scope: BackwardScope) {
        let n = self.n;
        if n == 0 {
            return;
        }
        let (p, net, d) = (m.params(), m.net(), m.dims());
        let (np, t, c, f, k, a, hh) = (self.np, self.t, d.c, d.f, d.k, d.a, d.hh);
        let (ne, nt) = (E * np, t * np);
        let policy = !dh.mu.is_empty() || !dh.log_std.is_empty();
        let q = self.with_q && !dh.q.is_empty();
        self.d_enc_out[..c * ne].fill(0.0);

        if policy || q {
            // ---- heads on the decoder output → d_h = dL/d dec_out  [C, nt]
            self.d_h[..c * nt].fill(0.0);
            if policy {
                let d_pi = &mut self.d_pi[..2 * a * nt];
                d_pi.fill(0.0);
                let span = d.log_std_max - d.log_std_min;
                for i in 0..k {
                    for j in 0..a {
                        for b in 0..n {
                            let o = (b * k + i) * a + j;
                            if !dh.mu.is_empty() {
                                d_pi[j * nt + i * np + b] = dh.mu[o];
                            }
                            if !dh.log_std.is_empty() {
                                let r = (a + j) * nt + i * np + b;
                                let s = sigmoid(self.pi[r]);
                                d_pi[r] = dh.log_std[o] * span * s * (1.0 - s);
                            }
                        }
                    }
                }
                let x = fm(&self.dec_out, nt, c, nt);
                net.pi.backward(p, g, Some((&mut self.d_h[..], nt, true)), &self.d_pi[..2 * a * nt], nt, x);
            }
            if q {
                self.d_scalar[..n].copy_from_slice(dh.q);
                self.d_scalar[n..np].fill(0.0);
                let d_hid = &mut self.d_hid[..hh * np];
                net.q.fc2.backward(p, g, Some((&mut *d_hid, np, false)), &self.d_scalar, np, fm(&self.q_act, np, hh, np));
                let x = fm(&self.dec_out[k * np..], np, c, nt);
                net.q.fc1.backward_gelu(p, g, Some((&mut self.d_h[k * np..], nt, true)), d_hid, &self.q_grad, x);
            }
            // ---- decoder, in reverse; d_x = dL/d residual stream
            let d_x = &mut self.d_x[..c * nt];
            d_x.fill(0.0);
            let x_last = &self.dec_x[d.dec_layers][..c * nt];
            let lnf = &self.dec_lnf;
            net.dec_ln.backward(p, g, d_x, &self.d_h[..c * nt], x_last, &lnf.mean, &lnf.rstd, &mut self.ln_scratch, nt);
            let self_dims = AttnDims { n: np, tq: t, tk: t, heads: d.h, dh: d.dh, causal: true };
            let cross_dims = AttnDims { n: np, tq: t, tk: E, heads: d.h, dh: d.dh, causal: false };
            for (l, blk) in net.dec.iter().enumerate().rev().take_while(|(l, _)| *l >= scope.dec_from) {
                let (sa, ca, ff) = (&self.dec_sa[l], &self.dec_ca[l], &self.dec_ff[l]);
                let (d_h, d_wide, d_y) = (&mut self.d_h[..c * nt], &mut self.d_wide[..], &mut self.d_y[..c * nt]);
                let scratch = &mut self.ln_scratch;
                ff_backward(p, g, ff, &blk.ln3, &blk.fc1, &blk.fc2, &ca.x_mid, d_x, d_h, d_wide, scratch, nt, c, f);
                // Cross-attention.
                blk.cout.backward(p, g, Some((&mut *d_y, nt, false)), d_x, nt, fm(&ca.y, nt, c, nt));
                let (dk, dv) = self.d_ckv[..2 * c * ne].split_at_mut(c * ne);
                let (ck, cv) = ca.kv[..2 * c * ne].split_at(c * ne);
                attention_backward(&mut self.d_cq, dk, dv, d_y, nt, &ca.q, nt, ck, cv, ne, &ca.att, cross_dims);
                blk.cq.backward(p, g, Some((&mut *d_h, nt, false)), &self.d_cq, nt, fm(&ca.h, nt, c, nt));
                let x = fm(&self.enc_out, ne, c, ne);
                let d_enc = scope.encoder.then_some((&mut self.d_enc_out[..], ne, true));
                blk.ckv.backward(p, g, d_enc, &self.d_ckv, ne, x);
                blk.ln2.backward(p, g, d_x, d_h, &sa.x_mid[..c * nt], &ca.ln.mean, &ca.ln.rstd, scratch, nt);
                let xin = &self.dec_x[l][..c * nt];
                self_backward(p, g, sa, &blk.ln1, &blk.qkv, &blk.out, xin, d_x, d_h, d_wide, d_y, scratch, nt, c, self_dims);
            }
            if scope.dec_from > 0 {
                return self.backward_v_head(m, dh, g, scope);
            }
            // ---- decoder embeddings: start, positions, action embedding
            bias_grad(&mut g[net.start..net.start + c], d_x, nt, np);
            for i in 1..t {
                let pos = net.pos_embed + (i - 1) * c;
                bias_grad(&mut g[pos..pos + c], &d_x[i * np..], nt, np);
                let acts = sm(&self.actions[(i - 1) * a..], np, a, k * a);
                net.act_embed.backward(p, g, None, &d_x[i * np..], nt, acts);
            }
        }

        self.backward_v_head(m, dh, g, scope);
    }

    /// The V head's backward, then (in scope) the encoder's.
    fn backward_v_head(&mut self, m: &ActorCritic, dh: &HeadGrads<'_>, g: &mut [f32], scope: BackwardScope) {
        let (p, net, d) = (m.params(), m.net(), m.dims());
        let (np, c, f, hh, n) = (self.np, d.c, d.f, d.hh, self.n);
        let ne = E * np;
        // ---- V head on encoder token 0
        if !dh.value.is_empty() {
            self.d_scalar[..n].copy_from_slice(dh.value);
            self.d_scalar[n..np].fill(0.0);
            let d_hid = &mut self.d_hid[..hh * np];
            net.v.fc2.backward(p, g, Some((&mut *d_hid, np, false)), &self.d_scalar, np, fm(&self.v_act, np, hh, np));
            let x = fm(&self.enc_out, np, c, ne);
            let d_enc = scope.encoder.then_some((&mut self.d_enc_out[..], ne, true));
            net.v.fc1.backward_gelu(p, g, d_enc, d_hid, &self.v_grad, x);
        }
        if !scope.encoder {
            return;
        }

        // ---- encoder, in reverse
        let d_x = &mut self.d_x[..c * ne];
        d_x.fill(0.0);
        let x_last = &self.enc_x[d.enc_layers][..c * ne];
        let lnf = &self.enc_lnf;
        net.enc_ln.backward(p, g, d_x, &self.d_enc_out[..c * ne], x_last, &lnf.mean, &lnf.rstd, &mut self.ln_scratch, ne);
        let dims = AttnDims { n: np, tq: E, tk: E, heads: d.h, dh: d.dh, causal: false };
        for (l, blk) in net.enc.iter().enumerate().rev() {
            let (sa, ff) = (&self.enc_sa[l], &self.enc_ff[l]);
            let (d_h, d_wide, d_y) = (&mut self.d_h[..c * ne], &mut self.d_wide[..], &mut self.d_y[..c * ne]);
            let scratch = &mut self.ln_scratch;
            ff_backward(p, g, ff, &blk.ln2, &blk.fc1, &blk.fc2, &sa.x_mid, d_x, d_h, d_wide, scratch, ne, c, f);
            let xin = &self.enc_x[l][..c * ne];
            self_backward(p, g, sa, &blk.ln1, &blk.qkv, &blk.out, xin, d_x, d_h, d_wide, d_y, scratch, ne, c, dims);
        }
        // ---- observation embeddings and type embedding
        for (gi, grp) in OBS_GROUPS.iter().enumerate() {
            let te = net.type_embed + gi * c;
            bias_grad(&mut g[te..te + c], &d_x[gi * np..], ne, np);
            let x = sm(&self.xn[grp.offset..], np, grp.len, OBS_DIM);
            net.embed[gi].backward(p, g, None, &d_x[gi * np..], ne, x);
        }
    }
}

/// `x_mid = x_in + out(attention(qkv(ln(x_in))))` over `rows` rows, caching into `sa`.
#[allow(clippy::too_many_arguments)]
fn self_forward(
    p: &[f32],
    sa: &mut SelfActs,
    ln: &LayerNorm,
    qkv: &Linear,
    out: &Linear,
    x_in: &[f32], // [C, rows]
    rows: usize,
    c: usize,
    dims: AttnDims,
) {
    ln.forward(p, &mut sa.h, x_in, &mut sa.ln.mean, &mut sa.ln.rstd, rows);
    qkv.forward(p, &mut sa.qkv, rows, fm(&sa.h, rows, c, rows), false);
    let (q, kv) = sa.qkv[..3 * c * rows].split_at(c * rows);
    let (k, v) = kv.split_at(c * rows);
    attention_forward(&mut sa.y, rows, q, rows, k, v, rows, &mut sa.att, dims);
    out.forward_residual(p, &mut sa.x_mid, x_in, rows, fm(&sa.y, rows, c, rows));
}

/// Backward of [`self_forward`]: `d_x` holds dL/dx_mid on entry and dL/dx_in on exit.
#[allow(clippy::too_many_arguments)]
fn self_backward(
    p: &[f32],
    g: &mut [f32],
    sa: &SelfActs,
    ln: &LayerNorm,
    qkv: &Linear,
    out: &Linear,
    x_in: &[f32],
    d_x: &mut [f32],     // [C, rows]
    d_h: &mut [f32],     // [C, rows] scratch
    d_wide: &mut [f32],  // [3C, rows] scratch
    d_y: &mut [f32],     // [C, rows] scratch
    scratch: &mut [f32], // [2·rows]
    rows: usize,
    c: usize,
    dims: AttnDims,
) {
    out.backward(p, g, Some((&mut *d_y, rows, false)), d_x, rows, fm(&sa.y, rows, c, rows));
    {
        let (dq, dkv) = d_wide[..3 * c * rows].split_at_mut(c * rows);
        let (dk, dv) = dkv.split_at_mut(c * rows);
        let (q, kv) = sa.qkv[..3 * c * rows].split_at(c * rows);
        let (k, v) = kv.split_at(c * rows);
        attention_backward(dq, dk, dv, d_y, rows, q, rows, k, v, rows, &sa.att, dims);
    }
    qkv.backward(p, g, Some((&mut *d_h, rows, false)), &d_wide[..3 * c * rows], rows, fm(&sa.h, rows, c, rows));
    ln.backward(p, g, d_x, d_h, x_in, &sa.ln.mean, &sa.ln.rstd, scratch, rows);
}

/// `x_out = x_mid + fc2(gelu(fc1(ln(x_mid))))` over `rows` rows, caching into `ff`.
#[allow(clippy::too_many_arguments)]
fn ff_forward(
    p: &[f32],
    ff: &mut FfActs,
    ln: &LayerNorm,
    fc1: &Linear,
    fc2: &Linear,
    x_mid: &[f32],     // [C, rows]
    x_out: &mut [f32], // [C, rows]
    rows: usize,
    c: usize,
    f: usize,
) {
    ln.forward(p, &mut ff.h, x_mid, &mut ff.ln.mean, &mut ff.ln.rstd, rows);
    fc1.forward_gelu(p, &mut ff.ff_act, &mut ff.ff_grad, fm(&ff.h, rows, c, rows));
    fc2.forward_residual(p, x_out, x_mid, rows, fm(&ff.ff_act, rows, f, rows));
}

/// Backward of [`ff_forward`]: `d_x` holds dL/dx_out on entry and dL/dx_mid on exit.
#[allow(clippy::too_many_arguments)]
fn ff_backward(
    p: &[f32],
    g: &mut [f32],
    ff: &FfActs,
    ln: &LayerNorm,
    fc1: &Linear,
    fc2: &Linear,
    x_mid: &[f32],
    d_x: &mut [f32],     // [C, rows]
    d_h: &mut [f32],     // [C, rows] scratch
    d_wide: &mut [f32],  // [F, rows] scratch
    scratch: &mut [f32], // [2·rows]
    rows: usize,
    c: usize,
    f: usize,
) {
    let d_ff = &mut d_wide[..f * rows];
    fc2.backward(p, g, Some((&mut *d_ff, rows, false)), d_x, rows, fm(&ff.ff_act, rows, f, rows));
    fc1.backward_gelu(p, g, Some((&mut *d_h, rows, false)), d_ff, &ff.ff_grad, fm(&ff.h, rows, c, rows));
    ln.backward(p, g, d_x, d_h, &x_mid[..c * rows], &ff.ln.mean, &ff.ln.rstd, scratch, rows);
}

/// Buffers of the training pass for batches up to a capacity; reused across calls (no
/// allocation once warmed up at the largest batch).
///
/// The batch is cut into micro-shards of at most [`MICRO_BATCH`] samples, each with its own
/// buffers (and the fused step's micro-shards run in one set per thread); on several threads
/// they are tasks any thread may take (see `Plan`). Small micro-shards keep each layer's
/// working set in L2 and its matmuls in the size range where faer runs fastest (a few hundred
/// rows).
pub struct TrainWorkspace {
    fingerprint: u64,
    threads: usize,
    micro_cap: usize,
    shards: Vec<TrainShard>,
    compute: Vec<Mutex<TrainShard>>, // what a fused step's micro-shards run in (see `train_step`)
    grads: Vec<Vec<f32>>,            // gradient slabs of groups 1.., allocated on first use
    cap: usize,
    // last forward
    batch: usize,
    plan: Plan,
    with_q: bool,
    ready: bool,
    // gathered outputs
    mu: Vec<f32>,      // [B, k, A]
    log_std: Vec<f32>, // [B, k, A]
    value: Vec<f32>,   // [B]
    q: Vec<f32>,       // [B]
}

/// Largest micro-shard (samples) of the training pass; see [`TrainWorkspace`].
///
/// An odd number of 16-sample blocks, on purpose. A buffer's feature stride is its row count
/// (tokens × samples), and the per-block kernels (attention, LayerNorm) read one 64-byte line
/// per feature and token of a block. At 128 samples the stride of an encoder buffer is 40 lines
/// and of a decoder buffer 32, so those lines fall into 8 (encoder) or 2 (decoder) of the L1's
/// 64 sets and evict each other; at 112 (35 and 28 lines) they spread over 64 and 16 sets, at
/// 48 (15 and 12 lines) over 64 and 16. Attention alone ran 1.3–1.4× faster per sample at 112
/// than at 128 (the encoder's, 4 heads of 16; Zen 3).
///
/// 48 rather than 112 since the fused step reuses one buffer set per thread (a micro-shard's
/// activations ~3 MB instead of ~7 MB, the L2 holding more of each layer's between its forward
/// and its backward): `bench policy --train-only --minibatch 384` ran 1.10× faster per sample on
/// 1 thread (32.1–33.0k against 29.3–30.1k samples/s, four rounds) and 1.18× on 2 (median of
/// five rounds, 48 faster in each), with 32, 64 and 80 no better than 48 (Zen 5, 2026-12-25).
pub const MICRO_BATCH: usize = 48;

/// Parameters per task of the slabs' sum.
const SUM_CHUNK: usize = 16 * 1024;

/// Gradient groups per thread in a multi-threaded backward (see [`Plan`]).
const GROUPS_PER_THREAD: usize = 3;

/// How a batch is cut: micro-shards of `micro` samples (`count` of them), and, for the
/// backward on several threads, gradient groups of `group` consecutive micro-shards.
///
/// Micro-shards and groups are tasks any thread may take (rayon's work stealing), so a thread
/// that loses its core to another process (a simulation worker, on a 2-core machine) leaves its
/// remaining tasks to the others instead of holding the whole step back. Each group
/// accumulates into its own gradient slab (group 0 into the caller's), and the slabs are summed
/// in group order: which thread ran which group never changes a bit of the result, so a run is
/// deterministic for a given thread count. Groups of several micro-shards keep the slabs few
/// (each is the size of the model).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Plan {
    micro: usize,
    count: usize,
    group: usize,
}

impl Plan {
    fn new(b: usize, threads: usize, micro_cap: usize) -> Self {
        // One thread keeps the plain cut (whole micro-shards of the cap, then the rest), so its
        // summation order, and every 1-thread run, is what it was before threads were balanced.
        let shards = if threads <= 1 { 1 } else { Self::shards(b, threads, micro_cap) };
        let micro = shard_size(b, shards).min(micro_cap);
        let count = b.div_ceil(micro);
        let group = if threads <= 1 { count.max(1) } else { count.div_ceil(GROUPS_PER_THREAD * threads).max(1) };
        Self { micro, count, group }
    }

    /// Micro-shards for `b` samples: the fewest of at most `micro_cap` samples, rounded up to
    /// a multiple of the threads so that every thread gets as many (a minibatch of 384 on 2
    /// threads is 4 shards of 96, not 112 + 112 + 112 + 48 with one thread idle for a part).
    fn shards(b: usize, threads: usize, micro_cap: usize) -> usize {
        b.div_ceil(micro_cap.max(1)).next_multiple_of(threads.max(1)).max(1)
    }

    /// Gradient groups (at most `GROUPS_PER_THREAD · threads`).
    fn groups(&self) -> usize {
        self.count.div_ceil(self.group)
    }
}

impl TrainWorkspace {
    /// Buffers for batches of up to `batch` samples, on the caller's thread.
    pub fn new(model: &ActorCritic, batch: usize) -> Self {
        Self::with_threads(model, batch, 1)
    }

    /// Buffers for batches of up to `batch` samples, split over `threads` threads (run on the
    /// current rayon pool; use `ThreadPool::install` to bound it).
    pub fn with_threads(model: &ActorCritic, batch: usize, threads: usize) -> Self {
        let threads = threads.max(1);
        let mut ws = Self {
            fingerprint: model.fingerprint(),
            threads,
            micro_cap: 0,
            shards: Vec::new(),
            compute: Vec::new(),
            grads: vec![Vec::new(); GROUPS_PER_THREAD * threads - 1],
            cap: 0,
            batch: 0,
            plan: Plan { micro: 0, count: 0, group: 1 },
            with_q: false,
            ready: false,
            mu: Vec::new(),
            log_std: Vec::new(),
            value: Vec::new(),
            q: Vec::new(),
        };
        ws.reserve(model, batch);
        ws
    }

    /// Threads the batch is split over.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Largest batch served without allocating.
    pub fn capacity(&self) -> usize {
        self.cap
    }

    /// Runs `run(j, micro-shard j, slab)` for the plan's micro-shards, each accumulating into
    /// its gradient group's slab: one group all into `grads`, in shard order; several as tasks
    /// any thread takes (group 0 into `grads`, groups 1.. into slabs of `np` floats kept here),
    /// then the slabs are added into `grads` in group order (see `Plan`).
    ///
    /// With `fused`, `run` (a whole forward and backward) goes into one of the per-thread
    /// `compute` buffers when one is free, and the micro-shard's heads are copied into its own
    /// shard for [`gather`](Self::gather): a thread then cycles one shard's activations
    /// (~3 MB at 48 samples) instead of one set per micro-shard (8 × 3 MB at a minibatch of
    /// 384: past the L3 by the next step).
    fn accumulate_in_groups(
        &mut self,
        plan: Plan,
        np: usize,
        grads: &mut [f32],
        fused: bool,
        run: impl Fn(usize, &mut TrainShard, &mut [f32]) + Sync,
    ) {
        let (count, group, groups) = (plan.count, plan.group, plan.groups());
        let compute: &[Mutex<TrainShard>] = if fused { &self.compute } else { &[] };
        let run = |j: usize, s: &mut TrainShard, g: &mut [f32]| s.run_in(compute, |s| run(j, s, g));
        if groups <= 1 {
            for (j, s) in self.shards[..count].iter_mut().enumerate() {
                run(j, s, grads);
            }
            return;
        }
        let (first, rest) = self.shards[..count].split_at_mut(group);
        let slabs = &mut self.grads[..groups - 1];
        rayon::join(
            || first.iter_mut().enumerate().for_each(|(j, s)| run(j, s, grads)),
            || {
                rest.par_chunks_mut(group).zip(slabs.par_iter_mut()).with_max_len(1).enumerate().for_each(|(gi, (chunk, g))| {
                    g.resize(np, 0.0);
                    g.fill(0.0);
                    for (jj, s) in chunk.iter_mut().enumerate() {
                        run((gi + 1) * group + jj, s, g);
                    }
                })
            },
        );
        // The sum in group order, split over the parameters.
        let slabs = &self.grads[..groups - 1];
        grads.par_chunks_mut(SUM_CHUNK).enumerate().for_each(|(ci, g)| {
            for s in slabs {
                add_assign(g, &s[ci * SUM_CHUNK..ci * SUM_CHUNK + g.len()]);
            }
        });
    }

    /// Copies the micro-shards' heads into the batch's, and records the pass for a backward.
    fn gather(&mut self, plan: Plan, b: usize, ka: usize, with_q: bool) {
        for (j, s) in self.shards[..plan.count].iter().enumerate() {
            let (lo, n) = (j * plan.micro, s.n);
            self.mu[lo * ka..(lo + n) * ka].copy_from_slice(&s.mu[..n * ka]);
            self.log_std[lo * ka..(lo + n) * ka].copy_from_slice(&s.log_std[..n * ka]);
            self.value[lo..lo + n].copy_from_slice(&s.value[..n]);
            if with_q {
                self.q[lo..lo + n].copy_from_slice(&s.q[..n]);
            }
        }
        (self.batch, self.plan, self.with_q, self.ready) = (b, plan, with_q, true);
    }

    fn reserve(&mut self, model: &ActorCritic, batch: usize) {
        if batch <= self.cap {
            return;
        }
        let d = model.dims();
        self.micro_cap = shard_size(batch, self.threads).min(MICRO_BATCH);
        let count = Plan::shards(batch, self.threads, self.micro_cap);
        self.shards = (0..count).map(|_| TrainShard::new(&d, self.micro_cap)).collect();
        self.compute = (0..self.threads).map(|_| Mutex::new(TrainShard::new(&d, self.micro_cap))).collect();
        self.cap = batch;
        let kab = batch * d.k * d.a;
        self.mu = vec![0.0; kab];
        self.log_std = vec![0.0; kab];
        self.value = vec![0.0; batch];
        self.q = vec![0.0; batch];
    }
}

/// How far back a backward pass goes (parameter-efficient fine-tuning): the decoder blocks from
/// `dec_from` on (and the decoder's final LayerNorm and the heads) always, the earlier decoder
/// blocks and the decoder's embeddings only when `dec_from = 0`, the encoder and the observation
/// embeddings only with `encoder`. Gradients of the tensors it skips are left as they were
/// (untouched, so zero in a zeroed slab); the tensors it reaches get exactly the full
/// backward's gradients.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BackwardScope {
    /// First decoder block the backward reaches.
    pub dec_from: usize,
    /// Whether it reaches the encoder (and the gradient flows into the encoder output).
    pub encoder: bool,
}

impl BackwardScope {
    /// The whole model.
    pub const FULL: Self = Self { dec_from: 0, encoder: true };

    /// The scope of [`Trainable`](crate::config::Trainable) for a model with `dec_layers`
    /// decoder blocks.
    pub fn of(t: crate::config::Trainable, dec_layers: usize) -> Self {
        use crate::config::Trainable;
        match t {
            Trainable::All => Self::FULL,
            Trainable::LastBlock => Self { dec_from: dec_layers.saturating_sub(1), encoder: false },
            Trainable::Heads => Self { dec_from: dec_layers, encoder: false },
        }
    }

    /// Whether the tensor called `name` gets its gradient in this scope (the optimiser freezes
    /// the others).
    pub fn trains(&self, name: &str) -> bool {
        if self.encoder && self.dec_from == 0 {
            return true;
        }
        if name.starts_with("head.") || name.starts_with("dec.ln_f.") {
            return true;
        }
        if name.starts_with("enc.") {
            return self.encoder;
        }
        match name.strip_prefix("dec.").and_then(|r| r.split('.').next()).and_then(|l| l.parse::<usize>().ok()) {
            Some(l) => l >= self.dec_from,
            None => self.dec_from == 0, // dec.start, dec.act_embed, dec.pos_embed
        }
    }
}

impl ActorCritic {
    /// One teacher-forced pass over `obs [B, 36]` (raw; normalised inside) and the action
    /// chunks `actions [B, k, 8]`: μ and log σ of every a_i given s and a_{<i}, V(s), and, if
    /// `with_q`, Q(s, a₁..a_k). Caches what [`backward`](Self::backward) needs.
    ///
    /// Without `with_q` the decoder runs k tokens instead of k + 1 (the token of a_k only
    /// feeds Q) and `Heads::q` is empty.
    pub fn forward_train<'w>(&self, ws: &'w mut TrainWorkspace, obs: &[f32], actions: &[f32], with_q: bool) -> Result<Heads<'w>, NnError> {
        self.forward_teacher(ws, obs, actions, with_q, true)
    }

    /// [`forward_train`](Self::forward_train)'s heads without keeping the activations for a
    /// backward (a probe, log π_old, a target network): the micro-shards run in the
    /// workspace's per-thread buffer sets, as in [`train_step`](Self::train_step), not each in
    /// its own, whose sets a step's other micro-shards have pushed out of the caches. The same
    /// numbers as `forward_train`; a `backward` after it is refused.
    pub fn forward_heads<'w>(&self, ws: &'w mut TrainWorkspace, obs: &[f32], actions: &[f32], with_q: bool) -> Result<Heads<'w>, NnError> {
        self.forward_teacher(ws, obs, actions, with_q, false)
    }

    fn forward_teacher<'w>(
        &self,
        ws: &'w mut TrainWorkspace,
        obs: &[f32],
        actions: &[f32],
        with_q: bool,
        keep: bool,
    ) -> Result<Heads<'w>, NnError> {
        if ws.fingerprint != self.fingerprint() {
            return Err(NnError::WorkspaceMismatch);
        }
        let d = self.dims();
        let b = self.batch_of(obs)?;
        NnError::check_len("actions", b * d.k * d.a, actions.len())?;
        ws.reserve(self, b);
        ws.ready = false;
        let plan = Plan::new(b, ws.threads, ws.micro_cap);
        let (micro, count) = (plan.micro, plan.count);
        let (ka, o) = (d.k * d.a, OBS_DIM);
        let compute: &[Mutex<TrainShard>] = if keep { &[] } else { &ws.compute };
        let run = |j: usize, s: &mut TrainShard| {
            let (lo, hi) = (j * micro, ((j + 1) * micro).min(b));
            s.run_in(compute, |s| s.forward(self, &obs[lo * o..hi * o], &actions[lo * ka..hi * ka], with_q));
        };
        if ws.threads <= 1 || count <= 1 {
            ws.shards[..count].iter_mut().enumerate().for_each(|(j, s)| run(j, s));
        } else {
            // One task per micro-shard (no reduction here: each writes its own buffers).
            ws.shards[..count].par_iter_mut().with_max_len(1).enumerate().for_each(|(j, s)| run(j, s));
        }
        ws.gather(plan, b, ka, with_q);
        ws.ready = keep;
        Ok(Heads { mu: &ws.mu[..b * ka], log_std: &ws.log_std[..b * ka], value: &ws.value[..b], q: if with_q { &ws.q[..b] } else { &[] } })
    }

    /// [`forward_train`](Self::forward_train) (without Q), a loss and
    /// [`backward_scoped`](Self::backward_scoped) in one pass over the micro-shards: each
    /// shard's forward, then `loss` on its heads (it adds dL/dμ, dL/d log σ and dL/dV for the
    /// shard's rows), then its backward, accumulating (`+=`) dL/dθ into `grads`. Returns the
    /// heads of the whole batch, as `forward_train` would.
    ///
    /// Why: between a layer's forward and its backward, the two-pass way keeps a whole
    /// minibatch's activations (~60 KB per sample: 24 MB at 384), far past L2 and past what L3
    /// keeps on a shared machine, so the backward reads them from memory; here one shard's
    /// (~6 MB at 96) wait. `bench policy --train-only` ran 1.1× faster per sample with one
    /// micro-shard per thread than with two, Adam's extra steps included (Zen 3). And the
    /// micro-shards run in one buffer set per thread, not each in its own: the sets of a
    /// minibatch of 384 (4 × ~7 MB at the micro-shards of 112 then) were past the L3 by the
    /// next step, so every step began by reading its buffers back from memory (1.06× per
    /// sample on 1 thread, 1.11× on 2, the medians of 8 alternating pairs of `bench policy
    /// --train-only --minibatch 384`, Zen 5). The activations are not kept after the step: a
    /// `backward` needs a `forward_train`.
    ///
    /// For a loss that is a sum over samples (PPO's: give the loss functions the whole
    /// minibatch's size as their `batch`), the gradients are those of the two passes, bit for
    /// bit: the same shards run the same arithmetic and accumulate in the same order.
    #[allow(clippy::too_many_arguments)]
    pub fn train_step<'w>(
        &self,
        ws: &'w mut TrainWorkspace,
        obs: &[f32],
        actions: &[f32],
        grads: &mut [f32],
        scope: BackwardScope,
        loss: &(dyn Fn(ShardLoss<'_>) + Sync),
    ) -> Result<Heads<'w>, NnError> {
        if ws.fingerprint != self.fingerprint() {
            return Err(NnError::WorkspaceMismatch);
        }
        let d = self.dims();
        let b = self.batch_of(obs)?;
        NnError::check_len("actions", b * d.k * d.a, actions.len())?;
        NnError::check_len("grads", self.num_params(), grads.len())?;
        ws.reserve(self, b);
        ws.ready = false;
        let plan = Plan::new(b, ws.threads, ws.micro_cap);
        let micro = plan.micro;
        let (ka, o) = (d.k * d.a, OBS_DIM);
        let run = |j: usize, s: &mut TrainShard, g: &mut [f32]| {
            let (lo, hi) = (j * micro, ((j + 1) * micro).min(b));
            s.forward_loss_backward(self, &obs[lo * o..hi * o], &actions[lo * ka..hi * ka], lo..hi, loss, g, scope);
        };
        ws.accumulate_in_groups(plan, self.num_params(), grads, true, run);
        ws.gather(plan, b, ka, false);
        // The activations went into the compute buffers: nothing is kept for a `backward`.
        ws.ready = false;
        Ok(Heads { mu: &ws.mu[..b * ka], log_std: &ws.log_std[..b * ka], value: &ws.value[..b], q: &[] })
    }

    /// Backward of the last [`forward_train`](Self::forward_train) on `ws`, which must have
    /// run with these same parameters. Accumulates (`+=`) dL/dθ into `grads` (the slab
    /// layout). An empty slice in `d` means "no gradient" for that head (its backward is
    /// skipped).
    pub fn backward(&self, ws: &mut TrainWorkspace, d: &HeadGrads<'_>, grads: &mut [f32]) -> Result<(), NnError> {
        self.backward_scoped(ws, d, grads, BackwardScope::FULL)
    }

    /// [`backward`](Self::backward) reaching only the layers of `scope`.
    pub fn backward_scoped(
        &self,
        ws: &mut TrainWorkspace,
        d: &HeadGrads<'_>,
        grads: &mut [f32],
        scope: BackwardScope,
    ) -> Result<(), NnError> {
        if ws.fingerprint != self.fingerprint() {
            return Err(NnError::WorkspaceMismatch);
        }
        if !ws.ready {
            return Err(NnError::NoForward);
        }
        let dims = self.dims();
        let (b, plan, ka) = (ws.batch, ws.plan, dims.k * dims.a);
        let micro = plan.micro;
        NnError::check_len("grads", self.num_params(), grads.len())?;
        for (what, s, len) in [("d_mu", d.mu, b * ka), ("d_log_std", d.log_std, b * ka), ("d_value", d.value, b), ("d_q", d.q, b)] {
            if !s.is_empty() {
                NnError::check_len(what, len, s.len())?;
            }
        }
        if !d.q.is_empty() && !ws.with_q {
            return Err(NnError::NoQ);
        }
        let part = |s: &[f32], j: usize, unit: usize| -> std::ops::Range<usize> {
            if s.is_empty() {
                0..0
            } else {
                j * micro * unit..((j + 1) * micro).min(b) * unit
            }
        };
        let shard_grads = |j: usize| HeadGrads {
            mu: &d.mu[part(d.mu, j, ka)],
            log_std: &d.log_std[part(d.log_std, j, ka)],
            value: &d.value[part(d.value, j, 1)],
            q: &d.q[part(d.q, j, 1)],
        };
        ws.accumulate_in_groups(plan, self.num_params(), grads, false, |j, s, g| s.backward(self, &shard_grads(j), g, scope));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every sample is in exactly one micro-shard of at most the cap; on several threads the
    /// busiest thread has its share of the batch to within a lane block per shard whenever the
    /// batch allows it (a multiple of threads × lanes), so none waits a whole shard's time for
    /// the others; the gradient groups stay within the slabs the workspace keeps.
    #[test]
    fn the_plan_covers_the_batch_and_balances_the_threads() {
        for threads in 1..=4 {
            for b in 1..=2000 {
                let p = Plan::new(b, threads, MICRO_BATCH);
                assert!(p.micro <= MICRO_BATCH && p.micro.is_multiple_of(LANES), "b {b}, {threads} threads: micro {}", p.micro);
                assert!((p.count - 1) * p.micro < b && b <= p.count * p.micro, "b {b}, {threads} threads: {p:?}");
                assert!(p.count <= Plan::shards(b, threads, MICRO_BATCH), "b {b}: more shards than the workspace has");
                assert!(p.groups() <= GROUPS_PER_THREAD * threads, "b {b}, {threads} threads: {} groups", p.groups());
                if threads > 1 && b.is_multiple_of(threads * LANES) {
                    // The busiest thread's samples: within a lane block per shard of its share.
                    let per_thread = p.count.div_ceil(threads);
                    assert!(per_thread * p.micro <= b / threads + LANES * per_thread, "b {b}, {threads} threads: {p:?}");
                }
            }
        }
        // The default config's minibatch on 2 threads: 8 shards of 48 in 4 groups of 2.
        assert_eq!(Plan::new(384, 2, MICRO_BATCH), Plan { micro: 48, count: 8, group: 2 });
        // Balanced: 3 shards of 48 on 2 threads would leave one thread a shard behind; 4 of 32.
        assert_eq!(Plan::new(128, 2, MICRO_BATCH), Plan { micro: 32, count: 4, group: 1 });
        // One thread cuts whole micro-shards, then the rest: 6 × 48 + 12, one group.
        assert_eq!(Plan::new(300, 1, MICRO_BATCH), Plan { micro: 48, count: 7, group: 7 });
        // Seed 1's PPO minibatch (1536) on 2 threads: 32 shards of 48, in groups of 6.
        assert_eq!(Plan::new(1536, 2, MICRO_BATCH), Plan { micro: 48, count: 32, group: 6 });
    }
}
