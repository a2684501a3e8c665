#!/usr/bin/env python3
"""The Python learner (python/examples/ppo.py, PyTorch, through `liftrl.attach`) against
liftrl's own PPO learner, same config, same machine, in turn (A B A B …).

    python3 bench/python_learner.py --python bench/peers/.venv/bin/python --pairs 3 --iterations 10

`--python` must have torch and the liftrl package (`pip install ./python torch`). Each run is a
fresh `liftrl train` on the default config (override with `--set`, repeatable); its
env-steps/s is env steps over wall seconds from the end of iteration 1 to the last one (the
start-up and the first collection left out), from its metrics.csv. Prints one line per run and
the ratio Python / Rust per pair and overall (min–max); `--json` for a machine-readable summary.
"""
import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def rate(run_dir: Path) -> dict:
    with open(run_dir / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    first, last = rows[0], rows[-1]
    steps = int(last["env_steps"]) - int(first["env_steps"])
    secs = float(last["wall_s"]) - float(first["wall_s"])
    update = sum(float(r["perf/update_s"]) for r in rows[1:]) / max(len(rows) - 1, 1)
    return {"env_steps_per_s": steps / secs, "update_s": update, "iterations": len(rows)}


def run_rust(liftrl: str, runs: Path, name: str, args) -> dict:
    cmd = [liftrl, "train", "--runs-dir", str(runs), "--name", name, "--iterations", str(args.iterations), "--quiet"]
    for s in args.set:
        cmd += ["--set", s]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=3600)
    return rate(runs / name)


def run_python(liftrl: str, runs: Path, name: str, args) -> dict:
    cmd = [liftrl, "train", "--learner", "external", "--runs-dir", str(runs), "--name", name, "--iterations", str(args.iterations), "--quiet"]
    for s in args.set:
        cmd += ["--set", s]
    launcher = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        subprocess.run([args.python, str(REPO / "python" / "examples" / "ppo.py"), str(runs / name)], check=True, stdout=subprocess.DEVNULL, timeout=3600)
        if launcher.wait(120) != 0:
            raise RuntimeError(f"the launcher of {name} failed")
    finally:
        if launcher.poll() is None:
            launcher.kill()
    return rate(runs / name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--python", required=True, help="a Python with torch and liftrl installed")
    ap.add_argument("--liftrl", default=str(REPO / "target" / "release" / "liftrl"))
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override for both")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    runs = Path(tempfile.mkdtemp(prefix="liftrl-pylearner-"))
    results = []
    try:
        for p in range(args.pairs):
            rust = run_rust(args.liftrl, runs, f"rust-{p}", args)
            py = run_python(args.liftrl, runs, f"python-{p}", args)
            pair = {"rust": rust, "python": py, "ratio": py["env_steps_per_s"] / rust["env_steps_per_s"]}
            results.append(pair)
            if not args.json:
                print(
                    f"pair {p}: rust {rust['env_steps_per_s']:.0f} env-steps/s (update {rust['update_s']:.2f} s), "
                    f"python {py['env_steps_per_s']:.0f} (update {py['update_s']:.2f} s), ratio {pair['ratio']:.2f}",
                    flush=True,
                )
    finally:
        shutil.rmtree(runs, ignore_errors=True)
    ratios = [r["ratio"] for r in results]
    summary = {"pairs": results, "ratio_min": min(ratios), "ratio_max": max(ratios), "cores": os.cpu_count(), "load_avg": os.getloadavg()}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"python / rust learner: {min(ratios):.2f}–{max(ratios):.2f} (load average {os.getloadavg()[0]:.2f}, {os.cpu_count()} cores)")


if __name__ == "__main__":
    sys.exit(main())
