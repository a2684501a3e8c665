"""Reads a liftrl run's TensorBoard logs with TensorBoard's own reader and prints them as JSON.

    python read_tensorboard.py runs/<name>

Output: {"<run dir relative to tb/>": {"<tag>": [[step, value], ...]}} for `tb/` and `tb/time/`,
through `event_accumulator.EventAccumulator` (the loader `tensorboard --logdir` uses, which
checks the records' CRCs and applies session STARTs). tests/tensorboard.rs compares it with
metrics.csv.
"""
import json
import os
import sys

from tensorboard.backend.event_processing import event_accumulator


def main():
    run = sys.argv[1]
    out = {}
    for sub in ["tb", os.path.join("tb", "time")]:
        acc = event_accumulator.EventAccumulator(os.path.join(run, sub), size_guidance={event_accumulator.SCALARS: 0})
        acc.Reload()
        out[sub] = {tag: [[e.step, e.value] for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
