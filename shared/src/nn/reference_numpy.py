"""Independent numpy (f64) re-implementation of the liftrl actor-critic from a checkpoint.

It follows the top-level README's "Checkpoints" section line by line (the PyTorch snippet there is the same code with
torch ops) and checks it against outputs the Rust model wrote:

    LIFTRL_REF_DIR=/tmp/liftrl-ref cargo test --release -p liftrl-shared -- --ignored dump_reference
    pip install numpy safetensors && python3 shared/src/nn/reference_numpy.py /tmp/liftrl-ref

It proves the documented tensor names, shapes, layouts and maths are the ones the model uses. As a module,
`load(path)` and `Reference(...).forward / .greedy` are what python/tests checks `liftrl.Policy` against.
"""
import json, math, os, sys
import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file

GROUPS = [("joint_pos", 0, 9), ("joint_vel", 9, 9), ("cube_pos", 18, 3), ("goal", 21, 7), ("last_action", 28, 8)]


def load(path):
    """(tensors as float64, model config) of a checkpoint."""
    with safe_open(path, "np") as f:
        meta = f.metadata()
    assert meta["liftrl.format_version"] == "1"
    return {n: a.astype(np.float64) for n, a in load_file(path).items()}, json.loads(meta["liftrl.model_config"])


class Reference:
    def __init__(self, t, cfg):
        self.t, self.cfg = t, cfg

    def lin(self, name, x, bias=True):
        t = self.t
        y = x @ t[name + ".weight"].T
        return y + t[name + ".bias"] if bias else y

    def ln(self, name, x):
        t, eps = self.t, self.cfg["ln_eps"]
        m = x.mean(-1, keepdims=True); v = ((x - m) ** 2).mean(-1, keepdims=True)
        return (x - m) / np.sqrt(v + eps) * t[name + ".weight"] + t[name + ".bias"]

    @staticmethod
    def gelu(x):
        return 0.5 * x * (1 + np.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x ** 3)))

    def mha(self, q, k, v, causal):
        H = self.cfg["n_heads"]
        B, Tq, C = q.shape; Tk = k.shape[1]; dh = C // H
        q = q.reshape(B, Tq, H, dh).transpose(0, 2, 1, 3)
        k = k.reshape(B, Tk, H, dh).transpose(0, 2, 1, 3)
        v = v.reshape(B, Tk, H, dh).transpose(0, 2, 1, 3)
        s = q @ k.transpose(0, 1, 3, 2) / math.sqrt(dh)
        if causal:
            s = np.where(np.tril(np.ones((Tq, Tk), bool)), s, -np.inf)
        p = np.exp(s - s.max(-1, keepdims=True)); p /= p.sum(-1, keepdims=True)
        return (p @ v).transpose(0, 2, 1, 3).reshape(B, Tq, C)

    def ff(self, p, x, lnname):
        return self.lin(p + "ff.fc2", self.gelu(self.lin(p + "ff.fc1", self.ln(p + lnname, x))))

    def forward(self, obs, actions):
        """(mu, log_std, value, q, log pi of `actions`) for raw `obs` [B, 36] and `actions` [B, k, 8]."""
        t, cfg = self.t, self.cfg
        lin, ln, gelu, mha, ff = self.lin, self.ln, self.gelu, self.mha, self.ff
        x = np.clip((obs - t["obs_norm.mean"]) / (np.sqrt(t["obs_norm.var"]) + cfg["obs_norm_eps"]), -cfg["obs_clip"], cfg["obs_clip"])
        tok = np.stack([x[:, o:o + n] @ t[f"enc.embed.{g}.weight"].T for g, o, n in GROUPS], 1) + t["enc.type_embed"]
        for l in range(cfg["enc_layers"]):
            p = f"enc.{l}."
            q, k, v = np.split(lin(p + "attn.qkv", ln(p + "ln1", tok)), 3, -1)
            tok = tok + lin(p + "attn.out", mha(q, k, v, False))
            tok = tok + ff(p, tok, "ln2")
        mem = ln("enc.ln_f", tok)
        value = lin("head.v.fc2", gelu(lin("head.v.fc1", mem[:, 0])))[:, 0]
        B, kk = actions.shape[:2]
        y = np.concatenate([np.broadcast_to(t["dec.start"], (B, 1, t["dec.start"].shape[0])),
                            actions @ t["dec.act_embed.weight"].T + t["dec.pos_embed"]], 1)
        for l in range(cfg["dec_layers"]):
            p = f"dec.{l}."
            q, k, v = np.split(lin(p + "self_attn.qkv", ln(p + "ln1", y)), 3, -1)
            y = y + lin(p + "self_attn.out", mha(q, k, v, True))
            q = lin(p + "cross_attn.q", ln(p + "ln2", y))
            k, v = np.split(lin(p + "cross_attn.kv", mem), 2, -1)
            y = y + lin(p + "cross_attn.out", mha(q, k, v, False))
            y = y + ff(p, y, "ln3")
        out = ln("dec.ln_f", y)
        mu = lin("head.mu", out[:, :kk])
        lo, hi = cfg["log_std_min"], cfg["log_std_max"]
        log_std = lo + (hi - lo) / (1 + np.exp(-lin("head.log_std", out[:, :kk])))
        q = lin("head.q.fc2", gelu(lin("head.q.fc1", out[:, kk])))[:, 0]
        logp = (-0.5 * ((actions - mu) / np.exp(log_std)) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum((1, 2))
        return mu, log_std, value, q, logp

    def greedy(self, obs):
        """The greedy chunk [B, k, 8] and V(s): the means fed back one at a time."""
        a = np.zeros((obs.shape[0], self.cfg["chunk_len"], 8))
        for i in range(self.cfg["chunk_len"]):
            mu, _, v, _, _ = self.forward(obs, a)
            a[:, i] = mu[:, i]
        return a, v


def main():
    ref_dir = sys.argv[1] if len(sys.argv) > 1 else "/tmp/liftrl-ref"
    t, cfg = load(os.path.join(ref_dir, "model.safetensors"))
    m = Reference(t, cfg)
    r = json.load(open(os.path.join(ref_dir, "outputs.json")))
    k = cfg["chunk_len"]
    obs = np.array(r["obs"], np.float64).reshape(-1, 36)
    act = np.array(r["actions"], np.float64).reshape(obs.shape[0], k, 8)
    mu, ls, v, q, lp = m.forward(obs, act)
    worst = 0.0
    for name, mine, ref in [("mu", mu, r["mu"]), ("log_std", ls, r["log_std"]), ("value", v, r["value"]), ("q", q, r["q"]), ("logp", lp, r["logp"])]:
        ref = np.array(ref).reshape(mine.shape)
        err = np.abs(mine - ref).max() / max(1.0, np.abs(ref).max())
        worst = max(worst, err)
        print(f"{name:8} max|diff| = {np.abs(mine - ref).max():.2e}  (max |ref| {np.abs(ref).max():.3f})")
    # Greedy decode: feed the means back one at a time.
    a, _ = m.greedy(obs)
    ref = np.array(r["mean_actions"]).reshape(a.shape)
    print(f"mean actions (autoregressive) max|diff| = {np.abs(a - ref).max():.2e}")
    worst = max(worst, np.abs(a - ref).max())
    assert worst < 1e-4, f"reference and Rust model disagree: {worst:.2e}"
    print("ok: the Rust model matches the reference")


if __name__ == "__main__":
    main()
