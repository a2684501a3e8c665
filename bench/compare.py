#!/usr/bin/env python3
"""liftrl against its peers, side by side in one run on this machine.

Two comparisons, each run in turn with its peer, A B A B …, at the same sizes and threads:
- sim: `liftrl bench sim --policy random` against MuJoCo stepping the same scene
  (bench/peers/mujoco_lift.py), env-steps/s at the same envs, threads and seconds, in
  three orders of stepping: "lockstep", every env one control step per call (a batched RL
  env's order with one action per policy pass: `--chunk 1` on both sides); "chunk", every env
  4 control steps per call (the order `liftrl train`'s workers step in, k = 4 actions per
  pass: `--chunk 4`); and "episode", each env's whole 250-step episode in turn
  (`mujoco.rollout`'s order: `--chunk 250`). The order matters to both: an env stepped many
  times in a row stays in the core's caches;
- policy: `liftrl bench policy` against PyTorch running the same model from the same checkpoint
  (bench/peers/torch_policy.py), inference chunks/s at batch 64 and PPO training samples/s at
  minibatch 512.
Each pair's ratio is ours / the peer's, reported with the min–max over the pairs. The pairs are
taken one right after the other so that a change in the machine's load hits both sides of a
pair alike; the load average is reported with every run, and the host's pace as our side saw
it ("pace": the FMAs fed from L1 over the register-only FMA peak, from our JSON; on the
first-generation EPYC ~1.0 when the core's caches serve us alone, 0.6-0.7 when they are shared,
which slows both sides but not always at the same moment; on the one Zen 5 EPYC with AVX-512
measured it read ~0.5 throughout, so there every pair was labelled "slow" and the labels mean
nothing). `liftrl bench pace` probes it before and after each peer run too; a pair is "at one
pace" when every probe of both sides reads >= 0.8 ("fast") or every one < 0.8 ("slow"), and the
ratios of those pairs are reported per pace beside the overall ones.

Usage:
  bench/peers/setup.sh [--torch]           # once: MuJoCo (and PyTorch) into bench/peers/.venv
  cargo build --release
  python3 bench/compare.py                 # both; 1 and 2 threads, 5 pairs each
  python3 bench/compare.py --only sim --threads 1 --pairs 3 --seconds 5 --json
  python3 bench/compare.py --only policy --threads 1 --torch-compile

Standard library only; the peer runs in bench/peers/.venv.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_json(cmd):
    p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if p.returncode != 0:
        raise SystemExit("compare.py: `%s` failed (exit %d):\n%s" % (" ".join(cmd), p.returncode, p.stderr.strip()))
    return json.loads(p.stdout)


def pace(a):
    """The host's pace now (`liftrl bench pace`): FMAs fed from L1 over the register-only peak."""
    return run_json([a.liftrl, "bench", "pace", "--json"])["l1_fma_of_peak"]


def peer_run(a, cmd):
    """The peer's run between two pace probes: (its JSON, [pace before, pace after])."""
    before = pace(a)
    out = run_json(cmd)
    return out, [before, pace(a)]


# A pair is taken at one pace when every probe of both sides is on one side of this: on the
# first-generation EPYC ~1.0 when the core's caches serve the process alone, 0.6-0.7 when they
# are shared (see the docstring; other CPUs read otherwise).
PACE_SPLIT = 0.8


def one_pace(paces):
    """"fast" or "slow" if every probe agrees, else None."""
    if all(p >= PACE_SPLIT for p in paces):
        return "fast"
    if all(p < PACE_SPLIT for p in paces):
        return "slow"
    return None


def ratio_stats(ratios):
    """The ratios' median and min-max, as every report here gives them."""
    return {"ratio_median": statistics.median(ratios), "ratio_min": min(ratios), "ratio_max": max(ratios)}


def by_pace(pairs, ratio):
    """Median and min-max of `ratio(pair)` over the pairs taken at one pace, per pace."""
    out = {}
    for which in ("fast", "slow"):
        r = [ratio(p) for p in pairs if p["at_one_pace"] == which]
        if r:
            out[which] = {"pairs": len(r), **ratio_stats(r)}
    return out


def pace_text(d):
    """`by_pace`'s result in one cell: `fast 3: 1.52 (1.40-1.60); slow 4: ...`."""
    return "; ".join("%s %d: %.2f (%.2f-%.2f)" % (k, v["pairs"], v["ratio_median"], v["ratio_min"], v["ratio_max"]) for k, v in d.items()) or "none at one pace"


# Control steps per episode (liftrl's default, bench/peers/mujoco_lift.py's EPISODE_STEPS).
EPISODE_STEPS = 250
# Actions per policy pass in `liftrl train` (the default `model.chunk_len`).
TRAIN_CHUNK = 4
# The orders of stepping: name → (liftrl bench sim's flags, mujoco_lift.py's flags).
ORDERS = {
    "lockstep": (["--chunk", "1"], ["--chunk", "1"]),
    "chunk": (["--chunk", str(TRAIN_CHUNK)], ["--chunk", str(TRAIN_CHUNK)]),
    "episode": (["--chunk", str(EPISODE_STEPS)], ["--chunk", str(EPISODE_STEPS)]),
}


def sim_pairs(a, t, order):
    peer = os.path.join(ROOT, "bench", "peers", "mujoco_lift.py")
    common = ["--envs", str(a.envs), "--threads", str(t), "--seconds", str(a.seconds), "--json"]
    ours_flags, peer_flags = ORDERS[order]
    pairs, version = [], None
    for i in range(a.pairs):
        ours = run_json([a.liftrl, "bench", "sim", "--policy", "random"] + ours_flags + common + [x for kv in a.liftrl_set for x in ("--set", kv)])
        theirs, peer_pace = peer_run(a, [a.python, peer] + peer_flags + common)
        version = theirs["mujoco_version"]
        ratio = ours["env_steps_per_s"] / theirs["env_steps_per_s"]
        paces = {"liftrl": [ours["pace"][at]["l1_fma_of_peak"] for at in ("start", "end")], "mujoco": peer_pace}
        at = one_pace(paces["liftrl"] + paces["mujoco"])
        pairs.append({"liftrl": ours["env_steps_per_s"], "mujoco": theirs["env_steps_per_s"], "ratio": ratio, "loadavg_1min": theirs["loadavg_1min"], "pace": paces, "at_one_pace": at})
        if not a.json:
            print(
                "sim, %s, threads %d, pair %d: liftrl %.0f, mujoco %.0f env-steps/s, ratio %.2f (load %.2f, pace %s: %.2f/%.2f, %.2f/%.2f)"
                % (order, t, i + 1, pairs[-1]["liftrl"], pairs[-1]["mujoco"], ratio, pairs[-1]["loadavg_1min"], at or "changed", *paces["liftrl"], *paces["mujoco"]),
                file=sys.stderr,
            )
    return {
        "peer": "mujoco",
        "mujoco_version": version,
        "order": order,
        "liftrl_set": a.liftrl_set,
        "envs": a.envs,
        "threads": t,
        "seconds": a.seconds,
        "pairs": pairs,
        **ratio_stats([p["ratio"] for p in pairs]),
        "at_one_pace": by_pace(pairs, lambda p: p["ratio"]),
    }


def policy_pairs(a, t, checkpoint):
    peer = os.path.join(ROOT, "bench", "peers", "torch_policy.py")
    sizes = ["--batch", "64", "--minibatch", "512", "--threads", str(t), "--seconds", str(a.policy_seconds), "--repeat", "3", "--json"]
    pairs, version = [], None
    for i in range(a.pairs):
        ours = run_json([a.liftrl, "bench", "policy", "--preset", "small"] + sizes)
        theirs, peer_pace = peer_run(a, [a.python, peer, "--checkpoint", checkpoint] + sizes + (["--compile"] if a.torch_compile else []))
        version = theirs["torch_version"]
        paces = {"liftrl": [ours["l1_fma_of_peak_min"], ours["l1_fma_of_peak_max"]], "pytorch": peer_pace}
        p = {"loadavg_1min": theirs["loadavg_1min"], "pace": paces, "at_one_pace": one_pace(paces["liftrl"] + paces["pytorch"])}
        for what, key in [("infer", "infer_chunks_per_s"), ("train", "train_samples_per_s")]:
            p[what] = {"liftrl": ours[key], "pytorch": theirs[key], "ratio": ours[key] / theirs[key]}
        pairs.append(p)
        if not a.json:
            print(
                "policy, threads %d, pair %d: inference liftrl %.0f, pytorch %.0f chunks/s (%.2f); training liftrl %.0f, pytorch %.0f samples/s (%.2f) (load %.2f, pace %s)"
                % (t, i + 1, p["infer"]["liftrl"], p["infer"]["pytorch"], p["infer"]["ratio"], p["train"]["liftrl"], p["train"]["pytorch"], p["train"]["ratio"], p["loadavg_1min"], p["at_one_pace"] or "changed"),
                file=sys.stderr,
            )
    out = {"peer": "pytorch", "torch_version": version, "torch_compile": a.torch_compile, "threads": t, "batch": 64, "minibatch": 512, "pairs": pairs}
    for what in ["infer", "train"]:
        out[what] = {
            "liftrl_median": statistics.median(p[what]["liftrl"] for p in pairs),
            "pytorch_median": statistics.median(p[what]["pytorch"] for p in pairs),
            **ratio_stats([p[what]["ratio"] for p in pairs]),
            "at_one_pace": by_pace(pairs, lambda p, what=what: p[what]["ratio"]),
        }
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--liftrl", default=os.path.join(ROOT, "target", "release", "liftrl"), help="the liftrl binary (default: target/release/liftrl)")
    ap.add_argument("--python", default=os.path.join(ROOT, "bench", "peers", ".venv", "bin", "python"), help="Python with the peers (default: bench/peers/.venv)")
    ap.add_argument("--only", choices=["sim", "policy"], help="run one comparison (default: both)")
    ap.add_argument("--envs", type=int, default=64, help="sim: envs (default 64)")
    ap.add_argument("--threads", type=int, action="append", help="thread counts (repeatable; default 1 and 2)")
    ap.add_argument("--pairs", type=int, default=5, help="A B pairs per comparison and thread count (default 5)")
    ap.add_argument("--seconds", type=float, default=10.0, help="sim: measured seconds per run (default 10)")
    ap.add_argument("--order", choices=list(ORDERS) + ["all"], default="all", help="sim: the order of stepping (default all three; see above)")
    ap.add_argument("--liftrl-set", action="append", default=[], metavar="KEY=VALUE", help="sim: an env config override for our side (repeatable), e.g. env.solver.implicit_coriolis=true")
    ap.add_argument("--policy-seconds", type=float, default=1.0, help="policy: seconds per timed run, 3 runs per figure (default 1)")
    ap.add_argument("--torch-compile", action="store_true", help="policy: run the PyTorch peer under torch.compile (~1 min of compiling per run)")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    a = ap.parse_args()
    threads = a.threads or [1, 2]
    for path, what in [(a.liftrl, "liftrl binary (cargo build --release)"), (a.python, "peer Python (bench/peers/setup.sh)")]:
        if not os.access(path, os.X_OK):
            raise SystemExit("compare.py: %s not found at %s" % (what, os.path.relpath(path)))
    if a.pairs < 1:
        raise SystemExit("compare.py: --pairs must be at least 1")
    out = {}
    if a.only in (None, "sim"):
        orders = list(ORDERS) if a.order == "all" else [a.order]
        out["sim"] = [sim_pairs(a, t, order) for order in orders for t in threads]
    if a.only in (None, "policy"):
        with tempfile.TemporaryDirectory(prefix="liftrl-compare-") as d:
            checkpoint = os.path.join(d, "model.safetensors")
            # The model both sides time: ours writes it, the peer loads it with the README's loader.
            run_json([a.liftrl, "bench", "policy", "--preset", "small", "--infer-only", "--seconds", "0.1", "--repeat", "1", "--save-model", checkpoint, "--json"])
            out["policy"] = [policy_pairs(a, t, checkpoint) for t in threads]
    if a.json:
        print(json.dumps(out))
        return
    if "sim" in out:
        print("simulation, %d envs, random actions (liftrl bench sim%s vs bench/peers/mujoco_lift.py)" % (a.envs, "".join(" --set " + kv for kv in a.liftrl_set)))
        print("%-10s %-8s %14s %14s %22s   %s" % ("order", "threads", "liftrl /s", "mujoco /s", "ratio median (min-max)", "pairs at one pace"))
        for r in out["sim"]:
            ours = statistics.median(p["liftrl"] for p in r["pairs"])
            theirs = statistics.median(p["mujoco"] for p in r["pairs"])
            print("%-10s %-8d %14.0f %14.0f %10.2f (%.2f-%.2f)   %s" % (r["order"], r["threads"], ours, theirs, r["ratio_median"], r["ratio_min"], r["ratio_max"], pace_text(r["at_one_pace"])))
    if "policy" in out:
        mode = "torch.compile" if a.torch_compile else "eager"
        print("policy, small model, k = 4 (liftrl bench policy vs bench/peers/torch_policy.py, PyTorch %s)" % mode)
        print("%-8s %-28s %12s %12s %22s   %s" % ("threads", "figure", "liftrl /s", "pytorch /s", "ratio median (min-max)", "pairs at one pace"))
        for r in out["policy"]:
            for what, label in [("infer", "inference chunks, batch 64"), ("train", "PPO samples, minibatch 512")]:
                x = r[what]
                print("%-8d %-28s %12.0f %12.0f %10.2f (%.2f-%.2f)   %s" % (r["threads"], label, x["liftrl_median"], x["pytorch_median"], x["ratio_median"], x["ratio_min"], x["ratio_max"], pace_text(x["at_one_pace"])))


if __name__ == "__main__":
    main()
