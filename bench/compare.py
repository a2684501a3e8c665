#!/usr/bin/env python3
"""liftrl against its peers, side by side in one run on this machine.

Runs `liftrl bench sim --policy random` and MuJoCo stepping the same scene
(bench/peers/mujoco_lift.py) in turn, A B A B …, at the same envs, threads and seconds, and
prints each pair's ratio (ours / MuJoCo's env-steps/s) with the min–max over the pairs. The
pairs are taken one right after the other so that a change in the machine's load hits both
sides of a pair alike; the load average is reported with every run.

Usage:
  bench/peers/setup.sh                     # once: MuJoCo into bench/peers/.venv
  cargo build --release
  python3 bench/compare.py                 # 1 and 2 threads, 5 pairs each, 10 s per run
  python3 bench/compare.py --threads 1 --pairs 3 --seconds 5 --json

Standard library only; the peer runs in bench/peers/.venv.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_json(cmd):
    p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if p.returncode != 0:
        raise SystemExit("compare.py: `%s` failed (exit %d):\n%s" % (" ".join(cmd), p.returncode, p.stderr.strip()))
    return json.loads(p.stdout)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--liftrl", default=os.path.join(ROOT, "target", "release", "liftrl"), help="the liftrl binary (default: target/release/liftrl)")
    ap.add_argument("--python", default=os.path.join(ROOT, "bench", "peers", ".venv", "bin", "python"), help="Python with mujoco (default: bench/peers/.venv)")
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--threads", type=int, action="append", help="thread counts (repeatable; default 1 and 2)")
    ap.add_argument("--pairs", type=int, default=5, help="A B pairs per thread count (default 5)")
    ap.add_argument("--seconds", type=float, default=10.0, help="measured seconds per run (default 10)")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    a = ap.parse_args()
    threads = a.threads or [1, 2]
    for path, what in [(a.liftrl, "liftrl binary (cargo build --release)"), (a.python, "peer Python (bench/peers/setup.sh)")]:
        if not os.access(path, os.X_OK):
            raise SystemExit("compare.py: %s not found at %s" % (what, os.path.relpath(path)))
    if a.pairs < 1:
        raise SystemExit("compare.py: --pairs must be at least 1")
    peer = os.path.join(ROOT, "bench", "peers", "mujoco_lift.py")
    results = []
    for t in threads:
        common = ["--envs", str(a.envs), "--threads", str(t), "--seconds", str(a.seconds), "--json"]
        pairs = []
        for i in range(a.pairs):
            ours = run_json([a.liftrl, "bench", "sim", "--policy", "random"] + common)
            theirs = run_json([a.python, peer] + common)
            ratio = ours["env_steps_per_s"] / theirs["env_steps_per_s"]
            pairs.append({"liftrl": ours["env_steps_per_s"], "mujoco": theirs["env_steps_per_s"], "ratio": ratio, "loadavg_1min": theirs["loadavg_1min"]})
            if not a.json:
                print("threads %d pair %d: liftrl %.0f, mujoco %.0f env-steps/s, ratio %.2f (load %.2f)" % (t, i + 1, pairs[-1]["liftrl"], pairs[-1]["mujoco"], ratio, pairs[-1]["loadavg_1min"]), file=sys.stderr)
        ratios = [p["ratio"] for p in pairs]
        results.append(
            {
                "peer": "mujoco",
                "mujoco_version": theirs["mujoco_version"],
                "envs": a.envs,
                "threads": t,
                "seconds": a.seconds,
                "pairs": pairs,
                "ratio_median": statistics.median(ratios),
                "ratio_min": min(ratios),
                "ratio_max": max(ratios),
            }
        )
    if a.json:
        print(json.dumps({"sim": results}))
        return
    print("simulation, %d envs, random actions (liftrl bench sim vs bench/peers/mujoco_lift.py)" % a.envs)
    print("%-8s %14s %14s %22s" % ("threads", "liftrl /s", "mujoco /s", "ratio median (min-max)"))
    for r in results:
        ours = statistics.median(p["liftrl"] for p in r["pairs"])
        theirs = statistics.median(p["mujoco"] for p in r["pairs"])
        print("%-8d %14.0f %14.0f %10.2f (%.2f-%.2f)" % (r["threads"], ours, theirs, r["ratio_median"], r["ratio_min"], r["ratio_max"]))


if __name__ == "__main__":
    main()
