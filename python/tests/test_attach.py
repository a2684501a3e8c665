"""A Python learner attached to a running pipeline (`liftrl train --learner external`)."""
import csv
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import liftrl

TIMEOUT = 120


class Launcher:
    """`liftrl train --learner external` in the background; killed at the end of the test."""

    def __init__(self, liftrl_bin, runs: Path, name: str, *args: str):
        self.dir = runs / name
        self.log = runs / f"{name}.launcher.log"
        self.start(liftrl_bin, ["--runs-dir", str(runs), "--name", name, *args])

    def start(self, liftrl_bin, args):
        self.out = open(self.log, "a")
        cmd = [liftrl_bin, "train", "--learner", "external", "--quiet", *args]
        self.proc = subprocess.Popen(cmd, stdout=self.out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)

    def wait(self) -> int:
        try:
            return self.proc.wait(TIMEOUT)
        finally:
            self.out.close()

    def text(self) -> str:
        return self.log.read_text()

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.out.close()


@pytest.fixture
def launchers():
    started = []
    yield started
    for launcher in started:
        launcher.kill()


def metrics(run_dir: Path):
    with open(run_dir / "metrics.csv") as f:
        return list(csv.DictReader(f))


def data_address(a: np.ndarray) -> int:
    return a.__array_interface__["data"][0]


def test_attach_sees_every_segment_once_in_order_as_views_of_shared_memory(liftrl_bin, tmp_path, launchers):
    iterations, workers = 5, 2
    launchers.append(Launcher(liftrl_bin, tmp_path, "ext", "--workers", str(workers), "--envs", "4", "--iterations", str(iterations)))
    run = liftrl.attach(tmp_path / "ext", timeout=TIMEOUT)
    assert run.iteration == 0 and run.iterations == iterations
    assert run.layout[-1][0] == "obs_norm.var" and run.layout[-1][1] + 36 == run.n_floats
    lag_bound = run.config["pipeline"]["max_policy_lag"]
    last_seq, boundary = {}, {}
    pushed = None
    rng = np.random.default_rng(0)
    for it in range(iterations):
        segments = run.collect(timeout=TIMEOUT)
        assert [s.worker for s in segments] == list(range(workers))
        assert [s.index for s in segments] == [it] * workers, "segment `it` of every worker, once"
        for s in segments:
            t = len(s)
            assert len(s.obs) == t + 1 and len(s.actions) == len(s.rewards) == len(s.logp) == t
            seqs = s.seqs
            assert list(seqs) == list(range(seqs[0], seqs[0] + t + 1)), "samples in seq order"
            if s.worker in last_seq:
                assert seqs[0] == last_seq[s.worker], "a segment starts where the previous one ended"
                # Zero copy: the previous segment's bootstrap observation is the very same
                # shared-memory sample as this segment's first one.
                assert data_address(s.obs[0]) == data_address(boundary[s.worker])
                assert np.array_equal(s.obs[0], boundary[s.worker])
            last_seq[s.worker] = seqs[-1]
            boundary[s.worker] = s.obs[-1]
            v = s.versions
            assert v.max() <= it and v.min() >= max(0, it - lag_bound), v
            for arr in (s.obs[0], s.actions[0], s.logp[0], s.values[0], s.rewards[0], s.terminated[0]):
                assert arr.dtype == np.float32 and not arr.flags.writeable and not arr.flags.owndata
                assert isinstance(arr.base, liftrl.Segment)
            assert s.obs[1].shape == (4, 36) and s.actions[0].shape == (4, run.model_config["chunk_len"], 8)
            # The rewards of chunk 0 sit in the same step sample as the observation after it.
            assert abs(data_address(s.rewards[0]) - data_address(s.obs[1])) < 4 * 4 * 60
            assert np.all(np.isfinite(s.obs[0])) and np.all(np.isfinite(s.actions[0]))
        with pytest.raises(ValueError, match="180|floats|shape"):
            run.push_weights(np.zeros(run.n_floats - 1, np.float32))
        with pytest.raises(ValueError, match="float32"):
            run.push_weights(np.zeros(run.n_floats, np.float64))
        with pytest.raises(ValueError, match="float32"):
            run.push_weights(np.zeros((2, run.n_floats // 2), np.float32))
        bad = run.weights()
        bad[7] = np.nan
        with pytest.raises(ValueError, match="non-finite"):
            run.push_weights(bad)
        with pytest.raises(ValueError, match="unknown stat"):
            run.push_weights(run.weights(), stats={"loss/nope": 1.0})
        pushed = run.weights()
        pushed[: run.n_floats - 72] += rng.normal(0, 1e-3, run.n_floats - 72).astype(np.float32)
        assert run.push_weights(pushed, stats={"loss/policy": 0.25 + it}) == it + 1
        del segments
    assert run.finished
    final = run.close()
    run.detach()
    assert launchers[0].wait() == 0, launchers[0].text()
    assert np.array_equal(run_weights_of(final, run), pushed), "the final checkpoint holds the last pushed weights"
    rows = metrics(tmp_path / "ext")
    assert [int(r["iteration"]) for r in rows] == list(range(1, iterations + 1))
    assert [float(r["loss/policy"]) for r in rows] == [0.25 + i for i in range(iterations)]
    assert all(r["loss/value"] == "" for r in rows), "what the learner did not report stays empty"
    assert all(int(r["data/lost_segments"]) == 0 and int(r["data/dropped_segments"]) == 0 for r in rows)
    assert int(rows[-1]["data/segments"]) == iterations * workers


def run_weights_of(checkpoint: Path, run) -> np.ndarray:
    from safetensors.numpy import load_file

    tensors = load_file(str(checkpoint))
    flat = np.zeros(run.n_floats, np.float32)
    for name, offset, shape in run.layout:
        flat[offset : offset + int(np.prod(shape))] = tensors[name].reshape(-1)
    return flat


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def test_a_slow_learner_stalls_the_workers_and_loses_nothing(liftrl_bin, tmp_path, launchers):
    launchers.append(Launcher(liftrl_bin, tmp_path, "slow", "--workers", "1", "--envs", "4", "--iterations", "3"))
    run = liftrl.attach(tmp_path / "slow", timeout=TIMEOUT)
    segments = run.collect(timeout=TIMEOUT)
    worker = json.loads((tmp_path / "slow" / "processes.json").read_text())["worker-0"]["pid"]
    time.sleep(1.0)  # the worker runs up to the lag bound, then must wait
    before = cpu_seconds(worker)
    time.sleep(2.0)
    used = cpu_seconds(worker) - before
    assert used < 0.3, f"the worker used {used:.2f} s of CPU while the learner held its data: it should wait"
    run.push_weights(run.weights())
    del segments
    for it in (1, 2):
        segments = run.collect(timeout=TIMEOUT)
        assert [s.index for s in segments] == [it]
        run.push_weights(run.weights())
        del segments
    run.close()
    run.detach()
    assert launchers[0].wait() == 0, launchers[0].text()
    rows = metrics(tmp_path / "slow")
    assert [int(r["data/lost_segments"]) for r in rows] == [0, 0, 0]
    assert [int(r["data/dropped_segments"]) for r in rows] == [0, 0, 0]


DYING_LEARNER = textwrap.dedent(
    """
    import os, sys, liftrl
    run = liftrl.attach(sys.argv[1], timeout=120)
    for it in range(3):
        segments = run.collect(timeout=120)
        run.push_weights(run.weights())
        del segments
    os._exit(3)  # dies without closing: no final checkpoint, no goodbye
    """
)


def test_a_dead_learner_is_reported_and_the_run_resumes(liftrl_bin, tmp_path, launchers):
    args = ["--workers", "1", "--envs", "4", "--iterations", "5", "--set", "run.checkpoint_every=2"]
    launcher = Launcher(liftrl_bin, tmp_path, "dies", *args)
    launchers.append(launcher)
    child = subprocess.run([sys.executable, "-c", DYING_LEARNER, str(launcher.dir)], timeout=TIMEOUT, capture_output=True, text=True)
    assert child.returncode == 3, child.stderr
    rc = launcher.wait()
    assert rc != 0, "a learner that died must not look like a finished run"
    text = launcher.text()
    assert "external learner died" in text, text
    assert "--resume" in text and "iter_000002" in text, text
    assert not (launcher.dir / "checkpoints" / "final.safetensors").exists()

    launcher.start(liftrl_bin, ["--resume", str(launcher.dir)])
    run = liftrl.attach(launcher.dir, timeout=TIMEOUT)
    assert run.iteration == 2, "continues from the last checkpoint"
    for segments in run:
        assert [s.index for s in segments] == [run.iteration]
        run.push_weights(run.weights())
        del segments
    run.close()
    run.detach()
    assert launcher.wait() == 0, launcher.text()
    rows = metrics(launcher.dir)
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3, 4, 5], "the row of the lost update is dropped"


def test_attach_names_a_run_that_is_not_running(tmp_path):
    with pytest.raises(RuntimeError, match="nothere"):
        liftrl.attach(tmp_path / "nothere", timeout=0.5)


def test_init_makes_the_pretrained_model_the_starting_point(liftrl_bin, tmp_path, launchers, checkpoint):
    from safetensors.numpy import load_file

    launcher = Launcher(liftrl_bin, tmp_path, "init", "--workers", "1", "--envs", "4", "--iterations", "1", "--init", checkpoint)
    launchers.append(launcher)
    run = liftrl.attach(launcher.dir, timeout=TIMEOUT)
    assert run.iteration == 0
    weights = run.weights()
    pretrained = load_file(checkpoint)
    for name in ("head.mu.weight", "enc.0.attn.qkv.weight", "dec.ln_f.bias"):
        offset, shape = next((o, s) for n, o, s in run.layout if n == name)
        assert np.array_equal(weights[offset : offset + int(np.prod(shape))], pretrained[name].reshape(-1)), name
    for segments in run:
        run.push_weights(weights)
        del segments
    run.close()
    run.detach()
    assert launcher.wait() == 0, launcher.text()


def test_the_example_ppo_learner_learns_reach(liftrl_bin, tmp_path, launchers):
    pytest.importorskip("torch")
    example = Path(__file__).resolve().parents[1] / "examples" / "ppo.py"
    args = ["--preset", "reach", "--workers", "2", "--envs", "32", "--iterations", "50"]
    launcher = Launcher(liftrl_bin, tmp_path, "reach", *args)
    launchers.append(launcher)
    out = subprocess.run([sys.executable, str(example), str(launcher.dir)], timeout=600, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert launcher.wait() == 0, launcher.text()
    r = [float(row["train/step_reward"]) for row in metrics(launcher.dir)]
    start, end = np.mean(r[:5]), np.mean(r[-10:])
    assert end > start + 0.015, f"reward per step: first 5 iterations {start:.4f}, last 10 {end:.4f}"


def test_attach_refuses_a_serve_run(liftrl_bin, tmp_path, checkpoint):
    cmd = [liftrl_bin, "serve", "--checkpoint", checkpoint, "--workers", "1", "--envs", "4", "--runs-dir", str(tmp_path), "--name", "s", "--seconds", "60"]
    serve = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
    try:
        pids = tmp_path / "s" / "processes.json"
        t0 = time.monotonic()
        while not (pids.exists() and "worker-0" in pids.read_text()):
            assert time.monotonic() - t0 < TIMEOUT and serve.poll() is None, "serve did not start"
            time.sleep(0.1)
        with pytest.raises(RuntimeError, match="serve"):
            liftrl.attach(tmp_path / "s", timeout=5)
    finally:
        serve.kill()
        serve.wait()
