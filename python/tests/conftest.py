"""Fixtures of the liftrl Python tests.

Run by `tests/python_package.rs` (part of `cargo test --release --workspace`), which installs
the package into a venv and sets LIFTRL_BIN (the CLI) and LIFTRL_TEST_CHECKPOINT (a model with
outputs of order 1). By hand: `pip install ./python pytest mcap lz4 safetensors` and
`pytest python/tests` after `cargo build --release`; a checkpoint is then trained for two
iterations.
"""
import importlib.util
import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def liftrl_bin() -> str:
    path = os.environ.get("LIFTRL_BIN") or str(REPO / "target" / "release" / "liftrl")
    if not Path(path).exists():
        pytest.skip(f"no liftrl binary at {path} (cargo build --release, or set LIFTRL_BIN)")
    return path


@pytest.fixture(scope="session")
def checkpoint(liftrl_bin, tmp_path_factory) -> str:
    given = os.environ.get("LIFTRL_TEST_CHECKPOINT")
    if given:
        return given
    runs = tmp_path_factory.mktemp("runs")
    subprocess.run([liftrl_bin, "train", "--runs-dir", str(runs), "--name", "t", "--iterations", "2", "--workers", "1", "--envs", "4", "--quiet"], check=True, timeout=300)
    return str(runs / "t" / "checkpoints" / "final.safetensors")


@pytest.fixture(scope="session")
def reference():
    """shared/src/nn/reference_numpy.py, the independent f64 model."""
    spec = importlib.util.spec_from_file_location("reference_numpy", REPO / "shared" / "src" / "nn" / "reference_numpy.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
