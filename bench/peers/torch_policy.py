#!/usr/bin/env python3
"""PyTorch (CPU) running liftrl's model: the peer of `liftrl bench policy`.

The model is ours, loaded from a liftrl checkpoint with the README's PyTorch loader ("Checkpoints"
→ "The model"); `forward` below is that code, split at the encoder so that inference can run the
encoder once per chunk. Two figures, as `bench policy` measures them:

- inference, chunks/s at batch B: encoder once, then the decoder k times over the growing
  prefix [start, a₁ … a_i] (cross-attention keys and values computed once), sampling each action
  from N(μ_i, σ_i) and feeding it back; log π(chunk) and V(s) as outputs. Under
  `torch.inference_mode()`. This is the straightforward fast way to write it in PyTorch (the
  README's `act` recomputes the encoder k times; it is not timed);
- training, samples/s at minibatch M: one PPO minibatch step with liftrl's default loss settings
  (`Ppo::train_minibatch`): teacher-forced forward (no Q head), Gaussian log π(chunk), clipped
  surrogate (ε 0.2), entropy bonus 0.006 on the entropy per control step, clipped value loss
  (coefficient 1), backward, gradient-norm clip 1.0, `torch.optim.AdamW` (lr 1e-4, no weight
  decay; `foreach` implementation).

With --compile, the chunk sampler and the loss are wrapped in `torch.compile` (inductor, static
shapes; compiled samples draw from the default generator); eager mode otherwise.

Each figure is the median of --repeat timed runs of --seconds each, after a warm-up, on
`torch.set_num_threads(--threads)`. Inputs are synthetic of the right scale, as in ours.

  python bench/peers/torch_policy.py --checkpoint model.safetensors --threads 1 --json
  python bench/peers/torch_policy.py --check DIR    # the loader against the Rust model's outputs

`liftrl bench policy --save-model model.safetensors` writes the model it times; `--check` reads
the directory written by `LIFTRL_REF_DIR=DIR cargo test --release -p liftrl-shared -- --ignored
dump_reference`. Needs torch and safetensors (bench/peers/setup.sh --torch).
"""

import argparse
import json
import math
import os
import statistics
import time

GROUPS = [("joint_pos", 0, 9), ("joint_vel", 9, 9), ("cube_pos", 18, 3), ("goal", 21, 7), ("last_action", 28, 8)]


def imports():
    try:
        import torch
        import torch.nn.functional as F
        from safetensors import safe_open
        from safetensors.torch import load_file
    except ImportError as e:
        raise SystemExit("torch_policy.py: %s; run bench/peers/setup.sh --torch first (it installs torch and safetensors into bench/peers/.venv)" % e)
    return torch, F, safe_open, load_file


torch, F, safe_open, load_file = imports()


def load_liftrl(path):
    with safe_open(path, "pt") as f:
        meta = f.metadata()
    if meta.get("liftrl.format_version") != "1":
        raise SystemExit("torch_policy.py: %s is not a liftrl checkpoint of format version 1" % path)
    return json.loads(meta["liftrl.model_config"]), load_file(path)


class Model:
    """The README's `forward`, with the encoder and the decoder callable apart."""

    def __init__(self, cfg, t):
        self.cfg, self.t = cfg, t
        self.H, self.eps = cfg["n_heads"], cfg["ln_eps"]

    def lin(self, n, x, bias=True):
        return F.linear(x, self.t[n + ".weight"], self.t[n + ".bias"] if bias else None)

    def ln(self, n, x):
        return F.layer_norm(x, x.shape[-1:], self.t[n + ".weight"], self.t[n + ".bias"], self.eps)

    def ff(self, p, x, norm):
        return self.lin(p + "ff.fc2", F.gelu(self.lin(p + "ff.fc1", self.ln(p + norm, x)), approximate="tanh"))

    def mha(self, q, k, v, causal):  # [B, Tq, C], [B, Tk, C] → [B, Tq, C]
        B, Tq, C = q.shape
        H = self.H

        def split(z):
            return z.view(B, z.shape[1], H, C // H).transpose(1, 2)

        y = F.scaled_dot_product_attention(split(q), split(k), split(v), is_causal=causal)
        return y.transpose(1, 2).reshape(B, Tq, C)

    def encode(self, obs):
        """obs [B, 36] raw → memory [B, 5, C], V [B]."""
        cfg, t = self.cfg, self.t
        x = ((obs - t["obs_norm.mean"]) / (t["obs_norm.var"].sqrt() + cfg["obs_norm_eps"])).clamp(-cfg["obs_clip"], cfg["obs_clip"])
        tok = torch.stack([self.lin(f"enc.embed.{g}", x[:, o : o + n], bias=False) for g, o, n in GROUPS], 1) + t["enc.type_embed"]
        for l in range(cfg["enc_layers"]):
            p = f"enc.{l}."
            q, k, v = self.lin(p + "attn.qkv", self.ln(p + "ln1", tok)).chunk(3, -1)
            tok = tok + self.lin(p + "attn.out", self.mha(q, k, v, False))
            tok = tok + self.ff(p, tok, "ln2")
        mem = self.ln("enc.ln_f", tok)
        value = self.lin("head.v.fc2", F.gelu(self.lin("head.v.fc1", mem[:, 0]), approximate="tanh"))[:, 0]
        return mem, value

    def cross_kv(self, mem):
        return [self.lin(f"dec.{l}.cross_attn.kv", mem).chunk(2, -1) for l in range(self.cfg["dec_layers"])]

    def decode(self, kv, actions):
        """Cross-attention k, v per layer, actions [B, n, 8] (n ≤ k) → decoder output [B, n + 1, C]."""
        t = self.t
        B, n = actions.shape[:2]
        y = torch.cat([t["dec.start"].expand(B, 1, -1), self.lin("dec.act_embed", actions, bias=False) + t["dec.pos_embed"][:n]], 1)
        for l in range(self.cfg["dec_layers"]):
            p = f"dec.{l}."
            q, k, v = self.lin(p + "self_attn.qkv", self.ln(p + "ln1", y)).chunk(3, -1)
            y = y + self.lin(p + "self_attn.out", self.mha(q, k, v, True))
            ck, cv = kv[l]
            y = y + self.lin(p + "cross_attn.out", self.mha(self.lin(p + "cross_attn.q", self.ln(p + "ln2", y)), ck, cv, False))
            y = y + self.ff(p, y, "ln3")
        return self.ln("dec.ln_f", y)

    def gaussian(self, out):
        lo, hi = self.cfg["log_std_min"], self.cfg["log_std_max"]
        return self.lin("head.mu", out), lo + (hi - lo) * torch.sigmoid(self.lin("head.log_std", out))

    def forward(self, obs, actions, with_q=True):
        """The README's forward: mu, log_std [B, k, 8], V [B], Q [B] (or None), log π(chunk) [B]."""
        mem, value = self.encode(obs)
        K = actions.shape[1]
        out = self.decode(self.cross_kv(mem), actions)
        mu, log_std = self.gaussian(out[:, :K])
        q = self.lin("head.q.fc2", F.gelu(self.lin("head.q.fc1", out[:, K]), approximate="tanh"))[:, 0] if with_q else None
        logp = torch.distributions.Normal(mu, log_std.exp()).log_prob(actions).sum((1, 2))
        return mu, log_std, value, q, logp

    def act(self, obs, sample=True, generator=None):
        """One chunk per observation: actions [B, k, 8], log π(chunk) [B], V [B]."""
        K = self.cfg["chunk_len"]
        mem, value = self.encode(obs)
        kv = self.cross_kv(mem)
        B = obs.shape[0]
        a = torch.zeros(B, K, 8)
        logp = torch.zeros(B)
        for i in range(K):
            out = self.decode(kv, a[:, :i])  # prefix [start, a₁ … a_i] → output i gives a_{i+1}
            mu, log_std = self.gaussian(out[:, i])
            if sample:
                eps = torch.randn(mu.shape, generator=generator)
                a[:, i] = mu + log_std.exp() * eps
                logp += (-0.5 * eps * eps - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
            else:
                a[:, i] = mu
                logp += (-log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        return a, logp, value


def measure(what, units, seconds, repeat, step):
    step()  # the first call compiles (with --compile); not timed
    warm = time.perf_counter()
    while time.perf_counter() - warm < min(seconds / 4, 0.5):
        step()
    rates = []
    for r in range(repeat):
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            step()
            n += 1
        rates.append(n * units / (time.perf_counter() - t0))
        print("  %s run %d/%d: %.0f/s (%d calls)" % (what, r + 1, repeat, rates[-1], n), file=__import__("sys").stderr)
    return {"median": statistics.median(rates), "min": min(rates), "max": max(rates)}


def bench(a):
    cfg, t = load_liftrl(a.checkpoint)
    K, ka = cfg["chunk_len"], cfg["chunk_len"] * 8
    gen = torch.Generator().manual_seed(1)

    def uniform(*shape):
        return (torch.rand(*shape, generator=gen) * 2 - 1) * 1.7

    out = {
        "peer": "pytorch",
        "torch_version": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "threads": a.threads,
        "batch": a.batch,
        "minibatch": a.minibatch,
        "chunk_len": K,
        "repeat": a.repeat,
        "seconds": a.seconds,
        "compiled": a.compile,
    }
    if not a.train_only:
        model = Model(cfg, t)
        obs = uniform(a.batch, 36)
        act = torch.compile(lambda o: model.act(o, True, None), dynamic=False) if a.compile else (lambda o: model.act(o, True, gen))
        with torch.inference_mode():
            r = measure("inference", a.batch, a.seconds, a.repeat, lambda: act(obs))
        out.update(infer_chunks_per_s=r["median"], infer_chunks_per_s_min=r["min"], infer_chunks_per_s_max=r["max"])
    if not a.infer_only:
        params = {n: v.clone().requires_grad_(not n.startswith("obs_norm.")) for n, v in t.items()}
        model = Model(cfg, params)
        trainable = [v for n, v in params.items() if v.requires_grad and not n.startswith("head.q.")]
        opt = torch.optim.AdamW(trainable, lr=1e-4, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.0, foreach=True)
        b = a.minibatch
        obs = uniform(b, 36)
        with torch.no_grad():
            actions, logp_old, v_old = model.act(obs, True, gen)
        adv, returns = uniform(b), uniform(b)
        clip, ent_coef, vcoef = 0.2, 0.006, 1.0

        def loss_of(obs, actions, logp_old, v_old, adv, returns):
            mu, log_std, value, _, logp = model.forward(obs, actions, with_q=False)
            ratio = (logp - logp_old).exp()
            surrogate = -torch.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv).mean()
            entropy = (log_std + 0.5 * math.log(2 * math.pi * math.e)).sum((1, 2)).mean() / K
            v_clipped = v_old + (value - v_old).clamp(-clip, clip)
            value_loss = torch.max((value - returns) ** 2, (v_clipped - returns) ** 2).mean()
            return surrogate + vcoef * value_loss - ent_coef * entropy

        loss_fn = torch.compile(loss_of, dynamic=False) if a.compile else loss_of

        def step():
            loss = loss_fn(obs, actions, logp_old, v_old, adv, returns)
            opt.zero_grad(set_to_none=False)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(trainable, 1.0, foreach=True)
            opt.step()

        r = measure("training", b, a.seconds, a.repeat, step)
        out.update(train_samples_per_s=r["median"], train_samples_per_s_min=r["min"], train_samples_per_s_max=r["max"])
    out["loadavg_1min"] = os.getloadavg()[0]
    return out


def check(ref_dir):
    """The loader against outputs the Rust model wrote: forward at given actions, and the
    greedy chunk (autoregressive, means fed back)."""
    cfg, t = load_liftrl(os.path.join(ref_dir, "model.safetensors"))
    r = json.load(open(os.path.join(ref_dir, "outputs.json")))
    m = Model(cfg, t)
    K = cfg["chunk_len"]
    obs = torch.tensor(r["obs"], dtype=torch.float32).reshape(-1, 36)
    actions = torch.tensor(r["actions"], dtype=torch.float32).reshape(obs.shape[0], K, 8)
    worst = 0.0
    with torch.no_grad():
        mu, log_std, value, q, logp = m.forward(obs, actions)
        greedy, _, _ = m.act(obs, sample=False)
    for name, mine, ref in [("mu", mu, r["mu"]), ("log_std", log_std, r["log_std"]), ("value", value, r["value"]), ("q", q, r["q"]), ("logp", logp, r["logp"]), ("mean_actions", greedy, r["mean_actions"])]:
        ref = torch.tensor(ref, dtype=torch.float32).reshape(mine.shape)
        err = (mine - ref).abs().max().item()
        scale = max(1.0, ref.abs().max().item())
        worst = max(worst, err / scale)
        print("%-13s max|diff| = %.2e  (max |ref| %.3f)" % (name, err, ref.abs().max().item()))
    if worst >= 1e-4:
        raise SystemExit("torch_policy.py: the PyTorch loader and the Rust model disagree (%.2e)" % worst)
    print("ok: torch %s and the Rust model agree (worst relative difference %.1e)" % (torch.__version__, worst))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--checkpoint", help="liftrl checkpoint to time (liftrl bench policy --save-model PATH writes one)")
    ap.add_argument("--check", metavar="DIR", help="compare the loader with the Rust model's dumped outputs in DIR, then exit")
    ap.add_argument("--batch", type=int, default=64, help="inference batch (default 64)")
    ap.add_argument("--minibatch", type=int, default=512, help="training minibatch (default 512)")
    ap.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (default 1)")
    ap.add_argument("--seconds", type=float, default=1.0, help="seconds per timed run (default 1)")
    ap.add_argument("--repeat", type=int, default=5, help="timed runs per figure; the median is reported (default 5)")
    ap.add_argument("--compile", action="store_true", help="torch.compile the chunk sampler and the loss (inductor; ~1 min to compile, not timed)")
    ap.add_argument("--infer-only", action="store_true")
    ap.add_argument("--train-only", action="store_true")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    a = ap.parse_args()
    if a.check:
        check(a.check)
        return
    if not a.checkpoint:
        raise SystemExit("torch_policy.py: --checkpoint PATH is required (liftrl bench policy --save-model PATH writes one)")
    if a.batch < 1 or a.minibatch < 1 or a.threads < 1 or a.repeat < 1 or not a.seconds > 0:
        raise SystemExit("torch_policy.py: --batch, --minibatch, --threads and --repeat must be at least 1, --seconds positive")
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    out = bench(a)
    if a.json:
        print(json.dumps(out))
        return
    print("torch %s (%s), %d thread(s)" % (out["torch_version"], out["cpu_capability"], a.threads))
    if "infer_chunks_per_s" in out:
        print("inference batch %5d: %9.0f chunks/s  [%.0f - %.0f]" % (a.batch, out["infer_chunks_per_s"], out["infer_chunks_per_s_min"], out["infer_chunks_per_s_max"]))
    if "train_samples_per_s" in out:
        print("training  mb    %5d: %9.0f samples/s [%.0f - %.0f]" % (a.minibatch, out["train_samples_per_s"], out["train_samples_per_s_min"], out["train_samples_per_s_max"]))


if __name__ == "__main__":
    main()
