//! Inference: [`ActorCritic::act`] samples (or takes the mean of) a whole action chunk
//! autoregressively with a KV cache, and [`ActorCritic::value`] runs the encoder and V head
//! only. Buffers are sized once per batch capacity; after the first call at the largest batch
//! no call allocates.
//!
//! The encoder runs once for all B·5 tokens (one matmul per linear layer). The decoder then
//! takes k steps; step t feeds one token per sample (start, then the embedding of the action
//! drawn at step t − 1), appends its keys/values to the per-layer cache and attends over the
//! t + 1 cached positions, so a chunk costs k single-token passes instead of re-running
//! `1 + 2 + … + k` tokens. Cross-attention keys/values are computed once per layer from the
//! encoder output. Residual streams are updated in place; nothing is kept for a backward.
//! Layout as in training: feature-major, token-major rows, samples padded to [`LANES`].

use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;

use super::attention::{attention_forward, AttnDims, LANES};
use super::config::ENC_TOKENS as E;
use super::model::{shard_size, sigmoid, ActMode, ActorCritic, Dims, NnError, HALF_LN_2PI};
use super::ops::{add_bias, fm, sm};
use super::simd::{exp_fast, simd_fn};
use crate::layout::{OBS_DIM, OBS_GROUPS};

/// One shard's inference buffers, for up to `cap` samples (padded count `np`).
struct InferShard {
    cap: usize,
    xn: Vec<f32>,         // [np, OBS] sample-major
    x: Vec<f32>,          // [C, ne]  encoder residual stream (in place)
    h: Vec<f32>,          // [C, ne]  LN output
    wide: Vec<f32>,       // [max(3C, F), ne]  QKV or feed-forward hidden
    y: Vec<f32>,          // [C, ne]  attention output
    mean: Vec<f32>,       // [ne]  LN statistics (not needed afterwards)
    rstd: Vec<f32>,       // [ne]
    enc_out: Vec<f32>,    // [C, ne]
    hid: Vec<f32>,        // [Hh, np]  V head hidden
    ckv: Vec<Vec<f32>>,   // Ld × [2C, ne]  cross-attention keys | values
    cache: Vec<Vec<f32>>, // Ld × [2C, k·np]  self-attention keys | values of steps 0..t
    xt: Vec<f32>,         // [C, np]  decoder residual stream of the current token
    ht: Vec<f32>,         // [C, np]
    qt: Vec<f32>,         // [C, np]  cross-attention query
    yt: Vec<f32>,         // [C, np]
    pi: Vec<f32>,         // [2A, np]
    v_out: Vec<f32>,      // [1, np]
    // outputs, sample-major, padded
    actions: Vec<f32>, // [np, k, A]
    logp: Vec<f32>,    // [np]
}

impl InferShard {
    fn new(d: &Dims, cap: usize) -> Self {
        let (c, ne) = (d.c, cap * E);
        Self {
            cap,
            xn: vec![0.0; cap * OBS_DIM],
            x: vec![0.0; c * ne],
            h: vec![0.0; c * ne],
            wide: vec![0.0; (3 * c).max(d.f) * ne],
            y: vec![0.0; c * ne],
            mean: vec![0.0; ne],
            rstd: vec![0.0; ne],
            enc_out: vec![0.0; c * ne],
            hid: vec![0.0; d.hh * cap],
            ckv: (0..d.dec_layers).map(|_| vec![0.0; 2 * c * ne]).collect(),
            cache: (0..d.dec_layers).map(|_| vec![0.0; 2 * c * d.k * cap]).collect(),
            xt: vec![0.0; c * cap],
            ht: vec![0.0; c * cap],
            qt: vec![0.0; c * cap],
            yt: vec![0.0; c * cap],
            pi: vec![0.0; 2 * d.a * cap],
            v_out: vec![0.0; cap],
            actions: vec![0.0; cap * d.k * d.a],
            logp: vec![0.0; cap],
        }
    }

    /// Encoder over the `n` samples of `obs` (padded to `np`) into `enc_out`, and V(s) into
    /// `v_out`. Returns `np`.
    fn encode(&mut self, m: &ActorCritic, obs: &[f32]) -> usize {
        let (p, net, d) = (m.params(), m.net(), m.dims());
        let n = obs.len() / OBS_DIM;
        let np = n.next_multiple_of(LANES);
        debug_assert!(np <= self.cap);
        let (c, f, hh, ne) = (d.c, d.f, d.hh, E * np);
        m.obs_norm().normalize(obs, &mut self.xn[..n * OBS_DIM]);
        self.xn[n * OBS_DIM..np * OBS_DIM].fill(0.0);
        for (g, grp) in OBS_GROUPS.iter().enumerate() {
            let x = sm(&self.xn[grp.offset..], np, grp.len, OBS_DIM);
            net.embed[g].forward(p, &mut self.x[g * np..], ne, x, false);
            add_bias(&mut self.x[g * np..], ne, &p[net.type_embed + g * c..][..c], np);
        }
        let dims = AttnDims { n: np, tq: E, tk: E, heads: d.h, dh: d.dh, causal: false };
        let x = &mut self.x[..c * ne];
        for blk in &net.enc {
            blk.ln1.forward(p, &mut self.h, x, &mut self.mean, &mut self.rstd, ne);
            blk.qkv.forward(p, &mut self.wide, ne, fm(&self.h, ne, c, ne), false);
            let (q, kv) = self.wide[..3 * c * ne].split_at(c * ne);
            let (k, v) = kv.split_at(c * ne);
            attention_forward(&mut self.y, ne, q, ne, k, v, ne, &mut [], dims);
            blk.out.forward(p, x, ne, fm(&self.y, ne, c, ne), true);
            blk.ln2.forward(p, &mut self.h, x, &mut self.mean, &mut self.rstd, ne);
            blk.fc1.forward_gelu_inplace(p, &mut self.wide[..f * ne], fm(&self.h, ne, c, ne));
            blk.fc2.forward(p, x, ne, fm(&self.wide, ne, f, ne), true);
        }
        net.enc_ln.forward(p, &mut self.enc_out, x, &mut self.mean, &mut self.rstd, ne);
        net.v.fc1.forward_gelu_inplace(p, &mut self.hid[..hh * np], fm(&self.enc_out, np, c, ne));
        net.v.fc2.forward(p, &mut self.v_out, np, fm(&self.hid, np, hh, np), false);
        np
    }

    /// Decodes a chunk for the `n` encoded samples (padded to `np`). `noise [n, k, A]` holds
    /// the standard normal draws (empty: mean actions).
    fn decode(&mut self, m: &ActorCritic, n: usize, np: usize, noise: &[f32]) {
        let (p, net, d) = (m.params(), m.net(), m.dims());
        let (c, f, k, a, ne) = (d.c, d.f, d.k, d.a, E * np);
        for (blk, ckv) in net.dec.iter().zip(&mut self.ckv) {
            blk.ckv.forward(p, ckv, ne, fm(&self.enc_out, ne, c, ne), false);
        }
        for (fi, &s) in p[net.start..net.start + c].iter().enumerate() {
            self.xt[fi * np..(fi + 1) * np].fill(s);
        }
        self.logp[..np].fill(0.0);
        self.actions[n * k * a..np * k * a].fill(0.0);
        let cross = AttnDims { n: np, tq: 1, tk: E, heads: d.h, dh: d.dh, causal: false };
        let kn = k * np; // feature stride of the KV cache
        for t in 0..k {
            let xt = &mut self.xt[..c * np];
            let selfd = AttnDims { n: np, tq: 1, tk: t + 1, heads: d.h, dh: d.dh, causal: false };
            for ((blk, ckv), cache) in net.dec.iter().zip(&self.ckv).zip(&mut self.cache) {
                // Self-attention over the cached steps 0..=t.
                blk.ln1.forward(p, &mut self.ht, xt, &mut self.mean, &mut self.rstd, np);
                blk.qkv.forward(p, &mut self.wide, np, fm(&self.ht, np, c, np), false);
                for e in 0..2 * c {
                    let src = &self.wide[(c + e) * np..(c + e + 1) * np];
                    cache[e * kn + t * np..e * kn + (t + 1) * np].copy_from_slice(src);
                }
                let (ck, cv) = cache.split_at(c * kn);
                attention_forward(&mut self.yt, np, &self.wide[..c * np], np, ck, cv, kn, &mut [], selfd);
                blk.out.forward(p, xt, np, fm(&self.yt, np, c, np), true);
                // Cross-attention to the encoder output.
                blk.ln2.forward(p, &mut self.ht, xt, &mut self.mean, &mut self.rstd, np);
                blk.cq.forward(p, &mut self.qt, np, fm(&self.ht, np, c, np), false);
                let (ek, ev) = ckv[..2 * c * ne].split_at(c * ne);
                attention_forward(&mut self.yt, np, &self.qt, np, ek, ev, ne, &mut [], cross);
                blk.cout.forward(p, xt, np, fm(&self.yt, np, c, np), true);
                // Feed-forward.
                blk.ln3.forward(p, &mut self.ht, xt, &mut self.mean, &mut self.rstd, np);
                blk.fc1.forward_gelu_inplace(p, &mut self.wide[..f * np], fm(&self.ht, np, c, np));
                blk.fc2.forward(p, xt, np, fm(&self.wide, np, f, np), true);
            }
            net.dec_ln.forward(p, &mut self.ht, xt, &mut self.mean, &mut self.rstd, np);
            net.pi.forward(p, &mut self.pi, np, fm(&self.ht, np, c, np), false);
            let (lo, span) = (d.log_std_min, d.log_std_max - d.log_std_min);
            sample_step(&self.pi, np, n, a, k, t, lo, span, noise, &mut self.actions, &mut self.logp);
            if t + 1 < k {
                // Next token: W_act·a_{t+1} + pos_embed[t].
                let acts = sm(&self.actions[t * a..], np, a, k * a);
                net.act_embed.forward(p, xt, np, acts, false);
                add_bias(xt, np, &p[net.pos_embed + t * c..][..c], np);
            }
        }
    }
}

simd_fn! {
    /// The Gaussian head of decode step `t` for `n` samples: from the raw head output
    /// `pi [2A, np]` (μ | r), `log σ = lo + span·sigmoid(r)`, `a = μ + σ·ε` into
    /// `actions[b, t, :]`, and `log π += −ε²/2 − log σ − ln(2π)/2` per dimension.
    fn sample_step(
        pi: &[f32],
        np: usize,
        n: usize,
        a: usize,
        k: usize,
        t: usize,
        lo: f32,
        span: f32,
        noise: &[f32], // [n, k, A] or empty (ε = 0)
        actions: &mut [f32], // [np, k, A]
        logp: &mut [f32],    // [np]
    ) {
        for j in 0..a {
            let (mu, raw) = (&pi[j * np..j * np + n], &pi[(a + j) * np..(a + j) * np + n]);
            for b in 0..n {
                let log_std = lo + span * sigmoid(raw[b]);
                let at = (b * k + t) * a + j;
                let eps = if noise.is_empty() { 0.0 } else { noise[at] };
                actions[at] = mu[b] + exp_fast(log_std) * eps;
                logp[b] -= 0.5 * eps * eps + log_std + HALF_LN_2PI;
            }
        }
    }
}

/// Largest micro-shard (samples) of an inference pass: 112, an odd number of lane blocks as
/// the training pass's [`MICRO_BATCH`](super::MICRO_BATCH) and for the same reason; larger
/// than it because inference keeps no activations for a backward (its working set per sample
/// is a fraction of training's), and the actor's batch of 64 stays one micro-shard.
pub const INFER_MICRO_BATCH: usize = 112;

/// Inference buffers for batches up to a capacity. As in training, a batch is cut into
/// micro-shards of at most [`INFER_MICRO_BATCH`] samples with their own buffers, and each
/// thread runs a contiguous run of them.
pub struct InferWorkspace {
    fingerprint: u64,
    threads: usize,
    micro_cap: usize,
    shards: Vec<InferShard>,
    cap: usize,
    noise: Vec<f32>, // [B, k, A] standard normal draws of one call
    /// Bytes copied from the shards' buffers into callers' output slices since the last
    /// [`take_copied_bytes`](Self::take_copied_bytes) (the actor's outputs are computed in the
    /// shards, then copied into the loaned action sample).
    copied_bytes: u64,
}

impl InferWorkspace {
    /// Buffers for batches of up to `batch` samples, on the caller's thread.
    pub fn new(model: &ActorCritic, batch: usize) -> Self {
        Self::with_threads(model, batch, 1)
    }

    /// Buffers for batches of up to `batch` samples, split over `threads` threads that run on
    /// the current rayon pool (use `ThreadPool::install` to bound it). The first call on each
    /// pool thread also lets faer allocate its thread-local matmul packing buffer, once.
    pub fn with_threads(model: &ActorCritic, batch: usize, threads: usize) -> Self {
        let mut ws = Self {
            fingerprint: model.fingerprint(),
            threads: threads.max(1),
            micro_cap: 0,
            shards: Vec::new(),
            cap: 0,
            noise: Vec::new(),
            copied_bytes: 0,
        };
        ws.reserve(model, batch);
        ws
    }

    /// Threads a batch is split over.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Largest batch served without allocating.
    pub fn capacity(&self) -> usize {
        self.cap
    }

    /// Bytes [`ActorCritic::act`] and [`ActorCritic::value`] copied into their output slices
    /// since the last call; resets the count.
    pub fn take_copied_bytes(&mut self) -> u64 {
        std::mem::take(&mut self.copied_bytes)
    }

    fn reserve(&mut self, model: &ActorCritic, batch: usize) {
        if batch <= self.cap {
            return;
        }
        let d = model.dims();
        self.micro_cap = shard_size(batch, self.threads).min(INFER_MICRO_BATCH);
        let count = batch.div_ceil(self.micro_cap).max(self.threads);
        self.shards = (0..count).map(|_| InferShard::new(&d, self.micro_cap)).collect();
        self.cap = batch;
        self.noise = vec![0.0; batch * d.k * d.a];
    }

    /// Runs `job(shard, first sample, samples)` over the micro-shards of a batch of `b`, the
    /// runs of different threads in parallel; returns the micro-shard size used.
    fn for_shards(&mut self, b: usize, job: impl Fn(&mut InferShard, usize, usize) + Sync + Send) -> usize {
        let micro = shard_size(b, self.threads).min(self.micro_cap);
        let count = b.div_ceil(micro);
        let per_thread = count.div_ceil(self.threads).max(1);
        let run = |j: usize, s: &mut InferShard| {
            let lo = j * micro;
            job(s, lo, (b - lo).min(micro));
        };
        if count <= per_thread {
            self.shards[..count].iter_mut().enumerate().for_each(|(j, s)| run(j, s));
        } else {
            self.shards[..count]
                .par_chunks_mut(per_thread)
                .enumerate()
                .for_each(|(ti, chunk)| chunk.iter_mut().enumerate().for_each(|(jj, s)| run(ti * per_thread + jj, s)));
        }
        micro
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
        let per = ws.for_shards(b, |s, lo, n| {
            let np = s.encode(self, &obs[lo * OBS_DIM..(lo + n) * OBS_DIM]);
            s.decode(self, n, np, if sample { &noise[lo * ka..(lo + n) * ka] } else { &[] });
        });
        ws.noise = noise;
        for (i, s) in ws.shards.iter().enumerate().take(b.div_ceil(per)) {
            let (lo, n) = (i * per, (b - i * per).min(per));
            actions[lo * ka..(lo + n) * ka].copy_from_slice(&s.actions[..n * ka]);
            logp[lo..lo + n].copy_from_slice(&s.logp[..n]);
            value[lo..lo + n].copy_from_slice(&s.v_out[..n]);
            ws.copied_bytes += (4 * n * (ka + 2)) as u64;
        }
        Ok(())
    }

    /// V(s) only (encoder and V head, no decoder): bootstrap values, and ArCHer's
    /// `V_target(s')` on a target model. `obs [B, 36]` raw, `value [B]`.
    pub fn value(&self, ws: &mut InferWorkspace, obs: &[f32], value: &mut [f32]) -> Result<(), NnError> {
        if ws.fingerprint != self.fingerprint() {
            return Err(NnError::WorkspaceMismatch);
        }
        let b = self.batch_of(obs)?;
        NnError::check_len("value", b, value.len())?;
        ws.reserve(self, b);
        let per = ws.for_shards(b, |s, lo, n| {
            s.encode(self, &obs[lo * OBS_DIM..(lo + n) * OBS_DIM]);
        });
        for (i, s) in ws.shards.iter().enumerate().take(b.div_ceil(per)) {
            let (lo, n) = (i * per, (b - i * per).min(per));
            value[lo..lo + n].copy_from_slice(&s.v_out[..n]);
            ws.copied_bytes += (4 * n) as u64;
        }
        Ok(())
    }
}
