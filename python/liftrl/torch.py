"""A liftrl checkpoint as a ``torch.nn.Module`` (needs PyTorch; ``import liftrl`` does not).

    >>> from liftrl.torch import ActorCritic
    >>> model = ActorCritic.from_checkpoint("runs/lift/checkpoints/final.safetensors")
    >>> actions, value = model.act_mean(torch.as_tensor(obs))          # greedy chunk, V(s)
    >>> mu, log_std, value, q, log_prob = model(obs, actions)           # teacher-forced

The module's parameter names are the checkpoint's tensor names (``enc.0.attn.qkv.weight``, …),
so ``load_state_dict`` takes the file as it is, and the maths is the README's "The model"
section: the same as ``shared/src/nn/reference_numpy.py`` with torch ops. Use it to fine-tune
in PyTorch, to trace or script it, or to check our Rust inference against PyTorch's.
"""

from __future__ import annotations

import json
import math
from typing import Tuple

import torch
from torch import nn
from torch.nn import functional as F

GROUPS = [("joint_pos", 0, 9), ("joint_vel", 9, 9), ("cube_pos", 18, 3), ("goal", 21, 7), ("last_action", 28, 8)]


def _gelu(x: torch.Tensor) -> torch.Tensor:
    return 0.5 * x * (1 + torch.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x**3)))


class _FF(nn.Module):
    def __init__(self, c: int, f: int):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(c, f), nn.Linear(f, c)

    def forward(self, x):
        return self.fc2(_gelu(self.fc1(x)))


class _Mlp(_FF):
    def __init__(self, c: int, h: int):
        nn.Module.__init__(self)
        self.fc1, self.fc2 = nn.Linear(c, h), nn.Linear(h, 1)


class _SelfAttn(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.qkv, self.out = nn.Linear(c, 3 * c), nn.Linear(c, c)


class _CrossAttn(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.q, self.kv, self.out = nn.Linear(c, c), nn.Linear(c, 2 * c), nn.Linear(c, c)


class _EncBlock(nn.Module):
    def __init__(self, c: int, f: int, eps: float):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(c, eps=eps), nn.LayerNorm(c, eps=eps)
        self.attn, self.ff = _SelfAttn(c), _FF(c, f)


class _DecBlock(nn.Module):
    def __init__(self, c: int, f: int, eps: float):
        super().__init__()
        self.ln1, self.ln2, self.ln3 = (nn.LayerNorm(c, eps=eps) for _ in range(3))
        self.self_attn, self.cross_attn, self.ff = _SelfAttn(c), _CrossAttn(c), _FF(c, f)


class _Encoder(nn.Module):
    def __init__(self, c: int, f: int, layers: int, eps: float):
        super().__init__()
        self.embed = nn.ModuleDict({g: nn.Linear(n, c, bias=False) for g, _, n in GROUPS})
        self.type_embed = nn.Parameter(torch.zeros(len(GROUPS), c))
        for i in range(layers):
            self.add_module(str(i), _EncBlock(c, f, eps))
        self.ln_f = nn.LayerNorm(c, eps=eps)
        self.layers = layers


class _Decoder(nn.Module):
    def __init__(self, c: int, f: int, layers: int, k: int, a: int, eps: float):
        super().__init__()
        self.start = nn.Parameter(torch.zeros(c))
        self.act_embed = nn.Linear(a, c, bias=False)
        self.pos_embed = nn.Parameter(torch.zeros(k, c))
        for i in range(layers):
            self.add_module(str(i), _DecBlock(c, f, eps))
        self.ln_f = nn.LayerNorm(c, eps=eps)
        self.layers = layers


class _Heads(nn.Module):
    def __init__(self, c: int, a: int, h: int):
        super().__init__()
        self.mu, self.log_std = nn.Linear(c, a), nn.Linear(c, a)
        self.v, self.q = _Mlp(c, h), _Mlp(c, h)


class _ObsNorm(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(d))
        self.register_buffer("var", torch.ones(d))


class ActorCritic(nn.Module):
    """The transformer actor-critic of a liftrl checkpoint (DESIGN §5); ``cfg`` is the
    checkpoint's ``liftrl.model_config``."""

    def __init__(self, cfg: dict):
        super().__init__()
        self.cfg = dict(cfg)
        c, f, a, k = cfg["d_model"], cfg["d_ff"], cfg["act_dim"], cfg["chunk_len"]
        eps = cfg["ln_eps"]
        self.obs_norm = _ObsNorm(cfg["obs_dim"])
        self.enc = _Encoder(c, f, cfg["enc_layers"], eps)
        self.dec = _Decoder(c, f, cfg["dec_layers"], k, a, eps)
        self.head = _Heads(c, a, cfg["head_hidden"])

    @classmethod
    def from_checkpoint(cls, path) -> "ActorCritic":
        """Builds the module from a ``.safetensors`` checkpoint: every tensor of the model must
        be in the file with its shape; training state (optimiser moments, ``extra.*``) is
        ignored."""
        from safetensors import safe_open
        from safetensors.torch import load_file

        with safe_open(str(path), "pt") as f:
            meta = f.metadata()
        model = cls(json.loads(meta["liftrl.model_config"]))
        tensors = load_file(str(path))
        own = model.state_dict().keys()
        missing = sorted(set(own) - set(tensors))
        if missing:
            raise ValueError(f"{path}: not a liftrl actor-critic checkpoint (no tensor {missing[0]})")
        model.load_state_dict({k: tensors[k] for k in own}, strict=True)
        return model

    @classmethod
    def from_flat(cls, cfg: dict, flat, layout) -> "ActorCritic":
        """Builds the module from flat weights (what ``liftrl.attach``'s ``Run.weights()`` gives
        and ``push_weights`` takes) and their ``layout`` (``Run.layout``)."""
        model = cls(cfg)
        model.load_flat(flat, layout)
        return model

    def load_flat(self, flat, layout) -> None:
        """Copies flat weights (float32, ``layout``'s order) into the module."""
        flat = torch.as_tensor(flat, dtype=torch.float32)
        state = self.state_dict()
        with torch.no_grad():
            for name, offset, shape in layout:
                n = math.prod(shape)
                state[name].copy_(flat[offset : offset + n].view(*shape))

    def to_flat(self, layout):
        """The module's weights as one flat float32 numpy array in ``layout``'s order."""
        state = self.state_dict()
        n = max(o + math.prod(s) for _, o, s in layout)
        out = torch.empty(n, dtype=torch.float32)
        for name, offset, shape in layout:
            out[offset : offset + math.prod(shape)] = state[name].detach().reshape(-1)
        return out.numpy()

    def _mha(self, q, k, v, causal: bool):
        h = self.cfg["n_heads"]
        b, tq, c = q.shape
        tk = k.shape[1]
        q, k, v = (x.reshape(b, -1, h, c // h).transpose(1, 2) for x in (q, k, v))
        mask = torch.ones(tq, tk, dtype=torch.bool, device=q.device).tril() if causal else None
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask).transpose(1, 2).reshape(b, tq, c)

    def encode(self, obs: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Encoder output ``[B, 5, C]`` and V(s) ``[B]`` for raw observations ``[B, 36]``."""
        cfg, e = self.cfg, self.enc
        x = ((obs - self.obs_norm.mean) / (self.obs_norm.var.sqrt() + cfg["obs_norm_eps"])).clamp(-cfg["obs_clip"], cfg["obs_clip"])
        tok = torch.stack([e.embed[g](x[:, o : o + n]) for g, o, n in GROUPS], 1) + e.type_embed
        for i in range(e.layers):
            blk = getattr(e, str(i))
            q, k, v = blk.attn.qkv(blk.ln1(tok)).chunk(3, -1)
            tok = tok + blk.attn.out(self._mha(q, k, v, False))
            tok = tok + blk.ff(blk.ln2(tok))
        mem = e.ln_f(tok)
        return mem, self.head.v(mem[:, 0])[:, 0]

    def forward(self, obs: torch.Tensor, actions: torch.Tensor):
        """Teacher-forced pass: ``(mu, log_std, value, q, log_prob)`` of ``actions [B, k, 8]``."""
        cfg, d = self.cfg, self.dec
        mem, value = self.encode(obs)
        b, k = actions.shape[:2]
        y = torch.cat([d.start.expand(b, 1, -1), d.act_embed(actions) + d.pos_embed[:k]], 1)
        for i in range(d.layers):
            blk = getattr(d, str(i))
            q, kk, v = blk.self_attn.qkv(blk.ln1(y)).chunk(3, -1)
            y = y + blk.self_attn.out(self._mha(q, kk, v, True))
            q = blk.cross_attn.q(blk.ln2(y))
            kk, v = blk.cross_attn.kv(mem).chunk(2, -1)
            y = y + blk.cross_attn.out(self._mha(q, kk, v, False))
            y = y + blk.ff(blk.ln3(y))
        out = d.ln_f(y)
        mu = self.head.mu(out[:, :k])
        lo, hi = cfg["log_std_min"], cfg["log_std_max"]
        log_std = lo + (hi - lo) * torch.sigmoid(self.head.log_std(out[:, :k]))
        q = self.head.q(out[:, k])[:, 0]
        log_prob = (-0.5 * ((actions - mu) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum((1, 2))
        return mu, log_std, value, q, log_prob

    @torch.no_grad()
    def act_mean(self, obs: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """The greedy chunk ``[B, k, 8]`` (each mean fed back for the next) and V(s) ``[B]``."""
        k = self.cfg["chunk_len"]
        a = obs.new_zeros(obs.shape[0], k, self.cfg["act_dim"])
        for i in range(k):
            mu, _, value, _, _ = self(obs, a)
            a[:, i] = mu[:, i]
        return a, value
