//! The `liftrl` Python package (`python/`), installed the way a user installs it
//! (`pip install ./python`, maturin building the extension from this workspace) into a virtual
//! environment under `target/tmp` with pinned gymnasium, numpy and pytest from PyPI, then its
//! pytest suite (`python/tests`): the gymnasium vector env (spaces, seeding, same-step
//! autoreset with final observations and episode statistics, clear errors for bad actions and
//! config, gymnasium's env checker, the GIL released while stepping) and `liftrl.Policy`
//! (against `shared/src/nn/reference_numpy.py` and against `liftrl record --mean-action`).
//! PyTorch is not installed: its one test is skipped here.

mod util;

use std::path::Path;
use std::process::Command;

use shared::env_config::EnvConfig;
use shared::layout::ACT_DIM;
use shared::nn::{checkpoint, ModelConfig};
use simworker::batch::BatchEnv;

#[test]
fn the_python_package_installs_with_pip_and_passes_its_pytest_suite() {
    let python = util::python_venv(
        "py-package-venv",
        &["maturin==1.15.0", "numpy==2.4.6", "gymnasium==1.3.0", "pytest==9.2.0", "mcap==1.6.0", "lz4==4.4.5", "safetensors==0.8.0"],
    );
    let bin = python.parent().unwrap();
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let path = format!("{}:{}", bin.display(), std::env::var("PATH").unwrap_or_default());
    // maturin runs cargo on this workspace: the crates built for the tests are reused.
    let install = Command::new(&python)
        .args(["-m", "pip", "install", "--quiet", "--disable-pip-version-check", "--no-build-isolation", "--no-deps", "--force-reinstall"])
        .arg(repo.join("python"))
        .env("PATH", &path)
        .output()
        .unwrap();
    assert!(install.status.success(), "pip install ./python failed:\n{}", String::from_utf8_lossy(&install.stderr));

    // A checkpoint whose actions are of order 1, its normaliser fitted to simulated states.
    let dir = tempfile::tempdir().unwrap();
    let cfg = EnvConfig::default();
    let mut envs = BatchEnv::new(&cfg, 8, 1).unwrap();
    let mut obs = Vec::new();
    for t in 0..50u32 {
        let actions: Vec<f32> = (0..8 * ACT_DIM).map(|i| ((i as f32 + t as f32) * 0.7).sin()).collect();
        envs.step(&actions);
        obs.extend_from_slice(&envs.buffers().obs);
    }
    let ck = dir.path().join("policy.safetensors");
    checkpoint::save(&ck, &util::nontrivial_model(ModelConfig::preset("small", 4).unwrap(), &obs, 3), None).unwrap();

    let out = Command::new(&python)
        .args(["-m", "pytest", "-q", "-p", "no:cacheprovider", "-W", "ignore::UserWarning"])
        .arg(repo.join("python/tests"))
        .current_dir(dir.path())
        .env("LIFTRL_BIN", env!("CARGO_BIN_EXE_liftrl"))
        .env("LIFTRL_TEST_CHECKPOINT", &ck)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stdout}");
    assert!(out.status.success(), "pytest failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    // Every test ran but the two that need PyTorch (not installed here): a suite that skipped
    // itself fails.
    let summary = stdout.lines().last().unwrap_or_default();
    let count = |word: &str| {
        summary.split(", ").find_map(|p| {
            p.split_whitespace().collect::<Vec<_>>().windows(2).find(|w| w[1].starts_with(word)).map(|w| w[0].parse::<u32>().unwrap())
        })
    };
    assert!(count("passed").unwrap_or(0) >= 21 && count("skipped").unwrap_or(0) <= 2, "{summary}");
}
