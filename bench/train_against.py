#!/usr/bin/env python3
"""`liftrl train` with this build against another build of liftrl, side by side in one run.

Runs `liftrl train --iterations N` with each build in turn, the baseline first in the odd pairs
and ours first in the even ones, so that a change in the machine's speed hits both sides alike;
each build trains on its own default config, so the comparison is of the same PPO work per
update when the two defaults agree on it (they do from f4d1e55, the build of 2026-12-15, on:
5 epochs x 4 minibatches of ~6,100 env steps). A run's rate is the median of its
`perf/env_steps_per_s` over the iterations after the first `--skip` (start-up and the first
updates left out), read from its `metrics.csv`; a pair's ratio is ours / the baseline's, reported
with the min-max over the pairs. Beside it, from our runs' `metrics.csv` where the build writes
them: the share of the bound reached (`perf/of_bound`) and the CPU seconds per update of the
learner, the workers and the actor.

The host's pace is probed with our build (`liftrl bench pace`) before and after every run, and
pairs whose four probes all read >= 0.8 ("fast") or all < 0.8 ("slow") are reported per pace
too (see bench/compare.py; the split is the first-generation EPYC's, and on the one Zen 5 with
AVX-512 measured, where the probe read ~0.5 throughout, every pair was "slow" and the label
means nothing). Over a run of a minute the pace may change more often than the probes see, so
treat the per-pace figures as a hint.

The baseline is a liftrl binary (`--baseline path/to/liftrl`) or a git revision of this
repository (`--baseline-rev f4d1e55`), checked out in a git worktree under
target/baseline/<commit> and built there once with `cargo build --release` (5-12 minutes on 2
cores; later runs reuse it; `git worktree remove target/baseline/<commit>` deletes it).

Usage:
  cargo build --release
  python3 bench/train_against.py --baseline-rev f4d1e55                # 4 pairs of 40 iterations
  python3 bench/train_against.py --baseline other/target/release/liftrl --pairs 2 --json
  python3 bench/train_against.py --baseline-rev f4d1e55 --train-arg=--envs=32

Standard library only.
"""

import argparse
import csv
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile

from compare import ROOT, by_pace, one_pace, pace, pace_text, ratio_stats

# Columns read from a run's metrics.csv, beside the rate (absent from builds before 2026-12-16).
EXTRA = {
    "of_bound": "perf/of_bound",
    "learner_cpu_s": "perf/learner_cpu_s",
    "worker_cpu_s": "perf/worker_cpu_s",
    "actor_cpu_s": "perf/actor_cpu_s",
    "update_s": "perf/update_s",
}
RATE = "perf/env_steps_per_s"


def rel(path):
    return os.path.relpath(path, ROOT)


def build_rev(rev):
    """The liftrl binary of git revision `rev`, built in a worktree under target/baseline/."""
    try:
        p = subprocess.run(["git", "-C", ROOT, "rev-parse", "--verify", "--quiet", rev + "^{commit}"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    except FileNotFoundError:
        raise SystemExit("train_against.py: --baseline-rev %r needs git, which is not on PATH" % rev)
    if p.returncode != 0:
        raise SystemExit("train_against.py: --baseline-rev: %r is not a commit of this repository" % rev)
    commit = p.stdout.strip()
    tree = os.path.join(ROOT, "target", "baseline", commit[:12])
    binary = os.path.join(tree, "target", "release", "liftrl")
    if not os.path.isdir(tree):
        print("train_against.py: checking out %s in %s" % (commit[:12], rel(tree)), file=sys.stderr)
        os.makedirs(os.path.dirname(tree), exist_ok=True)
        # A worktree whose directory went with `cargo clean` is still registered: forget it first.
        subprocess.run(["git", "-C", ROOT, "worktree", "prune"], check=False)
        if subprocess.run(["git", "-C", ROOT, "worktree", "add", "--detach", tree, commit], stdout=subprocess.DEVNULL).returncode != 0:
            raise SystemExit("train_against.py: --baseline-rev: `git worktree add` of %s in %s failed (its message is above)" % (commit[:12], rel(tree)))
    if not os.access(binary, os.X_OK):
        print("train_against.py: building %s there (cargo build --release: 5-12 min on 2 cores, once)" % commit[:12], file=sys.stderr)
        if subprocess.run(["cargo", "build", "--release"], cwd=tree).returncode != 0:
            raise SystemExit("train_against.py: building %s in %s failed (its cargo output is above)" % (commit[:12], rel(tree)))
    return binary, commit


def train(binary, args, runs_dir, name):
    """One `train` run; its medians over the iterations after --skip, and its build's commit."""
    quiet = [] if "--quiet" in args.train_arg else ["--quiet"]
    cmd = [binary, "train", "--iterations", str(args.iterations), "--name", name, "--runs-dir", runs_dir] + quiet + args.train_arg
    log = os.path.join(runs_dir, name + ".log")
    with open(log, "w") as f:
        code = subprocess.run(cmd, stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT).returncode
    if code != 0:
        with open(log) as f:
            tail = f.read()[-2000:]
        raise SystemExit("train_against.py: `%s` failed (exit %d):\n%s" % (" ".join([rel(binary)] + cmd[1:]), code, tail.strip()))
    run = os.path.join(runs_dir, name)
    try:
        with open(os.path.join(run, "metrics.csv"), newline="") as f:
            rows = [r for r in csv.DictReader(f) if int(r["iteration"]) > args.skip]
    except (OSError, KeyError, ValueError) as e:
        raise SystemExit("train_against.py: %s's run left no readable metrics.csv with iteration and %s columns (%s)" % (rel(binary), RATE, e))
    if not rows:
        raise SystemExit("train_against.py: %s's run has no iteration after --skip %d" % (rel(binary), args.skip))
    out = {"env_steps_per_s": statistics.median(float(r[RATE]) for r in rows), "iterations_counted": len(rows)}
    for key, col in EXTRA.items():
        if col in rows[0]:
            out[key] = statistics.median(float(r[col]) for r in rows)
    try:
        with open(os.path.join(run, "provenance.json")) as f:
            out["git_commit"] = json.load(f)["launches"][-1].get("git_commit")
    except (OSError, ValueError, KeyError, IndexError):
        pass
    return out


def loadavg():
    with open("/proc/loadavg") as f:
        return float(f.read().split()[0])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--liftrl", default=os.path.join(ROOT, "target", "release", "liftrl"), help="our liftrl binary (default: target/release/liftrl)")
    base = ap.add_mutually_exclusive_group(required=True)
    base.add_argument("--baseline", metavar="BINARY", help="the other build's liftrl binary")
    base.add_argument("--baseline-rev", metavar="REV", help="a git revision of this repository, built in target/baseline/<commit>")
    ap.add_argument("--pairs", type=int, default=4, help="pairs of runs (default 4)")
    ap.add_argument("--iterations", type=int, default=40, help="training iterations per run (default 40)")
    ap.add_argument("--skip", type=int, default=5, help="first iterations left out of a run's median (default 5)")
    ap.add_argument("--train-arg", action="append", default=[], metavar="ARG", help="an argument for both builds' `train` (repeatable), e.g. --train-arg=--envs=32")
    ap.add_argument("--keep", metavar="DIR", help="keep the runs (and their logs) in DIR instead of a temporary directory")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    a = ap.parse_args()
    if a.pairs < 1:
        raise SystemExit("train_against.py: --pairs must be at least 1")
    if a.skip < 0 or a.iterations <= a.skip:
        raise SystemExit("train_against.py: --iterations (%d) must exceed --skip (%d), which must not be negative" % (a.iterations, a.skip))
    if not os.access(a.liftrl, os.X_OK):
        raise SystemExit("train_against.py: our liftrl binary not found at %s (cargo build --release)" % a.liftrl)
    if a.baseline is not None:
        baseline, rev = a.baseline, None
        if not os.access(baseline, os.X_OK):
            raise SystemExit("train_against.py: --baseline: no executable at %s" % baseline)
    else:
        baseline, rev = build_rev(a.baseline_rev)

    runs_dir = a.keep or tempfile.mkdtemp(prefix="liftrl-train-against-")
    os.makedirs(runs_dir, exist_ok=True)
    pairs = []
    try:
        for i in range(a.pairs):
            sides = [("baseline", baseline), ("ours", a.liftrl)]
            if i % 2 == 1:
                sides.reverse()
            p = {"first": sides[0][0], "pace": {}, "loadavg_1min": {}}
            for side, binary in sides:
                before = pace(a)
                p[side] = train(binary, a, runs_dir, "%s%d" % (side, i + 1))
                p["pace"][side] = [before, pace(a)]
                p["loadavg_1min"][side] = loadavg()
            p["ratio"] = p["ours"]["env_steps_per_s"] / p["baseline"]["env_steps_per_s"]
            p["at_one_pace"] = one_pace(p["pace"]["ours"] + p["pace"]["baseline"])
            pairs.append(p)
            # Progress on stderr, with --json too (stdout holds the JSON).
            print(
                "pair %d (%s first): ours %.0f, baseline %.0f env-steps/s, ratio %.2f (pace %s: %.2f/%.2f, %.2f/%.2f)"
                % (i + 1, p["first"], p["ours"]["env_steps_per_s"], p["baseline"]["env_steps_per_s"], p["ratio"], p["at_one_pace"] or "changed", *p["pace"]["ours"], *p["pace"]["baseline"]),
                file=sys.stderr,
            )
    finally:
        if not a.keep:
            shutil.rmtree(runs_dir, ignore_errors=True)

    out = {
        "ours": {"binary": rel(a.liftrl)},
        "baseline": {"binary": rel(baseline), "rev": rev},
        "iterations": a.iterations,
        "skip": a.skip,
        "train_args": a.train_arg,
        "pairs": pairs,
        "ours_median": statistics.median(p["ours"]["env_steps_per_s"] for p in pairs),
        "baseline_median": statistics.median(p["baseline"]["env_steps_per_s"] for p in pairs),
        **ratio_stats([p["ratio"] for p in pairs]),
        "at_one_pace": by_pace(pairs, lambda p: p["ratio"]),
    }
    if a.keep:
        out["runs_dir"] = a.keep
    if a.json:
        print(json.dumps(out))
        return
    print("liftrl train --iterations %d%s, median of iterations %d-%d, %d pairs" % (a.iterations, "".join(" " + x for x in a.train_arg), a.skip + 1, a.iterations, len(pairs)))
    print("  ours      %s: %.0f env-steps/s (median)" % (rel(a.liftrl), out["ours_median"]))
    print("  baseline  %s: %.0f env-steps/s (median)" % (rel(baseline), out["baseline_median"]))
    print("  ratio     %.2f (%.2f-%.2f); pairs at one pace: %s" % (out["ratio_median"], out["ratio_min"], out["ratio_max"], pace_text(out["at_one_pace"])))
    bound = [p["ours"]["of_bound"] for p in pairs if "of_bound" in p["ours"]]
    if bound:
        print("  ours at %.2f-%.2f of the bound" % (min(bound), max(bound)))


if __name__ == "__main__":
    main()
