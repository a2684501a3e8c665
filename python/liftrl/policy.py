"""`Policy`: a liftrl checkpoint's transformer actor-critic on numpy observations."""

from __future__ import annotations

import json
import os
from typing import Any, Tuple

import numpy as np

from . import _liftrl


class Policy:
    """A ``.safetensors`` checkpoint of ``liftrl train`` or ``liftrl pretrain``, run by liftrl's
    own inference (Rust, faer; the GIL is released while it runs).

    One call gives a chunk of ``k = chunk_len`` actions per observation, played open-loop by
    the env at the control rate (50 Hz), as liftrl's actor does.

    Args:
        path: the checkpoint.
        seed: seeds the sampling of :meth:`act` (``mean=False``).
        threads: inference threads.

    Raises:
        ValueError: the file is missing or is not a liftrl checkpoint (the message names it).
    """

    def __init__(self, path: str | os.PathLike, seed: int = 0, threads: int = 1):
        self._p = _liftrl.Policy(os.fspath(path), seed, threads)
        self.path = os.fspath(path)

    @property
    def chunk_len(self) -> int:
        """Actions per chunk (k)."""
        return self._p.chunk_len

    @property
    def config(self) -> dict[str, Any]:
        """The model's config (``liftrl.model_config`` of the checkpoint)."""
        return json.loads(self._p.config_json)

    @property
    def fingerprint(self) -> int:
        """The model's architecture fingerprint."""
        return self._p.fingerprint

    def act(self, obs: np.ndarray, mean: bool = False) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Runs the policy on ``obs``.

        Args:
            obs: raw observations, float ``(B, 36)`` or ``(36,)`` (converted to float32).
            mean: take each action's mean (the greedy chunk, as ``liftrl record --mean-action``)
                instead of sampling.

        Returns:
            ``actions`` float32 ``(B, k, 8)``, ``log_prob`` of each chunk ``(B,)`` and
            ``value`` V(s) ``(B,)``; without the batch axis for a ``(36,)`` input.

        Raises:
            ValueError: wrong shape or a non-finite value.
        """
        o = np.asarray(obs)
        if o.dtype.kind not in "fiu":
            raise TypeError(f"obs must be numbers (float32), not {o.dtype}")
        single = o.ndim == 1
        o = np.ascontiguousarray(o.reshape(1, -1) if single else o, dtype=np.float32)
        actions, logp, value = self._p.act(o, mean)
        actions = actions.reshape(o.shape[0], self.chunk_len, _liftrl.ACT_DIM)
        if single:
            return actions[0], logp[0], value[0]
        return actions, logp, value

    __call__ = act

    def __repr__(self) -> str:
        return f"Policy({self.path!r}, chunk_len={self.chunk_len})"
