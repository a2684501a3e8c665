#!/usr/bin/env python3
"""Cache misses per env step: liftrl's simulator against MuJoCo, counted under valgrind.

Timings on a shared VM move by a third from run to run; cache misses counted by valgrind's
cachegrind do not (they depend on the binary, its inputs and the simulated caches only). This
runs each stepper twice under cachegrind for two lengths of time and divides the difference in
data misses of the last cache level by the difference in env steps, so that building the scene,
warming up and exiting cancel out:

- liftrl `bench sim --policy random --threads 1` in lockstep (`--chunk 1`: every env one control
  step in turn, a batched RL env's order) and in episode order (`--chunk 250`);
- MuJoCo (bench/peers/mujoco_lift.py, if bench/peers/.venv has it) in lockstep (`--chunk 1`).

The last level is set to a core's L2 (default 512 KB, 8-way: Zen 1 to Zen 3), so a miss there
is a trip to L3 or memory, the part of a step that slows when the neighbours load the host.

Usage: python3 bench/cache_misses.py [--envs 64] [--ll-bytes 524288] [--seconds 20 60] [--json]
Needs valgrind (on PATH); runs ~10 minutes on one core.
"""

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile

from compare import EPISODE_STEPS, ORDERS, ROOT

HERE = os.path.dirname(os.path.abspath(__file__))
# Bytes per cache line, simulated and reported.
LINE = 64


def counted(cmd, d1, ll):
    """Runs `cmd` under cachegrind; returns (instructions, last-level data misses, its stdout)."""
    with tempfile.TemporaryDirectory() as tmp:
        vg = [
            "valgrind", "--tool=cachegrind", "--cache-sim=yes", f"--D1={d1},8,{LINE}", f"--LL={ll},8,{LINE}",
            f"--cachegrind-out-file={os.path.join(tmp, 'cg.out')}",
        ]
        p = subprocess.run(vg + cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"cache_misses.py: {' '.join(cmd)} failed under valgrind (exit {p.returncode}):\n{p.stderr[-2000:]}")

    def total(label):
        m = re.search(rf"==\d+== {label}:\s+([\d,]+)", p.stderr)
        if not m:
            raise SystemExit(f"cache_misses.py: no '{label}' line in valgrind's summary of {' '.join(cmd)}")
        return int(m.group(1).replace(",", ""))

    return total(r"I\s+refs"), total(r"LLd misses"), p.stdout


def env_steps(stdout, who):
    try:
        return json.loads(stdout)["env_steps"]
    except (ValueError, KeyError) as e:
        raise SystemExit(f"cache_misses.py: {who} printed no JSON with env_steps ({e})")


def per_step(name, make_cmd, seconds, d1, ll):
    """Misses and instructions per env step from two runs of different lengths."""
    runs = []
    for s in seconds:
        instr, misses, out = counted(make_cmd(s), d1, ll)
        runs.append((instr, misses, env_steps(out, name)))
        print(f"  {name}, {s} s: {runs[-1][2]} env steps, {instr:,} instructions, {misses:,} misses", file=sys.stderr, flush=True)
    (i0, m0, n0), (i1, m1, n1) = runs
    if n1 <= n0:
        raise SystemExit(f"cache_misses.py: {name}: the longer run stepped no more envs ({n1} vs {n0}); raise --seconds")
    dn = n1 - n0
    return {"name": name, "env_steps": [n0, n1], "misses_per_env_step": (m1 - m0) / dn,
            "instructions_per_env_step": (i1 - i0) / dn,
            "misses_per_1000_instructions": 1000 * (m1 - m0) / max(i1 - i0, 1)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--liftrl", default=os.path.join(ROOT, "target", "release", "liftrl"), help="the liftrl binary (default: target/release/liftrl)")
    ap.add_argument("--python", default=os.path.join(HERE, "peers", ".venv", "bin", "python"), help="Python with mujoco (default: bench/peers/.venv)")
    ap.add_argument("--envs", type=int, default=64, help="envs stepped together (default 64)")
    ap.add_argument("--ll-bytes", type=int, default=512 * 1024, help="size of the simulated last cache level, bytes (default 524288: one core's L2)")
    ap.add_argument("--d1-bytes", type=int, default=32 * 1024, help="size of the simulated L1 data cache, bytes (default 32768)")
    ap.add_argument("--seconds", type=float, nargs=2, default=[20.0, 60.0], metavar=("SHORT", "LONG"),
                    help="the two runs' lengths in (valgrind-slowed) wall-clock seconds (default 20 60)")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    a = ap.parse_args()
    if shutil.which("valgrind") is None:
        raise SystemExit("cache_misses.py: valgrind is not on PATH (Debian: apt-get install valgrind)")
    if not os.access(a.liftrl, os.X_OK):
        raise SystemExit(f"cache_misses.py: --liftrl {a.liftrl} is not an executable; build it with cargo build --release")
    if a.envs < 1 or not 0 < a.seconds[0] < a.seconds[1]:
        raise SystemExit("cache_misses.py: --envs must be at least 1 and --seconds SHORT LONG with 0 < SHORT < LONG")

    def common(s):
        return ["--envs", str(a.envs), "--threads", "1", "--seconds", str(s), "--json"]

    def ours(order):
        return lambda s: [a.liftrl, "bench", "sim", "--policy", "random"] + ORDERS[order][0] + common(s)

    rows = [
        per_step("liftrl lockstep (--chunk 1)", ours("lockstep"), a.seconds, a.d1_bytes, a.ll_bytes),
        per_step(f"liftrl episode order (--chunk {EPISODE_STEPS})", ours("episode"), a.seconds, a.d1_bytes, a.ll_bytes),
    ]
    peer = os.path.join(HERE, "peers", "mujoco_lift.py")
    if os.access(a.python, os.X_OK) and subprocess.run([a.python, "-c", "import mujoco"], capture_output=True).returncode == 0:
        rows.append(per_step("MuJoCo lockstep (--chunk 1)", lambda s: [a.python, peer] + ORDERS["lockstep"][1] + common(s),
                             a.seconds, a.d1_bytes, a.ll_bytes))
    else:
        print("cache_misses.py: no mujoco in --python; run bench/peers/setup.sh for the peer's row", file=sys.stderr)
    if a.json:
        print(json.dumps({"envs": a.envs, "ll_bytes": a.ll_bytes, "d1_bytes": a.d1_bytes, "seconds": a.seconds, "rows": rows}, indent=1))
        return
    print(f"last-level data misses per env step, {a.envs} envs, 1 thread, simulated LL {a.ll_bytes // 1024} KB:")
    for r in rows:
        print(f"  {r['name']:<38} {r['misses_per_env_step']:8.1f} misses ({r['misses_per_env_step'] * LINE / 1024:5.1f} KB)"
              f"  {r['instructions_per_env_step'] / 1000:7.1f}k instructions  {r['misses_per_1000_instructions']:6.2f} per 1,000")


if __name__ == "__main__":
    main()
