//! The teacher-forced training pass: [`ActorCritic::forward_train`] caches every activation the
//! backward needs, [`ActorCritic::backward`] walks the same layers in reverse.
//!
//! Shapes (per shard of `n` samples): E = 5 encoder tokens (rows `b·E + e`), T decoder tokens
//! (rows `b·T + t`: start, a₁ … a_{T−1}), C = d_model, F = d_ff, H heads, A = act_dim,
//! k = chunk_len, Hh = head_hidden. T = k when Q is not wanted (the token of a_k only feeds Q),
//! T = k + 1 with Q.
//!
//! Threads: the batch is cut into one contiguous shard per workspace thread; each shard runs
//! the whole pass sequentially on its own buffers (rayon over shards), shard 0 accumulates into
//! the caller's gradient slab and the others into private slabs that are summed at the end.

use rayon::prelude::*;

use super::attention::{attention_backward, attention_forward, AttnDims, AttnGrad};
use super::config::ENC_TOKENS as E;
use super::model::{sigmoid, ActorCritic, Dims, HeadGrads, Heads, NnError};
use super::ops::{add_bias, bias_grad, gelu_backward, gelu_forward};
use super::simd::add_assign;
use crate::layout::{OBS_DIM, OBS_GROUPS};

/// Cached LayerNorm statistics.
struct LnStats {
    mean: Vec<f32>, // [rows]
    rstd: Vec<f32>, // [rows]
}

impl LnStats {
    fn new(rows: usize) -> Self {
        Self {
            mean: vec![0.0; rows],
            rstd: vec![0.0; rows],
        }
    }
}

/// Activations of one self-attention + feed-forward block (encoder, or the self part of a
/// decoder block), `rows` = n·tokens.
struct SelfBlockActs {
    ln1: LnStats,
    h1: Vec<f32>,    // [rows, C]  ln1 output
    qkv: Vec<f32>,   // [rows, 3C]
    att: Vec<f32>,   // [n, H, T, T] probabilities
    y: Vec<f32>,     // [rows, C]  attention output (before the out projection)
    x_mid: Vec<f32>, // [rows, C]  residual after attention
}

/// Activations of a GELU feed-forward sub-block.
struct FfActs {
    ln: LnStats,
    h: Vec<f32>,      // [rows, C]  LN output
    ff_pre: Vec<f32>, // [rows, F]
    ff_act: Vec<f32>, // [rows, F]
}

/// Activations of a decoder block's cross-attention sub-block.
struct CrossActs {
    ln: LnStats,
    h: Vec<f32>,     // [n·T, C]  ln2 output
    q: Vec<f32>,     // [n·T, C]
    kv: Vec<f32>,    // [n·E, 2C] keys | values from the encoder output
    att: Vec<f32>,   // [n, H, T, E]
    y: Vec<f32>,     // [n·T, C]
    x_mid: Vec<f32>, // [n·T, C]  residual after cross-attention
}

/// One shard's cached activations, outputs and backward scratch, for up to `cap` samples.
pub(crate) struct TrainShard {
    cap: usize,
    n: usize,
    t: usize,
    with_q: bool,
    // encoder
    xn: Vec<f32>,         // [n, OBS]  normalised observations
    enc_x: Vec<Vec<f32>>, // (Le+1) × [n·E, C]  residual stream entering block l
    enc_sa: Vec<SelfBlockActs>,
    enc_ff: Vec<FfActs>,
    enc_lnf: LnStats,
    enc_out: Vec<f32>, // [n·E, C]
    v_pre: Vec<f32>,   // [n, Hh]
    v_act: Vec<f32>,   // [n, Hh]
    // decoder
    actions: Vec<f32>,    // [n, k, A]  the teacher-forced actions
    act_emb: Vec<f32>,    // [n·k, C]  embeddings of all k actions
    dec_x: Vec<Vec<f32>>, // (Ld+1) × [n·T, C]
    dec_sa: Vec<SelfBlockActs>,
    dec_ca: Vec<CrossActs>,
    dec_ff: Vec<FfActs>,
    dec_lnf: LnStats,
    dec_out: Vec<f32>, // [n·T, C]
    pi: Vec<f32>,      // [n·T, 2A]  raw μ | log σ head output
    q_pre: Vec<f32>,   // [n, Hh]
    q_act: Vec<f32>,   // [n, Hh]
    // outputs
    mu: Vec<f32>,      // [n, k, A]
    log_std: Vec<f32>, // [n, k, A]
    value: Vec<f32>,   // [n]
    q: Vec<f32>,       // [n]
    // backward scratch
    d_x: Vec<f32>,       // [n·max(E,T), C]  residual-stream gradient
    d_h: Vec<f32>,       // [n·max(E,T), C]
    d_wide: Vec<f32>,    // [n·max(E,T), max(3C, F)]
    d_y: Vec<f32>,       // [n·max(E,T), C]
    d_enc_out: Vec<f32>, // [n·E, C]
    d_cq: Vec<f32>,      // [n·T, C]
    d_ckv: Vec<f32>,     // [n·E, 2C]
    d_pi: Vec<f32>,      // [n·T, 2A]
    d_hid: Vec<f32>,     // [n, Hh]
    d_emb: Vec<f32>,     // [n·k, C]
    grads: Vec<f32>,     // private gradient slab (shards ≥ 1), allocated on first use
}

impl TrainShard {
    fn new(d: &Dims, cap: usize) -> Self {
        let (c, f) = (d.c, d.f);
        let tmax = d.k + 1;
        let (re, rt, rmax) = (cap * E, cap * tmax, cap * E.max(tmax));
        let sa = |rows: usize, t: usize| SelfBlockActs {
            ln1: LnStats::new(rows),
            h1: vec![0.0; rows * c],
            qkv: vec![0.0; rows * 3 * c],
            att: vec![0.0; cap * d.h * t * t],
            y: vec![0.0; rows * c],
            x_mid: vec![0.0; rows * c],
        };
        let ff = |rows: usize| FfActs {
            ln: LnStats::new(rows),
            h: vec![0.0; rows * c],
            ff_pre: vec![0.0; rows * f],
            ff_act: vec![0.0; rows * f],
        };
        Self {
            cap,
            n: 0,
            t: 0,
            with_q: false,
            xn: vec![0.0; cap * OBS_DIM],
            enc_x: (0..=d.enc_layers).map(|_| vec![0.0; re * c]).collect(),
            enc_sa: (0..d.enc_layers).map(|_| sa(re, E)).collect(),
            enc_ff: (0..d.enc_layers).map(|_| ff(re)).collect(),
            enc_lnf: LnStats::new(re),
            enc_out: vec![0.0; re * c],
            v_pre: vec![0.0; cap * d.hh],
            v_act: vec![0.0; cap * d.hh],
            actions: vec![0.0; cap * d.k * d.a],
            act_emb: vec![0.0; cap * d.k * c],
            dec_x: (0..=d.dec_layers).map(|_| vec![0.0; rt * c]).collect(),
            dec_sa: (0..d.dec_layers).map(|_| sa(rt, tmax)).collect(),
            dec_ca: (0..d.dec_layers)
                .map(|_| CrossActs {
                    ln: LnStats::new(rt),
                    h: vec![0.0; rt * c],
                    q: vec![0.0; rt * c],
                    kv: vec![0.0; re * 2 * c],
                    att: vec![0.0; cap * d.h * tmax * E],
                    y: vec![0.0; rt * c],
                    x_mid: vec![0.0; rt * c],
                })
                .collect(),
            dec_ff: (0..d.dec_layers).map(|_| ff(rt)).collect(),
            dec_lnf: LnStats::new(rt),
            dec_out: vec![0.0; rt * c],
            pi: vec![0.0; rt * 2 * d.a],
            q_pre: vec![0.0; cap * d.hh],
            q_act: vec![0.0; cap * d.hh],
            mu: vec![0.0; cap * d.k * d.a],
            log_std: vec![0.0; cap * d.k * d.a],
            value: vec![0.0; cap],
            q: vec![0.0; cap],
            d_x: vec![0.0; rmax * c],
            d_h: vec![0.0; rmax * c],
            d_wide: vec![0.0; rmax * (3 * c).max(f)],
            d_y: vec![0.0; rmax * c],
            d_enc_out: vec![0.0; re * c],
            d_cq: vec![0.0; rt * c],
            d_ckv: vec![0.0; re * 2 * c],
            d_pi: vec![0.0; rt * 2 * d.a],
            d_hid: vec![0.0; cap * d.hh],
            d_emb: vec![0.0; cap * d.k * c],
            grads: Vec::new(),
        }
    }

    /// Forward over `n = obs.len() / OBS` samples (`n ≤ cap`), caching for the backward.
    fn forward(&mut self, m: &ActorCritic, obs: &[f32], actions: &[f32], with_q: bool) {
        let d = m.dims();
        let n = obs.len() / OBS_DIM;
        debug_assert!(n <= self.cap);
        self.n = n;
        self.with_q = with_q;
        self.t = if with_q { d.k + 1 } else { d.k };
        if n == 0 {
            return;
        }
        self.encoder_forward(m, obs);
        self.decoder_forward(m, actions);
    }

    fn encoder_forward(&mut self, m: &ActorCritic, obs: &[f32]) {
        let (p, net, d) = (m.params(), m.net(), m.dims());
        let (n, c, f) = (self.n, d.c, d.f);
        let rows = n * E;
        m.obs_norm().normalize(obs, &mut self.xn[..n * OBS_DIM]);
        // Token g of sample b: W_g · x̂[b, group g] + type_embed[g].
        let x0 = &mut self.enc_x[0];
        for (g, grp) in OBS_GROUPS.iter().enumerate() {
            net.embed[g].forward(
                p,
                &mut x0[g * c..],
                E * c,
                &self.xn[grp.offset..],
                OBS_DIM,
                n,
                false,
            );
            add_bias(
                &mut x0[g * c..],
                E * c,
                &p[net.type_embed + g * c..][..c],
                n,
            );
        }
        let dims = AttnDims {
            n,
            tq: E,
            tk: E,
            kv_rows: E,
            heads: d.h,
            dh: d.dh,
            causal: false,
        };
        for (l, blk) in net.enc.iter().enumerate() {
            let (xs, rest) = self.enc_x.split_at_mut(l + 1);
            let (xin, xout) = (&xs[l][..rows * c], &mut rest[0][..rows * c]);
            let (sa, ff) = (&mut self.enc_sa[l], &mut self.enc_ff[l]);
            self_block_forward(p, sa, &blk.ln1, &blk.qkv, &blk.out, xin, rows, c, dims);
            ff_forward(
                p,
                ff,
                &blk.ln2,
                &blk.fc1,
                &blk.fc2,
                &sa.x_mid[..rows * c],
                xout,
                rows,
                c,
                f,
            );
        }
        net.enc_ln.forward(
            p,
            &mut self.enc_out,
            &self.enc_x[d.enc_layers][..rows * c],
            &mut self.enc_lnf.mean,
            &mut self.enc_lnf.rstd,
            rows,
        );
        // V(s) from encoder token 0 (rows b·E, stride E·C).
        let hh = d.hh;
        net.v
            .fc1
            .forward(p, &mut self.v_pre, hh, &self.enc_out, E * c, n, false);
        gelu_forward(&mut self.v_act[..n * hh], &self.v_pre[..n * hh]);
        net.v
            .fc2
            .forward(p, &mut self.value, 1, &self.v_act, hh, n, false);
    }

    fn decoder_forward(&mut self, m: &ActorCritic, actions: &[f32]) {
        let (p, net, d) = (m.params(), m.net(), m.dims());
        let (n, t, c, f, k, a) = (self.n, self.t, d.c, d.f, d.k, d.a);
        let rows = n * t;
        // Tokens: row b·T = start; row b·T + i = W_act·a_i + pos_embed[i−1].
        self.actions[..n * k * a].copy_from_slice(actions);
        net.act_embed
            .forward(p, &mut self.act_emb, c, &self.actions, a, n * k, false);
        let (start, pos) = (
            &p[net.start..net.start + c],
            &p[net.pos_embed..net.pos_embed + k * c],
        );
        let x0 = &mut self.dec_x[0];
        for b in 0..n {
            x0[b * t * c..][..c].copy_from_slice(start);
            for i in 1..t {
                let row = &mut x0[(b * t + i) * c..][..c];
                let emb = &self.act_emb[(b * k + i - 1) * c..][..c];
                for j in 0..c {
                    row[j] = emb[j] + pos[(i - 1) * c + j];
                }
            }
        }
        let self_dims = AttnDims {
            n,
            tq: t,
            tk: t,
            kv_rows: t,
            heads: d.h,
            dh: d.dh,
            causal: true,
        };
        let cross_dims = AttnDims {
            n,
            tq: t,
            tk: E,
            kv_rows: E,
            heads: d.h,
            dh: d.dh,
            causal: false,
        };
        for (l, blk) in net.dec.iter().enumerate() {
            let (xs, rest) = self.dec_x.split_at_mut(l + 1);
            let (xin, xout) = (&xs[l][..rows * c], &mut rest[0][..rows * c]);
            let (sa, ca, ff) = (
                &mut self.dec_sa[l],
                &mut self.dec_ca[l],
                &mut self.dec_ff[l],
            );
            self_block_forward(p, sa, &blk.ln1, &blk.qkv, &blk.out, xin, rows, c, self_dims);
            // Cross-attention: queries from the decoder, keys/values from the encoder output.
            let x_mid1 = &sa.x_mid[..rows * c];
            blk.ln2
                .forward(p, &mut ca.h, x_mid1, &mut ca.ln.mean, &mut ca.ln.rstd, rows);
            blk.cq.forward(p, &mut ca.q, c, &ca.h, c, rows, false);
            blk.ckv
                .forward(p, &mut ca.kv, 2 * c, &self.enc_out, c, n * E, false);
            attention_forward(
                &mut ca.y,
                &ca.q,
                c,
                &ca.kv,
                &ca.kv[c..],
                2 * c,
                &mut ca.att,
                cross_dims,
            );
            ca.x_mid[..rows * c].copy_from_slice(x_mid1);
            blk.cout.forward(p, &mut ca.x_mid, c, &ca.y, c, rows, true);
            ff_forward(
                p,
                ff,
                &blk.ln3,
                &blk.fc1,
                &blk.fc2,
                &ca.x_mid[..rows * c],
                xout,
                rows,
                c,
                f,
            );
        }
        net.dec_ln.forward(
            p,
            &mut self.dec_out,
            &self.dec_x[d.dec_layers][..rows * c],
            &mut self.dec_lnf.mean,
            &mut self.dec_lnf.rstd,
            rows,
        );
        // Policy head on every token (the one after a_k, if present, is ignored).
        net.pi
            .forward(p, &mut self.pi, 2 * a, &self.dec_out, c, rows, false);
        let (lo, span) = (d.log_std_min, d.log_std_max - d.log_std_min);
        for b in 0..n {
            for i in 0..k {
                let raw = &self.pi[(b * t + i) * 2 * a..][..2 * a];
                let o = (b * k + i) * a;
                self.mu[o..o + a].copy_from_slice(&raw[..a]);
                for j in 0..a {
                    self.log_std[o + j] = lo + span * sigmoid(raw[a + j]);
                }
            }
        }
        if self.with_q {
            // Q(s, a₁..a_k) from the token after a_k (rows b·T + k, stride T·C).
            let hh = d.hh;
            net.q.fc1.forward(
                p,
                &mut self.q_pre,
                hh,
                &self.dec_out[k * c..],
                t * c,
                n,
                false,
            );
            gelu_forward(&mut self.q_act[..n * hh], &self.q_pre[..n * hh]);
            net.q
                .fc2
                .forward(p, &mut self.q, 1, &self.q_act, hh, n, false);
        }
    }

    /// Backward of the last forward, accumulating into `g`.
    fn backward(&mut self, m: &ActorCritic, dh: &HeadGrads<'_>, g: &mut [f32]) {
        let n = self.n;
        if n == 0 {
            return;
        }
        let (p, net, d) = (m.params(), m.net(), m.dims());
        let (t, c, f, k, a, hh) = (self.t, d.c, d.f, d.k, d.a, d.hh);
        let (re, rt) = (n * E, n * t);
        let policy = !dh.mu.is_empty() || !dh.log_std.is_empty();
        let q = self.with_q && !dh.q.is_empty();
        self.d_enc_out[..re * c].fill(0.0);

        if policy || q {
            // ---- heads on the decoder output → d_h = dL/d dec_out  [n·T, C]
            let d_out = &mut self.d_h[..rt * c];
            d_out.fill(0.0);
            if policy {
                let d_pi = &mut self.d_pi[..rt * 2 * a];
                d_pi.fill(0.0);
                let span = d.log_std_max - d.log_std_min;
                for b in 0..n {
                    for i in 0..k {
                        let (o, r) = ((b * k + i) * a, (b * t + i) * 2 * a);
                        if !dh.mu.is_empty() {
                            d_pi[r..r + a].copy_from_slice(&dh.mu[o..o + a]);
                        }
                        if !dh.log_std.is_empty() {
                            for j in 0..a {
                                let s = sigmoid(self.pi[r + a + j]);
                                d_pi[r + a + j] = dh.log_std[o + j] * span * s * (1.0 - s);
                            }
                        }
                    }
                }
                net.pi.backward(
                    p,
                    g,
                    Some((&mut *d_out, c, true)),
                    d_pi,
                    2 * a,
                    &self.dec_out,
                    c,
                    rt,
                );
            }
            if q {
                let d_hid = &mut self.d_hid[..n * hh];
                net.q.fc2.backward(
                    p,
                    g,
                    Some((&mut *d_hid, hh, false)),
                    dh.q,
                    1,
                    &self.q_act,
                    hh,
                    n,
                );
                gelu_backward(d_hid, &self.q_pre[..n * hh]);
                net.q.fc1.backward(
                    p,
                    g,
                    Some((&mut d_out[k * c..], t * c, true)),
                    d_hid,
                    hh,
                    &self.dec_out[k * c..],
                    t * c,
                    n,
                );
            }
            // ---- decoder, in reverse
            let d_x = &mut self.d_x[..rt * c];
            d_x.fill(0.0);
            let l_last = d.dec_layers;
            net.dec_ln.backward(
                p,
                g,
                d_x,
                &self.d_h[..rt * c],
                &self.dec_x[l_last][..rt * c],
                &self.dec_lnf.mean,
                &self.dec_lnf.rstd,
                rt,
            );
            let self_dims = AttnDims {
                n,
                tq: t,
                tk: t,
                kv_rows: t,
                heads: d.h,
                dh: d.dh,
                causal: true,
            };
            let cross_dims = AttnDims {
                n,
                tq: t,
                tk: E,
                kv_rows: E,
                heads: d.h,
                dh: d.dh,
                causal: false,
            };
            for (l, blk) in net.dec.iter().enumerate().rev() {
                let (sa, ca, ff) = (&self.dec_sa[l], &self.dec_ca[l], &self.dec_ff[l]);
                let (d_h, d_wide, d_y) = (
                    &mut self.d_h[..rt * c],
                    &mut self.d_wide[..],
                    &mut self.d_y[..rt * c],
                );
                ff_backward(
                    p, g, ff, &blk.ln3, &blk.fc1, &blk.fc2, &ca.x_mid, d_x, d_h, d_wide, rt, c, f,
                );
                // Cross-attention.
                blk.cout
                    .backward(p, g, Some((&mut *d_y, c, false)), d_x, c, &ca.y, c, rt);
                let (d_cq, d_ckv) = (&mut self.d_cq[..rt * c], &mut self.d_ckv[..re * 2 * c]);
                attention_backward(
                    AttnGrad::Split {
                        dq: d_cq,
                        dkv: d_ckv,
                    },
                    d_y,
                    &ca.q,
                    c,
                    &ca.kv,
                    &ca.kv[c..],
                    2 * c,
                    &ca.att,
                    cross_dims,
                );
                blk.cq.backward(
                    p,
                    g,
                    Some((&mut *d_h, c, false)),
                    &self.d_cq[..rt * c],
                    c,
                    &ca.h,
                    c,
                    rt,
                );
                blk.ckv.backward(
                    p,
                    g,
                    Some((&mut self.d_enc_out[..re * c], c, true)),
                    &self.d_ckv[..re * 2 * c],
                    2 * c,
                    &self.enc_out,
                    c,
                    re,
                );
                blk.ln2.backward(
                    p,
                    g,
                    d_x,
                    d_h,
                    &sa.x_mid[..rt * c],
                    &ca.ln.mean,
                    &ca.ln.rstd,
                    rt,
                );
                self_block_backward(
                    p,
                    g,
                    sa,
                    &blk.ln1,
                    &blk.qkv,
                    &blk.out,
                    &self.dec_x[l][..rt * c],
                    d_x,
                    d_h,
                    d_wide,
                    d_y,
                    rt,
                    c,
                    self_dims,
                );
            }
            // ---- decoder embeddings
            let (start, pos) = (net.start, net.pos_embed);
            let d_emb = &mut self.d_emb[..n * k * c];
            d_emb.fill(0.0);
            for b in 0..n {
                add_assign(&mut g[start..start + c], &d_x[b * t * c..][..c]);
                for i in 1..t {
                    let dr = &d_x[(b * t + i) * c..][..c];
                    add_assign(&mut g[pos + (i - 1) * c..][..c], dr);
                    d_emb[(b * k + i - 1) * c..][..c].copy_from_slice(dr);
                }
            }
            net.act_embed
                .backward(p, g, None, d_emb, c, &self.actions, a, n * k);
        }

        // ---- V head on encoder token 0
        if !dh.value.is_empty() {
            let d_hid = &mut self.d_hid[..n * hh];
            net.v.fc2.backward(
                p,
                g,
                Some((&mut *d_hid, hh, false)),
                dh.value,
                1,
                &self.v_act,
                hh,
                n,
            );
            gelu_backward(d_hid, &self.v_pre[..n * hh]);
            net.v.fc1.backward(
                p,
                g,
                Some((&mut self.d_enc_out[..], E * c, true)),
                d_hid,
                hh,
                &self.enc_out,
                E * c,
                n,
            );
        }

        // ---- encoder, in reverse
        let d_x = &mut self.d_x[..re * c];
        d_x.fill(0.0);
        let l_last = d.enc_layers;
        net.enc_ln.backward(
            p,
            g,
            d_x,
            &self.d_enc_out[..re * c],
            &self.enc_x[l_last][..re * c],
            &self.enc_lnf.mean,
            &self.enc_lnf.rstd,
            re,
        );
        let dims = AttnDims {
            n,
            tq: E,
            tk: E,
            kv_rows: E,
            heads: d.h,
            dh: d.dh,
            causal: false,
        };
        for (l, blk) in net.enc.iter().enumerate().rev() {
            let (sa, ff) = (&self.enc_sa[l], &self.enc_ff[l]);
            let (d_h, d_wide, d_y) = (
                &mut self.d_h[..re * c],
                &mut self.d_wide[..],
                &mut self.d_y[..re * c],
            );
            ff_backward(
                p, g, ff, &blk.ln2, &blk.fc1, &blk.fc2, &sa.x_mid, d_x, d_h, d_wide, re, c, f,
            );
            self_block_backward(
                p,
                g,
                sa,
                &blk.ln1,
                &blk.qkv,
                &blk.out,
                &self.enc_x[l][..re * c],
                d_x,
                d_h,
                d_wide,
                d_y,
                re,
                c,
                dims,
            );
        }
        // ---- observation embeddings and type embedding
        for (gi, grp) in OBS_GROUPS.iter().enumerate() {
            let te = net.type_embed + gi * c;
            bias_grad(&mut g[te..te + c], &d_x[gi * c..], E * c, n);
            net.embed[gi].backward(
                p,
                g,
                None,
                &d_x[gi * c..],
                E * c,
                &self.xn[grp.offset..],
                OBS_DIM,
                n,
            );
        }
    }
}

/// `x_mid = x_in + out(attention(qkv(ln1(x_in))))`, caching into `sa`.
#[allow(clippy::too_many_arguments)]
fn self_block_forward(
    p: &[f32],
    sa: &mut SelfBlockActs,
    ln1: &super::ops::LayerNorm,
    qkv: &super::ops::Linear,
    out: &super::ops::Linear,
    x_in: &[f32], // [rows, C]
    rows: usize,
    c: usize,
    dims: AttnDims,
) {
    ln1.forward(
        p,
        &mut sa.h1,
        x_in,
        &mut sa.ln1.mean,
        &mut sa.ln1.rstd,
        rows,
    );
    qkv.forward(p, &mut sa.qkv, 3 * c, &sa.h1, c, rows, false);
    attention_forward(
        &mut sa.y,
        &sa.qkv,
        3 * c,
        &sa.qkv[c..],
        &sa.qkv[2 * c..],
        3 * c,
        &mut sa.att,
        dims,
    );
    sa.x_mid[..rows * c].copy_from_slice(x_in);
    out.forward(p, &mut sa.x_mid, c, &sa.y, c, rows, true);
}

/// Backward of [`self_block_forward`]: `d_x` holds dL/dx_mid on entry and dL/dx_in on exit.
#[allow(clippy::too_many_arguments)]
fn self_block_backward(
    p: &[f32],
    g: &mut [f32],
    sa: &SelfBlockActs,
    ln1: &super::ops::LayerNorm,
    qkv: &super::ops::Linear,
    out: &super::ops::Linear,
    x_in: &[f32],
    d_x: &mut [f32],    // [rows, C]
    d_h: &mut [f32],    // [rows, C] scratch
    d_wide: &mut [f32], // [rows, 3C] scratch
    d_y: &mut [f32],    // [rows, C] scratch
    rows: usize,
    c: usize,
    dims: AttnDims,
) {
    out.backward(p, g, Some((&mut *d_y, c, false)), d_x, c, &sa.y, c, rows);
    let d_qkv = &mut d_wide[..rows * 3 * c];
    attention_backward(
        AttnGrad::Fused(d_qkv),
        d_y,
        &sa.qkv,
        3 * c,
        &sa.qkv[c..],
        &sa.qkv[2 * c..],
        3 * c,
        &sa.att,
        dims,
    );
    qkv.backward(
        p,
        g,
        Some((&mut *d_h, c, false)),
        &d_wide[..rows * 3 * c],
        3 * c,
        &sa.h1,
        c,
        rows,
    );
    ln1.backward(p, g, d_x, d_h, x_in, &sa.ln1.mean, &sa.ln1.rstd, rows);
}

/// `x_out = x_mid + fc2(gelu(fc1(ln(x_mid))))`, caching into `ff`.
#[allow(clippy::too_many_arguments)]
fn ff_forward(
    p: &[f32],
    ff: &mut FfActs,
    ln: &super::ops::LayerNorm,
    fc1: &super::ops::Linear,
    fc2: &super::ops::Linear,
    x_mid: &[f32],     // [rows, C]
    x_out: &mut [f32], // [rows, C]
    rows: usize,
    c: usize,
    f: usize,
) {
    ln.forward(p, &mut ff.h, x_mid, &mut ff.ln.mean, &mut ff.ln.rstd, rows);
    fc1.forward(p, &mut ff.ff_pre, f, &ff.h, c, rows, false);
    gelu_forward(&mut ff.ff_act[..rows * f], &ff.ff_pre[..rows * f]);
    x_out.copy_from_slice(x_mid);
    fc2.forward(p, x_out, c, &ff.ff_act, f, rows, true);
}

/// Backward of [`ff_forward`]: `d_x` holds dL/dx_out on entry and dL/dx_mid on exit.
#[allow(clippy::too_many_arguments)]
fn ff_backward(
    p: &[f32],
    g: &mut [f32],
    ff: &FfActs,
    ln: &super::ops::LayerNorm,
    fc1: &super::ops::Linear,
    fc2: &super::ops::Linear,
    x_mid: &[f32],
    d_x: &mut [f32],    // [rows, C]
    d_h: &mut [f32],    // [rows, C] scratch
    d_wide: &mut [f32], // [rows, F] scratch
    rows: usize,
    c: usize,
    f: usize,
) {
    let d_ff = &mut d_wide[..rows * f];
    fc2.backward(
        p,
        g,
        Some((&mut *d_ff, f, false)),
        d_x,
        c,
        &ff.ff_act,
        f,
        rows,
    );
    gelu_backward(d_ff, &ff.ff_pre[..rows * f]);
    fc1.backward(p, g, Some((&mut *d_h, c, false)), d_ff, f, &ff.h, c, rows);
    ln.backward(
        p,
        g,
        d_x,
        d_h,
        &x_mid[..rows * c],
        &ff.ln.mean,
        &ff.ln.rstd,
        rows,
    );
}

/// Buffers of the training pass for batches up to a capacity, one shard per thread; reused
/// across calls (no allocation once warmed up at the largest batch).
pub struct TrainWorkspace {
    fingerprint: u64,
    shards: Vec<TrainShard>,
    cap: usize,
    // last forward
    batch: usize,
    per: usize,
    with_q: bool,
    ready: bool,
    // gathered outputs
    mu: Vec<f32>,      // [B, k, A]
    log_std: Vec<f32>, // [B, k, A]
    value: Vec<f32>,   // [B]
    q: Vec<f32>,       // [B]
}

impl TrainWorkspace {
    /// Buffers for batches of up to `batch` samples, split over `threads` shards (run on the
    /// current rayon pool; use `ThreadPool::install` to bound it).
    pub fn new(model: &ActorCritic, batch: usize, threads: usize) -> Self {
        let threads = threads.max(1);
        let mut ws = Self {
            fingerprint: model.fingerprint(),
            shards: Vec::new(),
            cap: 0,
            batch: 0,
            per: 0,
            with_q: false,
            ready: false,
            mu: Vec::new(),
            log_std: Vec::new(),
            value: Vec::new(),
            q: Vec::new(),
        };
        ws.shards = (0..threads)
            .map(|_| TrainShard::new(&model.dims(), 0))
            .collect();
        ws.reserve(model, batch);
        ws
    }

    /// Shards (threads) the batch is split over.
    pub fn threads(&self) -> usize {
        self.shards.len()
    }

    /// Largest batch served without allocating.
    pub fn capacity(&self) -> usize {
        self.cap
    }

    fn reserve(&mut self, model: &ActorCritic, batch: usize) {
        if batch <= self.cap {
            return;
        }
        let d = model.dims();
        let per = batch.div_ceil(self.shards.len());
        for s in &mut self.shards {
            *s = TrainShard::new(&d, per);
        }
        self.cap = per * self.shards.len();
        let kab = self.cap * d.k * d.a;
        self.mu = vec![0.0; kab];
        self.log_std = vec![0.0; kab];
        self.value = vec![0.0; self.cap];
        self.q = vec![0.0; self.cap];
    }
}

impl ActorCritic {
    /// One teacher-forced pass over `obs [B, 36]` (raw; normalised inside) and the action
    /// chunks `actions [B, k, 8]`: μ and log σ of every a_i given s and a_{<i}, V(s), and, if
    /// `with_q`, Q(s, a₁..a_k). Caches what [`backward`](Self::backward) needs.
    ///
    /// Without `with_q` the decoder runs k tokens instead of k + 1 (the token of a_k only
    /// feeds Q) and `Heads::q` is empty.
    pub fn forward_train<'w>(
        &self,
        ws: &'w mut TrainWorkspace,
        obs: &[f32],
        actions: &[f32],
        with_q: bool,
    ) -> Result<Heads<'w>, NnError> {
        if ws.fingerprint != self.fingerprint() {
            return Err(NnError::WorkspaceMismatch);
        }
        let d = self.dims();
        let b = self.batch_of(obs)?;
        NnError::check_len("actions", b * d.k * d.a, actions.len())?;
        ws.reserve(self, b);
        ws.ready = false;
        let per = b.div_ceil(ws.shards.len()).max(1);
        let (ka, o) = (d.k * d.a, OBS_DIM);
        let used = b.div_ceil(per);
        let job = |(i, s): (usize, &mut TrainShard)| {
            let (lo, hi) = (i * per, ((i + 1) * per).min(b));
            s.forward(
                self,
                &obs[lo * o..hi * o],
                &actions[lo * ka..hi * ka],
                with_q,
            );
        };
        for s in &mut ws.shards[used..] {
            s.n = 0;
        }
        if used <= 1 {
            ws.shards.iter_mut().take(used).enumerate().for_each(job);
        } else {
            ws.shards[..used].par_iter_mut().enumerate().for_each(job);
        }
        for (i, s) in ws.shards[..used].iter().enumerate() {
            let (lo, n) = (i * per, s.n);
            ws.mu[lo * ka..(lo + n) * ka].copy_from_slice(&s.mu[..n * ka]);
            ws.log_std[lo * ka..(lo + n) * ka].copy_from_slice(&s.log_std[..n * ka]);
            ws.value[lo..lo + n].copy_from_slice(&s.value[..n]);
            if with_q {
                ws.q[lo..lo + n].copy_from_slice(&s.q[..n]);
            }
        }
        (ws.batch, ws.per, ws.with_q, ws.ready) = (b, per, with_q, true);
        Ok(Heads {
            mu: &ws.mu[..b * ka],
            log_std: &ws.log_std[..b * ka],
            value: &ws.value[..b],
            q: if with_q { &ws.q[..b] } else { &[] },
        })
    }

    /// Backward of the last [`forward_train`](Self::forward_train) on `ws`, which must have
    /// run with these same parameters. Accumulates (`+=`) dL/dθ into `grads` (the slab
    /// layout). An empty slice in `d` means "no gradient" for that head (its backward is
    /// skipped).
    pub fn backward(
        &self,
        ws: &mut TrainWorkspace,
        d: &HeadGrads<'_>,
        grads: &mut [f32],
    ) -> Result<(), NnError> {
        if ws.fingerprint != self.fingerprint() {
            return Err(NnError::WorkspaceMismatch);
        }
        if !ws.ready {
            return Err(NnError::NoForward);
        }
        let dims = self.dims();
        let (b, per, ka) = (ws.batch, ws.per, dims.k * dims.a);
        NnError::check_len("grads", self.num_params(), grads.len())?;
        for (what, s, len) in [
            ("d_mu", d.mu, b * ka),
            ("d_log_std", d.log_std, b * ka),
            ("d_value", d.value, b),
            ("d_q", d.q, b),
        ] {
            if !s.is_empty() {
                NnError::check_len(what, len, s.len())?;
            }
        }
        if !d.q.is_empty() && !ws.with_q {
            return Err(NnError::NoQ);
        }
        let used = if b == 0 { 0 } else { b.div_ceil(per) };
        let part = |s: &'_ [f32], i: usize, unit: usize| -> std::ops::Range<usize> {
            if s.is_empty() {
                0..0
            } else {
                i * per * unit..((i + 1) * per).min(b) * unit
            }
        };
        let shard_grads = |i: usize| HeadGrads {
            mu: &d.mu[part(d.mu, i, ka)],
            log_std: &d.log_std[part(d.log_std, i, ka)],
            value: &d.value[part(d.value, i, 1)],
            q: &d.q[part(d.q, i, 1)],
        };
        if used <= 1 {
            if let Some(s) = ws.shards.first_mut() {
                s.backward(self, &shard_grads(0), grads);
            }
            return Ok(());
        }
        let np = self.num_params();
        let (first, rest) = ws.shards[..used].split_at_mut(1);
        rayon::join(
            || first[0].backward(self, &shard_grads(0), grads),
            || {
                rest.par_iter_mut().enumerate().for_each(|(i, s)| {
                    let mut g = std::mem::take(&mut s.grads);
                    g.resize(np, 0.0);
                    g.fill(0.0);
                    s.backward(self, &shard_grads(i + 1), &mut g);
                    s.grads = g;
                })
            },
        );
        for s in rest.iter() {
            add_assign(grads, &s.grads);
        }
        Ok(())
    }
}
