"""The lift task as a gymnasium ``VectorEnv`` (``FrankaLiftVectorEnv``) and a single ``Env``
(``FrankaLiftEnv``), both over liftrl's batched Rust simulator.

Observations are float32 ``(36,)`` per env (joint positions relative to the default pose 9,
joint velocities 9, cube position 3, goal 7, last action 8); actions float32 ``(8,)`` in
[-1, 1] (7 joint position offsets, gripper: < 0 closes). One ``step`` is one control step
(0.02 s, two physics steps).

Autoreset: the envs reset *inside* the step that ends an episode, which is gymnasium's
``AutoresetMode.SAME_STEP``: the returned observation is the next episode's first, the ending
one is in ``infos["final_obs"]`` (an object array, ``None`` where no episode ended, with the
mask ``infos["_final_obs"]``), and the episode's statistics are in ``infos["episode"]``:
``r`` return, ``l`` length in control steps, ``success`` (cube within the success radius of the
goal at the time-out), ``lift`` (cube held up for ``lift_hold_steps`` in a row), each with its
``_``-prefixed mask, as gymnasium's ``RecordEpisodeStatistics`` lays them out.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any, Mapping, Optional, Union

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _liftrl

ENV_ID = "liftrl/FrankaLift-v0"

Config = Union[None, str, os.PathLike, Mapping[str, Any]]


def _toml_literal(v: Any, key: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else ("-inf" if v == -math.inf else repr(v)))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_literal(x, key) for x in v) + "]"
    raise TypeError(f"config[{key!r}]: {type(v).__name__} is not a TOML value (use numbers, booleans, strings or lists)")


def config_overrides(config: Optional[Mapping[str, Any]]) -> list[str]:
    """``{"episode_length_s": 1.0, "reward": {"lift_weight": 20.0}}`` → the ``--set`` overrides
    ``["env.episode_length_s=1.0", "env.reward.lift_weight=20.0"]`` (keys are the ``[env]`` table's,
    as in a run's ``config.toml``; an ``env.`` prefix is allowed)."""
    out: list[str] = []

    def walk(prefix: str, m: Mapping[str, Any]) -> None:
        for k, v in m.items():
            if not isinstance(k, str):
                raise TypeError(f"config keys must be strings, not {k!r}")
            key = f"{prefix}.{k}" if prefix else k
            if isinstance(v, Mapping):
                walk(key, v)
            else:
                out.append(f"{key}={_toml_literal(v, key)}")

    walk("", config or {})
    return [o if o.startswith("env.") else f"env.{o}" for o in out]


def _split_config(config: Config) -> tuple[Optional[str], list[str]]:
    if config is None or isinstance(config, Mapping):
        return None, config_overrides(config)
    if isinstance(config, (str, os.PathLike)):
        return os.fspath(config), []
    raise TypeError(f"config must be a dict of [env] keys or a TOML file path, not {type(config).__name__}")


def _default_threads() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _check_actions(actions: Any, shape: tuple, what: str = "actions") -> np.ndarray:
    """``actions`` as a contiguous float32 array of ``shape``, or a TypeError / ValueError."""
    a = np.asarray(actions)
    if a.dtype.kind != "f":
        raise TypeError(f"{what} must be floating point (float32), not {a.dtype}")
    if a.shape != shape:
        raise ValueError(f"{what} must have shape {shape}, not {a.shape}")
    return np.ascontiguousarray(a, dtype=np.float32)


class FrankaLiftVectorEnv(VectorEnv):
    """``num_envs`` lift envs stepped together in Rust on ``threads`` threads: the calling
    thread plays one shard of the envs, ``threads - 1`` helper threads the others (see the
    module docs for spaces, autoreset and infos).

    Args:
        num_envs: envs in the batch.
        seed: the envs' seed until ``reset(seed=...)`` gives another.
        threads: simulation threads (default: the cores this process may use).
        config: the task's parameters: a dict of ``[env]`` keys (nested tables as dicts), or
            a TOML file (a run's ``config.toml``); checked as ``liftrl train`` checks them.
        copy: return copies of the observation, reward and flag arrays (default). With
            ``False`` every step returns the same arrays, overwritten by the next step.

    Raises:
        ValueError: a config key or value the CLI would refuse (the message is the CLI's).
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 64, *, seed: int = 0, threads: Optional[int] = None, config: Config = None, copy: bool = True):
        file, overrides = _split_config(config)
        self.threads = _default_threads() if threads is None else int(threads)
        self._envs = _liftrl.Envs(int(num_envs), int(seed), self.threads, file, overrides)
        self.num_envs = int(num_envs)
        self.copy = copy
        self.single_observation_space = spaces.Box(-np.inf, np.inf, (_liftrl.OBS_DIM,), np.float32)
        self.single_action_space = spaces.Box(-1.0, 1.0, (_liftrl.ACT_DIM,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        n = self.num_envs
        self._obs = np.zeros((n, _liftrl.OBS_DIM), np.float32)
        self._reward = np.zeros(n, np.float32)
        self._terminated = np.zeros(n, bool)
        self._truncated = np.zeros(n, bool)
        self._ep_return = np.zeros(n, np.float32)
        self._ep_length = np.zeros(n, np.int32)
        self._ep_success = np.zeros(n, bool)
        self._ep_lifted = np.zeros(n, bool)
        self._final_obs = np.zeros((n, _liftrl.OBS_DIM), np.float32)
        self._envs.reset(self._obs, None)

    @property
    def config(self) -> dict[str, Any]:
        """The task's resolved ``[env]`` config."""
        return json.loads(self._envs.config_json)

    @property
    def max_episode_steps(self) -> int:
        """Control steps until an episode is truncated."""
        return self._envs.max_episode_steps

    def _out(self, a: np.ndarray) -> np.ndarray:
        return a.copy() if self.copy else a

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        """Starts a new episode in every env (re-seeded with ``seed`` if given); returns
        ``(obs, infos)``."""
        super().reset(seed=seed)
        if seed is not None and not 0 <= seed < 2**64:
            raise ValueError(f"seed must be in [0, 2**64), not {seed}")
        self._envs.reset(self._obs, seed)
        return self._out(self._obs), {}

    def step(self, actions):
        """One control step of every env; returns ``(obs, rewards, terminations, truncations,
        infos)``.

        Raises:
            TypeError: actions that are not floating point.
            ValueError: the wrong shape, or a NaN or infinite action (naming the first).
        """
        a = _check_actions(actions, (self.num_envs, _liftrl.ACT_DIM))
        self._envs.step(a, self._obs, self._reward, self._terminated, self._truncated, self._ep_return, self._ep_length, self._ep_success, self._ep_lifted, self._final_obs)
        done = self._terminated | self._truncated
        infos: dict[str, Any] = {}
        if done.any():
            final = np.empty(self.num_envs, dtype=object)
            for i in np.flatnonzero(done):
                final[i] = self._final_obs[i].copy()
            infos["final_obs"], infos["_final_obs"] = final, done.copy()
            ep = {
                "r": np.where(done, self._ep_return, 0.0).astype(np.float32),
                "l": np.where(done, self._ep_length, 0).astype(np.int32),
                "success": done & self._ep_success,
                "lift": done & self._ep_lifted,
            }
            for k in list(ep):
                ep["_" + k] = done.copy()
            infos["episode"], infos["_episode"] = ep, done.copy()
        return self._out(self._obs), self._out(self._reward), self._out(self._terminated), self._out(self._truncated), infos

    def close_extras(self, **kwargs: Any) -> None:
        self._envs = None


class FrankaLiftEnv(gym.Env):
    """One lift env (a batch of one): the single-env gymnasium API, for tools that want it.

    Unlike the vector env it does not start a new episode by itself in the caller's view:
    the step that ends an episode returns that episode's final observation, and the caller
    resets, as ``gymnasium.Env`` requires. Arguments as for :class:`FrankaLiftVectorEnv`.
    """

    metadata = {"render_modes": []}

    def __init__(self, *, seed: int = 0, threads: int = 1, config: Config = None):
        self._v = FrankaLiftVectorEnv(1, seed=seed, threads=threads, config=config, copy=True)
        self.observation_space = self._v.single_observation_space
        self.action_space = self._v.single_action_space
        self.render_mode = None

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        obs, _ = self._v.reset(seed=seed)
        return obs[0], {}

    def step(self, action):
        a = _check_actions(action, (_liftrl.ACT_DIM,), "action")
        obs, reward, terminated, truncated, infos = self._v.step(a.reshape(1, -1))
        info: dict[str, Any] = {}
        if "final_obs" in infos:
            obs = infos["final_obs"][0][None]
            info["episode"] = {k: v[0].item() for k, v in infos["episode"].items() if not k.startswith("_")}
        return obs[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]), info
