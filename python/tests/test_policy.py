"""`liftrl.Policy`: our Rust inference from Python, against the independent numpy model and
against the CLI."""
import json
import subprocess

import numpy as np
import pytest

import liftrl
from liftrl import FrankaLiftVectorEnv, Policy


def observations(n_envs=16, steps=60, seed=2):
    """Observations the simulator produced under random actions."""
    envs = FrankaLiftVectorEnv(n_envs, threads=1)
    obs, _ = envs.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for t in range(steps):
        if t % 10 == 0:
            out.append(obs)
        obs, *_ = envs.step(rng.uniform(-1, 1, (n_envs, 8)).astype(np.float32))
    return np.concatenate(out)


def test_the_greedy_chunk_and_value_match_the_numpy_reference(checkpoint, reference):
    obs = observations()
    policy = Policy(checkpoint)
    actions, logp, value = policy.act(obs, mean=True)
    k = policy.chunk_len
    assert actions.shape == (len(obs), k, 8) and logp.shape == value.shape == (len(obs),)
    ref = reference.Reference(*reference.load(checkpoint))
    ref_actions, ref_value = ref.greedy(obs.astype(np.float64))
    scale = max(1.0, np.abs(ref_actions).max())
    assert np.abs(actions - ref_actions).max() <= 1e-5 * scale
    assert np.abs(value - ref_value).max() <= 1e-5 * max(1.0, np.abs(ref_value).max())
    # log π of the mean chunk: the reference's teacher-forced log-likelihood of those actions.
    _, _, _, _, ref_logp = ref.forward(obs.astype(np.float64), actions.astype(np.float64))
    np.testing.assert_allclose(logp, ref_logp, rtol=1e-4, atol=1e-3)


def test_a_single_observation_gives_one_chunk(checkpoint):
    policy = Policy(checkpoint)
    obs = observations(2, 1)[0]
    a, lp, v = policy.act(obs, mean=True)
    assert a.shape == (policy.chunk_len, 8) and np.ndim(lp) == 0 and np.ndim(v) == 0
    batch, _, _ = policy.act(obs[None], mean=True)
    np.testing.assert_array_equal(a, batch[0])


def test_mean_actions_match_the_cli_recording(checkpoint, liftrl_bin, tmp_path):
    from mcap.reader import make_reader

    seed = 3
    out = tmp_path / "ep.mcap"
    subprocess.run([liftrl_bin, "record", "--policy", checkpoint, "--mean-action", "--seed", str(seed), "--out", str(out)], check=True, timeout=120)
    with open(out, "rb") as f:
        recorded = [json.loads(m.data)["action"] for _, _, m in make_reader(f).iter_messages(topics=["/step"])]
    recorded = np.array([[a[k] for k in sorted(a)] if isinstance(a, dict) else a for a in recorded], np.float64)
    # The same episode from Python: env 0 of a batch seeded like the CLI's, chunks of k means
    # played open-loop, a new chunk every k steps or when the episode ends.
    envs = FrankaLiftVectorEnv(1, threads=1)
    obs, _ = envs.reset(seed=seed)
    policy = Policy(checkpoint)
    played, chunk, j = [], None, 0
    for _ in range(len(recorded)):
        if chunk is None or j == policy.chunk_len:
            chunk, _, _ = policy.act(obs, mean=True)
            j = 0
        played.append(chunk[0, j])
        obs, _, term, trunc, _ = envs.step(chunk[:, j])
        j += 1
        if term[0] or trunc[0]:
            chunk = None
    played = np.array(played)
    assert played.shape == recorded.shape, (played.shape, recorded.shape)
    assert np.abs(played - recorded).max() <= 1e-5, np.abs(played - recorded).max()


def test_sampling_is_seeded(checkpoint):
    obs = observations(4, 1)
    a1, lp1, _ = Policy(checkpoint, seed=7).act(obs)
    a2, lp2, _ = Policy(checkpoint, seed=7).act(obs)
    a3, _, _ = Policy(checkpoint, seed=8).act(obs)
    mean, _, _ = Policy(checkpoint).act(obs, mean=True)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(lp1, lp2)
    assert not np.array_equal(a1, a3) and not np.array_equal(a1, mean)
    assert np.isfinite(lp1).all()


def test_larger_batches_than_the_first_still_work(checkpoint):
    policy = Policy(checkpoint, threads=2)
    small, _, _ = policy.act(observations(2, 1), mean=True)
    obs = observations(16, 60)
    big, _, v = policy.act(obs, mean=True)
    assert big.shape[0] == len(obs) == 96 and np.isfinite(v).all()


def test_bad_input_raises_clear_errors(checkpoint, tmp_path):
    with pytest.raises(ValueError, match="missing.safetensors"):
        Policy(tmp_path / "missing.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"no checkpoint")
    with pytest.raises(ValueError, match="junk.safetensors"):
        Policy(tmp_path / "junk.safetensors")
    policy = Policy(checkpoint)
    with pytest.raises(ValueError, match=r"shape \(2, 36\), not \[2, 35\]"):
        policy.act(np.zeros((2, 35), np.float32))
    obs = np.zeros((2, 36), np.float32)
    obs[1, 4] = np.nan
    with pytest.raises(ValueError, match=r"obs\[1, 4\] is NaN"):
        policy.act(obs)
    with pytest.raises(TypeError, match="numbers"):
        policy.act(np.array([["x"] * 36]))


def test_torch_module_matches_the_policy(checkpoint):
    torch = pytest.importorskip("torch")
    from liftrl.torch import ActorCritic

    model = ActorCritic.from_checkpoint(checkpoint).double()
    obs = observations(4, 40)
    actions, value = model.act_mean(torch.from_numpy(obs.astype(np.float64)))
    mine, _, v = Policy(checkpoint).act(obs, mean=True)
    assert np.abs(actions.numpy() - mine).max() <= 1e-5 * max(1.0, np.abs(mine).max())
    assert np.abs(value.numpy() - v).max() <= 1e-5 * max(1.0, np.abs(v).max())
    assert isinstance(model, torch.nn.Module) and sum(p.numel() for p in model.parameters()) > 0
