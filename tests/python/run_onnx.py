"""Runs an exported liftrl policy with onnxruntime and prints what it computed as JSON.

    python run_onnx.py policy.onnx obs.f32

`obs.f32` holds little-endian float32 observations, 36 per row. The model is first checked
with `onnx.checker` (full check: types and shapes inferred through every node), then run on
CPU on the whole batch and again in pieces of 1 and 7 rows (the batch dimension is symbolic).
Output: {"inputs": [[name, shape]], "outputs": [[name, shape]], "metadata": {...},
"actions": [...], "value": [...], "pieces_max_diff": float}. tests/export.rs compares it with
the Rust model.
"""
import json
import sys

import numpy as np
import onnx
import onnxruntime as ort


def main():
    path, obs_path = sys.argv[1], sys.argv[2]
    onnx.checker.check_model(onnx.load(path), full_check=True)
    obs = np.fromfile(obs_path, dtype="<f4").reshape(-1, 36)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
    actions, value = sess.run(["actions", "value"], {"obs": obs})
    worst = 0.0
    for rows in (1, 7):
        parts = [sess.run(["actions", "value"], {"obs": obs[i:i + rows]}) for i in range(0, len(obs), rows)]
        a = np.concatenate([p[0] for p in parts])
        v = np.concatenate([p[1] for p in parts])
        worst = max(worst, float(np.abs(a - actions).max()), float(np.abs(v - value).max()))
    meta = sess.get_modelmeta()
    print(json.dumps({
        "inputs": [[i.name, i.shape] for i in sess.get_inputs()],
        "outputs": [[o.name, o.shape] for o in sess.get_outputs()],
        "metadata": dict(meta.custom_metadata_map),
        "actions": actions.astype(float).ravel().tolist(),
        "actions_shape": list(actions.shape),
        "value": value.astype(float).ravel().tolist(),
        "pieces_max_diff": worst,
    }))


if __name__ == "__main__":
    main()
