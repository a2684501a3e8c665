"""The gymnasium vector env over liftrl's Rust simulator."""
import threading
import time

import gymnasium as gym
import numpy as np
import pytest

import liftrl
from liftrl import ENV_ID, FrankaLiftEnv, FrankaLiftVectorEnv


def random_actions(rng, n):
    return rng.uniform(-1, 1, (n, 8)).astype(np.float32)


def rollout(envs, seed, steps, action_seed=0):
    obs, _ = envs.reset(seed=seed)
    rng = np.random.default_rng(action_seed)
    out = [obs]
    for _ in range(steps):
        obs, r, term, trunc, _ = envs.step(random_actions(rng, envs.num_envs))
        out += [obs, r[:, None], term[:, None], trunc[:, None]]
    return np.concatenate([o.astype(np.float64).reshape(envs.num_envs, -1) for o in out], 1)


def test_make_vec_gives_the_documented_spaces_and_dtypes():
    envs = gym.make_vec(ENV_ID, num_envs=16, threads=1)
    assert isinstance(envs, FrankaLiftVectorEnv)
    assert envs.single_observation_space.shape == (36,) and envs.single_observation_space.dtype == np.float32
    assert envs.single_action_space == gym.spaces.Box(-1, 1, (8,), np.float32)
    assert envs.observation_space.shape == (16, 36) and envs.action_space.shape == (16, 8)
    assert envs.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    obs, infos = envs.reset(seed=0)
    assert obs.shape == (16, 36) and obs.dtype == np.float32 and infos == {}
    assert envs.observation_space.contains(obs)
    obs, r, term, trunc, infos = envs.step(envs.action_space.sample())
    assert (obs.dtype, r.dtype, term.dtype, trunc.dtype) == (np.float32, np.float32, np.bool_, np.bool_)
    assert r.shape == term.shape == trunc.shape == (16,)
    # The goal block (7 floats from 21) is the goal position and a unit quaternion.
    assert np.allclose(obs[:, 24:28], [1, 0, 0, 0])


def test_seeding_reproduces_trajectories_and_other_seeds_differ():
    a = rollout(FrankaLiftVectorEnv(8, threads=2), seed=3, steps=30)
    b = rollout(FrankaLiftVectorEnv(8, threads=1), seed=3, steps=30)
    c = rollout(FrankaLiftVectorEnv(8, threads=1), seed=4, steps=30)
    np.testing.assert_array_equal(a, b)  # bit for bit, whatever the thread count
    assert not np.array_equal(a, c)
    # The envs of one batch differ from each other (each has its own stream).
    assert not np.array_equal(a[0], a[1])


def test_episodes_reset_in_the_ending_step_with_final_obs_and_statistics():
    n = 4
    envs = FrankaLiftVectorEnv(n, threads=1, config={"episode_length_s": 0.2})  # 10 control steps
    assert envs.max_episode_steps == 10
    obs, _ = envs.reset(seed=5)
    single = FrankaLiftEnv(threads=1, config={"episode_length_s": 0.2})
    sobs, _ = single.reset(seed=5)
    np.testing.assert_array_equal(sobs, obs[0])
    rng = np.random.default_rng(1)
    returns = np.zeros(n)
    for t in range(10):
        actions = random_actions(rng, n)
        obs, r, term, trunc, infos = envs.step(actions)
        sobs, sr, sterm, strunc, sinfo = single.step(actions[0])
        returns += r
        if t < 9:
            assert not (term | trunc).any() and infos == {}
            np.testing.assert_array_equal(sobs, obs[0])
    assert trunc.all() and not term.any()
    assert infos["_final_obs"].all() and infos["_episode"].all()
    final = np.stack(infos["final_obs"])
    # The returned observation is the next episode's first (no last action yet), the final one
    # is where the episode ended — what the single env returns for its ending step.
    assert np.all(obs[:, 28:36] == 0) and not np.array_equal(final, obs)
    np.testing.assert_array_equal(final[0], sobs)
    np.testing.assert_array_equal(final[:, 28:36], actions.clip(-1, 1))
    ep = infos["episode"]
    assert list(ep["l"]) == [10] * n
    np.testing.assert_allclose(ep["r"], returns, rtol=1e-5, atol=1e-5)
    assert ep["success"].dtype == np.bool_ and ep["lift"].dtype == np.bool_
    assert sinfo["episode"]["l"] == 10 and strunc and not sterm


def test_bad_actions_raise_clear_python_errors_and_the_env_goes_on():
    envs = FrankaLiftVectorEnv(4, threads=1)
    envs.reset(seed=0)
    a = np.zeros((4, 8), np.float32)
    bad = a.copy()
    bad[2, 5] = np.nan
    with pytest.raises(ValueError, match=r"actions\[2, 5\] is NaN"):
        envs.step(bad)
    bad[2, 5] = np.inf
    with pytest.raises(ValueError, match=r"actions\[2, 5\] is inf"):
        envs.step(bad)
    with pytest.raises(ValueError, match=r"shape \(4, 8\), not \(4, 7\)"):
        envs.step(np.zeros((4, 7), np.float32))
    with pytest.raises(ValueError, match=r"shape \(4, 8\), not \(32,\)"):
        envs.step(np.zeros(32, np.float32))
    with pytest.raises(TypeError, match="floating point"):
        envs.step(np.zeros((4, 8), np.int64))
    with pytest.raises(TypeError, match="floating point"):
        envs.step([["a"] * 8] * 4)
    # float64 and non-contiguous arrays are accepted (converted); the env still steps.
    obs, *_ = envs.step(np.zeros((8, 8))[::2])
    assert np.isfinite(obs).all()
    with pytest.raises(ValueError, match=r"shape \(8,\)"):
        FrankaLiftEnv().step(np.zeros(3, np.float32))


def test_config_is_checked_like_the_cli():
    with pytest.raises(ValueError, match=r"no key `env.nope` in the config"):
        FrankaLiftVectorEnv(2, config={"nope": 1})
    with pytest.raises(ValueError, match=r"env.episode_length_s = -1: a finite number > 0"):
        FrankaLiftVectorEnv(2, config={"episode_length_s": -1})
    with pytest.raises(ValueError, match=r"expected a number"):
        FrankaLiftVectorEnv(2, config={"episode_length_s": "long"})
    with pytest.raises(ValueError, match=r"missing.toml"):
        FrankaLiftVectorEnv(2, config="missing.toml")
    with pytest.raises(TypeError, match="not a TOML value"):
        FrankaLiftVectorEnv(2, config={"episode_length_s": object()})
    with pytest.raises(ValueError, match="num_envs must be at least 1"):
        FrankaLiftVectorEnv(0)


def test_config_dicts_and_files_reach_the_envs(tmp_path):
    envs = FrankaLiftVectorEnv(2, config={"episode_length_s": 0.5, "reward": {"lift_weight": 20.0}})
    assert envs.max_episode_steps == 25 and envs.config["reward"]["lift_weight"] == 20.0
    (tmp_path / "task.toml").write_text("[env]\nepisode_length_s = 1.0\n")
    assert FrankaLiftVectorEnv(2, config=tmp_path / "task.toml").max_episode_steps == 50


def test_the_single_env_passes_gymnasiums_checker():
    from gymnasium.utils.env_checker import check_env

    check_env(gym.make(ENV_ID).unwrapped, skip_render_check=True)


def test_stepping_releases_the_gil():
    envs = FrankaLiftVectorEnv(64, threads=1)
    envs.reset(seed=0)
    a = np.zeros((64, 8), np.float32)
    count, stop = [0], threading.Event()

    def spin():
        while not stop.is_set():
            count[0] += 1

    t = threading.Thread(target=spin)
    t.start()
    try:
        time.sleep(0.05)
        before, t0 = count[0], time.perf_counter()
        for _ in range(20):
            envs.step(a)
        spins, secs = count[0] - before, time.perf_counter() - t0
    finally:
        stop.set()
        t.join()
    # A held GIL would leave the other thread only the switch interval (5 ms) after each step.
    assert spins > 1000, f"the other Python thread ran {spins} times in {secs:.3f} s of stepping"


def test_copy_false_returns_the_same_buffers_every_step():
    envs = FrankaLiftVectorEnv(2, threads=1, copy=False)
    o1, _ = envs.reset(seed=0)
    o2, *_ = envs.step(np.zeros((2, 8), np.float32))
    assert o1 is o2
    o3, *_ = FrankaLiftVectorEnv(2, threads=1).step(np.zeros((2, 8), np.float32))
    assert o3 is not FrankaLiftVectorEnv(2, threads=1)._obs


def test_the_package_says_what_it_is():
    assert liftrl.__version__ and liftrl.OBS_DIM == 36 and liftrl.ACT_DIM == 8
    assert ENV_ID in gym.registry
