"""Env-steps/s of the gymnasium vector env from Python against ``liftrl bench sim``, measured
in turn in one run (A B A B …) so that both see the same machine load.

    python -m liftrl.bench --envs 64 --threads 1 --seconds 5 --repeats 3 [--liftrl PATH] [--json]

Both step ``--envs`` envs on ``--threads`` threads with uniform random actions in [-1, 1] for
``--seconds`` after a warm-up (``bench sim`` draws its actions in Rust, this loop with numpy,
and the draw is part of the timed loop, as a user's own loop would have it). Printed: each
pair's env-steps/s and ratio (Python / CLI), and the ratio's min–max.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time

import numpy as np

from .vector import FrankaLiftVectorEnv


def python_rate(envs: int, threads: int, seconds: float, seed: int = 0) -> float:
    """Env-steps/s of :class:`FrankaLiftVectorEnv` stepped from Python with random actions."""
    venv = FrankaLiftVectorEnv(envs, seed=seed, threads=threads)
    venv.reset(seed=seed)
    rng = np.random.default_rng(seed)
    warm = time.perf_counter() + min(1.0, 0.1 * seconds)
    while time.perf_counter() < warm:
        venv.step(rng.uniform(-1, 1, (envs, 8)).astype(np.float32))
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        venv.step(rng.uniform(-1, 1, (envs, 8)).astype(np.float32))
        steps += 1
    return steps * envs / (time.perf_counter() - t0)


def cli_rate(liftrl: str, envs: int, threads: int, seconds: float) -> float:
    """``env_steps_per_s`` of ``liftrl bench sim --json`` with the same envs and threads."""
    cmd = [liftrl, "bench", "sim", "--envs", str(envs), "--threads", str(threads), "--seconds", str(seconds), "--json"]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(out.stdout)["env_steps_per_s"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m liftrl.bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", type=int, default=64, help="envs per batch (default 64)")
    p.add_argument("--threads", type=int, default=1, help="simulation threads (default 1)")
    p.add_argument("--seconds", type=float, default=5.0, help="measured seconds per run (default 5)")
    p.add_argument("--repeats", type=int, default=3, help="pairs of runs (default 3)")
    p.add_argument("--liftrl", default=shutil.which("liftrl") or "target/release/liftrl", help="the liftrl binary (default: on PATH, else target/release/liftrl)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    a = p.parse_args(argv)
    if a.envs < 1 or a.threads < 1 or a.repeats < 1 or not a.seconds > 0:
        p.error("--envs, --threads and --repeats must be at least 1 and --seconds positive")
    if not shutil.which(a.liftrl):
        p.error(f"--liftrl {a.liftrl}: no such executable (cargo build --release, or give its path)")
    pairs = []
    for i in range(a.repeats):
        cli = cli_rate(a.liftrl, a.envs, a.threads, a.seconds)
        py = python_rate(a.envs, a.threads, a.seconds)
        pairs.append({"cli_env_steps_per_s": cli, "python_env_steps_per_s": py, "ratio": py / cli})
        if not a.json:
            print(f"pair {i + 1}: bench sim {cli:8.0f}  python {py:8.0f} env-steps/s  ratio {py / cli:.3f}", file=sys.stderr)
    ratios = [x["ratio"] for x in pairs]
    result = {"envs": a.envs, "threads": a.threads, "seconds": a.seconds, "pairs": pairs, "ratio_min": min(ratios), "ratio_max": max(ratios)}
    if a.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"python / bench sim: {min(ratios):.3f}–{max(ratios):.3f} over {a.repeats} pairs ({a.envs} envs, {a.threads} threads)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
