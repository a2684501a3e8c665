//! Inference: [`ActorCritic::act`] samples (or takes the mean of) a whole action chunk
//! autoregressively with a KV cache, and [`ActorCritic::value`] runs the encoder and V head
//! only. Buffers are sized once per batch capacity; after the first call at the largest batch
//! no call allocates.
//!
//! The encoder runs once for all B·5 tokens (one matmul per linear layer). The decoder then
//! takes k steps; step t feeds one token per sample (start, then the embedding of the action
//! sampled at step t − 1), appends its keys/values to the per-layer cache and attends over the
//! t + 1 cached positions, so the chunk costs k single-token passes instead of k growing
//! re-computations (`1 + 2 + … + k` tokens). Cross-attention keys/values are computed once per
//! layer from the encoder output. The residual stream is updated in place; nothing is cached
//! for a backward.

use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;

use super::attention::{attention_forward, AttnDims};
use super::config::ENC_TOKENS as E;
use super::model::{sigmoid, ActMode, ActorCritic, Dims, NnError, HALF_LN_2PI};
use super::ops::{add_bias, gelu_inplace};
use crate::layout::{OBS_DIM, OBS_GROUPS};

/// One shard's inference buffers, for up to `cap` samples.
struct InferShard {
    cap: usize,
    xn: Vec<f32>,         // [n, OBS]
    x: Vec<f32>,          // [n·E, C]  encoder residual stream (in place)
    h: Vec<f32>,          // [n·E, C]  LN output
    wide: Vec<f32>,       // [n·E, max(3C, F)]  QKV or feed-forward hidden
    y: Vec<f32>,          // [n·E, C]  attention output
    mean: Vec<f32>,       // [n·E]  LN statistics (unused, the kernel writes them)
    rstd: Vec<f32>,       // [n·E]
    enc_out: Vec<f32>,    // [n·E, C]
    hid: Vec<f32>,        // [n, Hh]  V head hidden
    ckv: Vec<Vec<f32>>,   // Ld × [n·E, 2C]  cross-attention keys | values
    cache: Vec<Vec<f32>>, // Ld × [n·k, 2C]  self-attention keys | values of steps 0..t
    xt: Vec<f32>,         // [n, C]  decoder residual stream of the current token
    ht: Vec<f32>,         // [n, C]
    qt: Vec<f32>,         // [n, C]  cross-attention query
    yt: Vec<f32>,         // [n, C]
    pi: Vec<f32>,         // [n, 2A]
    // outputs
    actions: Vec<f32>, // [n, k, A]
    logp: Vec<f32>,    // [n]
    value: Vec<f32>,   // [n]
}

impl InferShard {
    fn new(d: &Dims, cap: usize) -> Self {
        let (c, re) = (d.c, cap * E);
        Self {
            cap,
            xn: vec![0.0; cap * OBS_DIM],
            x: vec![0.0; re * c],
            h: vec![0.0; re * c],
            wide: vec![0.0; re * (3 * c).max(d.f)],
            y: vec![0.0; re * c],
            mean: vec![0.0; re],
            rstd: vec![0.0; re],
            enc_out: vec![0.0; re * c],
            hid: vec![0.0; cap * d.hh],
            ckv: (0..d.dec_layers).map(|_| vec![0.0; re * 2 * c]).collect(),
            cache: (0..d.dec_layers)
                .map(|_| vec![0.0; cap * d.k * 2 * c])
                .collect(),
            xt: vec![0.0; cap * c],
            ht: vec![0.0; cap * c],
            qt: vec![0.0; cap * c],
            yt: vec![0.0; cap * c],
            pi: vec![0.0; cap * 2 * d.a],
            actions: vec![0.0; cap * d.k * d.a],
            logp: vec![0.0; cap],
            value: vec![0.0; cap],
        }
    }

    /// Encoder over `n` samples into `enc_out`, and V(s) into `value`.
    fn encode(&mut self, m: &ActorCritic, obs: &[f32]) {
        let (p, net, d) = (m.params(), m.net(), m.dims());
        let n = obs.len() / OBS_DIM;
        let (c, f, rows) = (d.c, d.f, n * E);
        m.obs_norm().normalize(obs, &mut self.xn[..n * OBS_DIM]);
        for (g, grp) in OBS_GROUPS.iter().enumerate() {
            net.embed[g].forward(
                p,
                &mut self.x[g * c..],
                E * c,
                &self.xn[grp.offset..],
                OBS_DIM,
                n,
                false,
            );
            add_bias(
                &mut self.x[g * c..],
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
        let x = &mut self.x[..rows * c];
        for blk in &net.enc {
            blk.ln1
                .forward(p, &mut self.h, x, &mut self.mean, &mut self.rstd, rows);
            blk.qkv
                .forward(p, &mut self.wide, 3 * c, &self.h, c, rows, false);
            let qkv = &self.wide;
            attention_forward(
                &mut self.y,
                qkv,
                3 * c,
                &qkv[c..],
                &qkv[2 * c..],
                3 * c,
                &mut [],
                dims,
            );
            blk.out.forward(p, x, c, &self.y, c, rows, true);
            blk.ln2
                .forward(p, &mut self.h, x, &mut self.mean, &mut self.rstd, rows);
            blk.fc1
                .forward(p, &mut self.wide, f, &self.h, c, rows, false);
            gelu_inplace(&mut self.wide[..rows * f]);
            blk.fc2.forward(p, x, c, &self.wide, f, rows, true);
        }
        net.enc_ln.forward(
            p,
            &mut self.enc_out,
            x,
            &mut self.mean,
            &mut self.rstd,
            rows,
        );
        let hh = d.hh;
        net.v
            .fc1
            .forward(p, &mut self.hid, hh, &self.enc_out, E * c, n, false);
        gelu_inplace(&mut self.hid[..n * hh]);
        net.v
            .fc2
            .forward(p, &mut self.value, 1, &self.hid, hh, n, false);
    }

    /// Decodes a chunk for the `n` encoded samples. `noise [n, k, A]` holds the standard
    /// normal draws (empty: mean actions).
    fn decode(&mut self, m: &ActorCritic, n: usize, noise: &[f32]) {
        let (p, net, d) = (m.params(), m.net(), m.dims());
        let (c, f, k, a) = (d.c, d.f, d.k, d.a);
        for (blk, ckv) in net.dec.iter().zip(&mut self.ckv) {
            blk.ckv
                .forward(p, ckv, 2 * c, &self.enc_out, c, n * E, false);
        }
        let (lo, span) = (d.log_std_min, d.log_std_max - d.log_std_min);
        let start = &p[net.start..net.start + c];
        for b in 0..n {
            self.xt[b * c..(b + 1) * c].copy_from_slice(start);
        }
        self.logp[..n].fill(0.0);
        let cross = AttnDims {
            n,
            tq: 1,
            tk: E,
            kv_rows: E,
            heads: d.h,
            dh: d.dh,
            causal: false,
        };
        for t in 0..k {
            let xt = &mut self.xt[..n * c];
            let selfd = AttnDims {
                n,
                tq: 1,
                tk: t + 1,
                kv_rows: k,
                heads: d.h,
                dh: d.dh,
                causal: false,
            };
            for ((blk, ckv), cache) in net.dec.iter().zip(&self.ckv).zip(&mut self.cache) {
                // Causal self-attention over the cached steps 0..=t.
                blk.ln1
                    .forward(p, &mut self.ht, xt, &mut self.mean, &mut self.rstd, n);
                blk.qkv
                    .forward(p, &mut self.wide, 3 * c, &self.ht, c, n, false);
                for b in 0..n {
                    cache[(b * k + t) * 2 * c..][..2 * c]
                        .copy_from_slice(&self.wide[b * 3 * c + c..][..2 * c]);
                }
                attention_forward(
                    &mut self.yt,
                    &self.wide,
                    3 * c,
                    cache,
                    &cache[c..],
                    2 * c,
                    &mut [],
                    selfd,
                );
                blk.out.forward(p, xt, c, &self.yt, c, n, true);
                // Cross-attention to the encoder output.
                blk.ln2
                    .forward(p, &mut self.ht, xt, &mut self.mean, &mut self.rstd, n);
                blk.cq.forward(p, &mut self.qt, c, &self.ht, c, n, false);
                attention_forward(
                    &mut self.yt,
                    &self.qt,
                    c,
                    ckv,
                    &ckv[c..],
                    2 * c,
                    &mut [],
                    cross,
                );
                blk.cout.forward(p, xt, c, &self.yt, c, n, true);
                // Feed-forward.
                blk.ln3
                    .forward(p, &mut self.ht, xt, &mut self.mean, &mut self.rstd, n);
                blk.fc1.forward(p, &mut self.wide, f, &self.ht, c, n, false);
                gelu_inplace(&mut self.wide[..n * f]);
                blk.fc2.forward(p, xt, c, &self.wide, f, n, true);
            }
            net.dec_ln
                .forward(p, &mut self.ht, xt, &mut self.mean, &mut self.rstd, n);
            net.pi
                .forward(p, &mut self.pi, 2 * a, &self.ht, c, n, false);
            // a_{t+1} = μ + σ·ε; log π accumulates −ε²/2 − log σ − ln(2π)/2 per dimension.
            for b in 0..n {
                let raw = &self.pi[b * 2 * a..(b + 1) * 2 * a];
                let out = &mut self.actions[(b * k + t) * a..][..a];
                let mut lp = 0.0;
                for j in 0..a {
                    let log_std = lo + span * sigmoid(raw[a + j]);
                    let eps = if noise.is_empty() {
                        0.0
                    } else {
                        noise[(b * k + t) * a + j]
                    };
                    out[j] = raw[j] + log_std.exp() * eps;
                    lp -= 0.5 * eps * eps + log_std + HALF_LN_2PI;
                }
                self.logp[b] += lp;
            }
            if t + 1 < k {
                // Next token: W_act·a_{t+1} + pos_embed[t] (rows of `actions` at stride k·A).
                let acts = &self.actions[t * a..];
                net.act_embed.forward(p, xt, c, acts, k * a, n, false);
                add_bias(xt, c, &p[net.pos_embed + t * c..][..c], n);
            }
        }
    }
}

/// Inference buffers for batches up to a capacity, split over a number of shards (threads).
pub struct InferWorkspace {
    fingerprint: u64,
    shards: Vec<InferShard>,
    cap: usize,
    noise: Vec<f32>, // [B, k, A] standard normal draws of one call
}

impl InferWorkspace {
    /// Buffers for batches of up to `batch` samples, split over `threads` shards that run on
    /// the current rayon pool (with 1 thread everything runs on the caller's thread).
    pub fn new(model: &ActorCritic, batch: usize, threads: usize) -> Self {
        let d = model.dims();
        let mut ws = Self {
            fingerprint: model.fingerprint(),
            shards: (0..threads.max(1))
                .map(|_| InferShard::new(&d, 0))
                .collect(),
            cap: 0,
            noise: Vec::new(),
        };
        ws.reserve(model, batch);
        ws
    }

    /// Shards (threads) a batch is split over.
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
            *s = InferShard::new(&d, per);
        }
        self.cap = per * self.shards.len();
        self.noise = vec![0.0; self.cap * d.k * d.a];
    }

    /// Runs `job(shard, first sample, samples)` over the shards that hold part of a batch of
    /// `b`, in parallel when there is more than one.
    fn for_shards(&mut self, b: usize, job: impl Fn(&mut InferShard, usize, usize) + Sync + Send) {
        if b == 0 {
            return;
        }
        let per = b.div_ceil(self.shards.len());
        let used = b.div_ceil(per);
        let run = |(i, s): (usize, &mut InferShard)| {
            let lo = i * per;
            debug_assert!(per <= s.cap);
            job(s, lo, (b - lo).min(per));
        };
        if used == 1 {
            run((0, &mut self.shards[0]));
        } else {
            self.shards[..used].par_iter_mut().enumerate().for_each(run);
        }
    }
}

impl ActorCritic {
    /// Acts for a batch of raw observations `obs [B, 36]`: writes the action chunks
    /// `actions [B, k, 8]`, their log-probability `logp [B]` = log π(a₁..a_k | s) (the sum over
    /// the chunk's k·8 Gaussian dimensions) and `value [B]` = V(s).
    ///
    /// [`ActMode::Sample`] draws ε ~ N(0, 1) from the given generator on the calling thread
    /// (so results do not depend on the number of shards); [`ActMode::Mean`] takes ε = 0.
    /// No allocation once `ws` has served a batch this large.
    pub fn act(
        &self,
        ws: &mut InferWorkspace,
        obs: &[f32],
        mode: ActMode<'_>,
        actions: &mut [f32],
        logp: &mut [f32],
        value: &mut [f32],
    ) -> Result<(), NnError> {
        if ws.fingerprint != self.fingerprint() {
            return Err(NnError::WorkspaceMismatch);
        }
        let d = self.dims();
        let b = self.batch_of(obs)?;
        let ka = d.k * d.a;
        NnError::check_len("actions", b * ka, actions.len())?;
        NnError::check_len("logp", b, logp.len())?;
        NnError::check_len("value", b, value.len())?;
        ws.reserve(self, b);
        let sample = match mode {
            ActMode::Sample(rng) => {
                for e in &mut ws.noise[..b * ka] {
                    *e = StandardNormal.sample(&mut *rng);
                }
                true
            }
            ActMode::Mean => false,
        };
        let noise = std::mem::take(&mut ws.noise);
        ws.for_shards(b, |s, lo, n| {
            s.encode(self, &obs[lo * OBS_DIM..(lo + n) * OBS_DIM]);
            s.decode(
                self,
                n,
                if sample {
                    &noise[lo * ka..(lo + n) * ka]
                } else {
                    &[]
                },
            );
        });
        ws.noise = noise;
        let per = if b == 0 {
            1
        } else {
            b.div_ceil(ws.shards.len())
        };
        for (i, s) in ws.shards.iter().enumerate().take(b.div_ceil(per)) {
            let (lo, n) = (i * per, (b - i * per).min(per));
            actions[lo * ka..(lo + n) * ka].copy_from_slice(&s.actions[..n * ka]);
            logp[lo..lo + n].copy_from_slice(&s.logp[..n]);
            value[lo..lo + n].copy_from_slice(&s.value[..n]);
        }
        Ok(())
    }

    /// V(s) only (encoder and V head, no decoder): bootstrap values, and ArCHer's
    /// `V_target(s')` on a target model. `obs [B, 36]` raw, `value [B]`.
    pub fn value(
        &self,
        ws: &mut InferWorkspace,
        obs: &[f32],
        value: &mut [f32],
    ) -> Result<(), NnError> {
        if ws.fingerprint != self.fingerprint() {
            return Err(NnError::WorkspaceMismatch);
        }
        let b = self.batch_of(obs)?;
        NnError::check_len("value", b, value.len())?;
        ws.reserve(self, b);
        ws.for_shards(b, |s, lo, n| {
            s.encode(self, &obs[lo * OBS_DIM..(lo + n) * OBS_DIM])
        });
        let per = if b == 0 {
            1
        } else {
            b.div_ceil(ws.shards.len())
        };
        for (i, s) in ws.shards.iter().enumerate().take(b.div_ceil(per)) {
            let (lo, n) = (i * per, (b - i * per).min(per));
            value[lo..lo + n].copy_from_slice(&s.value[..n]);
        }
        Ok(())
    }
}
