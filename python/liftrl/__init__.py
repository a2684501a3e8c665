"""liftrl from Python: the Franka Panda cube lift as a fast gymnasium vector env, and liftrl
policies (safetensors checkpoints) on numpy observations.

    >>> import gymnasium as gym, liftrl
    >>> envs = gym.make_vec("liftrl/FrankaLift-v0", num_envs=64)
    >>> obs, infos = envs.reset(seed=0)          # obs: float32 (64, 36)
    >>> policy = liftrl.Policy("runs/lift/checkpoints/final.safetensors")
    >>> actions, logp, value = policy.act(obs, mean=True)   # (64, k, 8), (64,), (64,)

A Python learner can train through a running pipeline (``liftrl train --learner external``)
with :func:`attach`, which yields each rollout segment as numpy views of the shared memory.

The simulation and the model run in Rust (``liftrl._liftrl``) with the GIL released.
"""

from ._liftrl import ACT_DIM, OBS_DIM, __version__
from .attach import UPDATE_STATS, Run, Segment, attach, stack
from .policy import Policy
from .vector import ENV_ID, FrankaLiftEnv, FrankaLiftVectorEnv

__all__ = [
    "ACT_DIM",
    "OBS_DIM",
    "ENV_ID",
    "FrankaLiftEnv",
    "FrankaLiftVectorEnv",
    "Policy",
    "Run",
    "Segment",
    "UPDATE_STATS",
    "attach",
    "stack",
    "__version__",
]


def _register() -> None:
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID,
            entry_point="liftrl.vector:FrankaLiftEnv",
            vector_entry_point="liftrl.vector:FrankaLiftVectorEnv",
        )


_register()
