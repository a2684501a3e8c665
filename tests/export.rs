//! `liftrl export`, run as the real binary: the ONNX file, run by an independent runtime
//! (onnxruntime from PyPI, in a virtual environment this test makes under `target/tmp`, after
//! `onnx.checker`'s full check), gives the Rust model's greedy chunks and values to 1e-5 on
//! random observations and on observations recorded from the simulator, at any batch size;
//! exporting is deterministic; bad input fails with a clear error and writes nothing.

mod util;

use std::path::Path;
use std::process::{Command, Output};

use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use serde_json::Value;
use shared::env_config::EnvConfig;
use shared::layout::{ACT_DIM, OBS_DIM};
use shared::nn::{checkpoint, ActMode, ActorCritic, InferWorkspace, ModelConfig};
use simworker::batch::BatchEnv;
use simworker::expert::Expert;

/// Agreement asked of the exported graph: |onnxruntime − Rust| ≤ TOL · max(1, max |Rust|), on
/// the actions and on the values (an absolute 1e-5 for outputs of order 1; V is in reward
/// units and can be tens). The actions' bound grows with the chunk beyond 4 steps
/// ([`action_tol`]): each greedy step feeds the previous mean back in, so float32 rounding
/// compounds (base k = 8 measured 1.8e-5 and 3.6e-5 on two fitted models; a real error, such
/// as a GELU constant off in its fourth digit, gives 1.9e-4).
const TOL: f64 = 1e-5;

/// The actions' tolerance factor for chunk length `k`: 1 up to k = 4, then k / 4.
fn action_tol(k: usize) -> f64 {
    TOL * (k as f64 / 4.0).max(1.0)
}

fn liftrl(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_liftrl")).args(args).current_dir(dir).output().expect("running liftrl")
}

/// Observations the simulator produced: 16 envs under the noisy expert, every 5th step of
/// 300 (reaching, grasping, lifting and resets).
fn recorded_observations() -> Vec<f32> {
    let cfg = EnvConfig::default();
    let n = 16;
    let mut envs = BatchEnv::new(&cfg, n, 11).unwrap();
    let mut expert = Expert::new(&cfg, envs.model(), n, 11, 0.3);
    let mut actions = vec![0.0; n * ACT_DIM];
    let mut obs = Vec::new();
    for t in 0..300 {
        if t % 5 == 0 {
            obs.extend_from_slice(&envs.buffers().obs);
        }
        expert.act(&envs.buffers().obs, &mut actions);
        envs.step(&actions);
    }
    obs
}

/// Observations far from the data: each feature N(0, 1.5²) around the recorded mean.
fn random_observations(like: &[f32], rows: usize, seed: u64) -> Vec<f32> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let noise = Normal::new(0.0f32, 1.5).unwrap();
    let mean: Vec<f32> = (0..OBS_DIM).map(|i| like.iter().skip(i).step_by(OBS_DIM).sum::<f32>() / (like.len() / OBS_DIM) as f32).collect();
    (0..rows * OBS_DIM).map(|j| mean[j % OBS_DIM] + noise.sample(&mut rng)).collect()
}

/// What onnxruntime computed (tests/python/run_onnx.py).
fn run_onnx(onnx: &Path, obs: &[f32]) -> Value {
    let obs_path = onnx.with_extension("obs.f32");
    std::fs::write(&obs_path, obs.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
    let python = util::python_venv("onnx-venv", &["onnxruntime==1.32.0", "onnx==1.23.2", "numpy==2.4.6"]);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/run_onnx.py");
    let out = Command::new(python).arg(script).arg(onnx).arg(&obs_path).output().unwrap();
    assert!(out.status.success(), "run_onnx.py on {}: {}", onnx.display(), String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

fn largest(v: &[f32]) -> f64 {
    v.iter().fold(0.0f64, |m, x| m.max(x.abs() as f64))
}

fn max_diff(a: &[f64], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, &y)| (x - y as f64).abs()).fold(0.0, f64::max)
}

/// Exports `m` with the CLI and checks onnxruntime against `act` without sampling on each set
/// of observations.
fn check_against_rust(dir: &Path, name: &str, m: &ActorCritic, sets: &[(&str, &[f32])]) {
    let ck = dir.join(format!("{name}.safetensors"));
    checkpoint::save(&ck, m, None).unwrap();
    let onnx = format!("{name}.onnx");
    let out = liftrl(dir, &["export", "--checkpoint", ck.to_str().unwrap(), "--out", &onnx, "--json"]);
    assert!(out.status.success(), "export {name}: {}", String::from_utf8_lossy(&out.stderr));
    let summary: Value = serde_json::from_slice(&out.stdout).unwrap();
    let k = m.config().chunk_len;
    assert_eq!(summary["chunk_len"], k);

    for &(what, obs) in sets {
        let n = obs.len() / OBS_DIM;
        let mut ws = InferWorkspace::new(m, n);
        let (mut actions, mut logp, mut value) = (vec![0.0; n * k * ACT_DIM], vec![0.0; n], vec![0.0; n]);
        m.act(&mut ws, obs, ActMode::Mean, &mut actions, &mut logp, &mut value).unwrap();
        let ort = run_onnx(&dir.join(&onnx), obs);
        assert_eq!(ort["actions_shape"], serde_json::json!([n, k, ACT_DIM]), "{name}");
        let (da, dv) = (max_diff(&floats(&ort["actions"]), &actions), max_diff(&floats(&ort["value"]), &value));
        let (sa, sv) = (largest(&actions), largest(&value));
        eprintln!("{name} {what}: {n} rows, max |Δaction| {da:.2e} (max |action| {sa:.2}), max |ΔV| {dv:.2e} (max |V| {sv:.2})");
        assert!(
            da <= action_tol(k) * sa.max(1.0) && dv <= TOL * sv.max(1.0),
            "{name} on {what} observations: onnxruntime differs by {da:e} (actions, largest {sa}), {dv:e} (V, largest {sv})"
        );
        assert!(ort["pieces_max_diff"].as_f64().unwrap() <= 1e-6, "{name}: batches of 1 and 7 rows differ from one of {n}");
        // The file says what it is.
        assert_eq!(ort["inputs"], serde_json::json!([["obs", ["batch", OBS_DIM]]]));
        assert_eq!(ort["outputs"], serde_json::json!([["actions", ["batch", k, ACT_DIM]], ["value", ["batch"]]]));
        assert_eq!(ort["metadata"]["liftrl.fingerprint"], format!("{:#018x}", m.fingerprint()));
    }
}

#[test]
fn onnxruntime_gives_the_rust_models_greedy_chunks_and_values() {
    let dir = tempfile::tempdir().unwrap();
    let recorded = recorded_observations();
    let random = random_observations(&recorded, 64, 5);
    let sets: [(&str, &[f32]); 2] = [("recorded", &recorded), ("random", &random)];
    let configs = [
        ("small-k4", ModelConfig::preset("small", 4).unwrap()),
        ("small-k1", ModelConfig::preset("small", 1).unwrap()),
        ("base-k8", ModelConfig::preset("base", 8).unwrap()),
    ];
    for (i, (name, cfg)) in configs.into_iter().enumerate() {
        let m = util::nontrivial_model(cfg, &recorded, i as u64);
        let scale = {
            let n = recorded.len() / OBS_DIM;
            let k = m.config().chunk_len;
            let (mut a, mut l, mut v) = (vec![0.0; n * k * ACT_DIM], vec![0.0; n], vec![0.0; n]);
            m.act(&mut InferWorkspace::new(&m, n), &recorded, ActMode::Mean, &mut a, &mut l, &mut v).unwrap();
            largest(&a)
        };
        assert!(scale > 0.5, "{name}: the test model's actions should be of order 1, not {scale}");
        check_against_rust(dir.path(), name, &m, &sets);
    }
    // Trained checkpoints, when given (comma-separated paths): LIFTRL_EXPORT_CHECKPOINTS.
    for (i, path) in std::env::var("LIFTRL_EXPORT_CHECKPOINTS").unwrap_or_default().split(',').filter(|p| !p.is_empty()).enumerate() {
        let m = checkpoint::load_model(Path::new(path), None).unwrap();
        check_against_rust(dir.path(), &format!("given-{i}"), &m, &sets);
    }
}

#[test]
fn export_is_byte_for_byte_deterministic_and_carries_the_provenance() {
    let dir = tempfile::tempdir().unwrap();
    let m = ActorCritic::new(ModelConfig::preset("small", 4).unwrap(), 1).unwrap();
    let train = checkpoint::TrainState { provenance: Some(r#"{"git_commit":"abc123"}"#.into()), ..Default::default() };
    checkpoint::save(&dir.path().join("m.safetensors"), &m, Some(&train)).unwrap();
    for out in ["a.onnx", "b.onnx"] {
        let o = liftrl(dir.path(), &["export", "--checkpoint", "m.safetensors", "--out", out]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert!(String::from_utf8_lossy(&o.stdout).contains(&format!("wrote {out}")));
    }
    let (a, b) = (std::fs::read(dir.path().join("a.onnx")).unwrap(), std::fs::read(dir.path().join("b.onnx")).unwrap());
    assert_eq!(a, b, "two exports of one checkpoint differ");
    let text = String::from_utf8_lossy(&a);
    assert!(text.contains("liftrl.provenance") && text.contains("abc123"), "the checkpoint's provenance is in the metadata");
}

#[test]
fn bad_input_is_a_clear_error_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("junk.safetensors"), b"not a checkpoint").unwrap();
    let cases: [(&[&str], &str); 3] = [
        (&["export", "--checkpoint", "missing.safetensors"], "missing.safetensors"),
        (&["export", "--checkpoint", "junk.safetensors", "--out", "p.onnx"], "junk.safetensors"),
        (&["export", "--checkpoint", "junk.safetensors", "--out", "nowhere/p.onnx"], "the folder `nowhere` does not exist"),
    ];
    for (args, says) in cases {
        let out = liftrl(dir.path(), args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} should fail");
        assert!(stderr.contains("error") && stderr.contains(says), "{args:?}: the error should name `{says}`:\n{stderr}");
    }
    let mut files: Vec<String> =
        std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    files.sort();
    assert_eq!(files, ["junk.safetensors"], "nothing is written on an error");
}
