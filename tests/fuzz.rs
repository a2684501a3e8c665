//! Bounded fuzzing of every reader of outside files: checkpoints (safetensors), demonstrations
//! (MCAP), run configs (TOML) and the robot (URDF).
//!
//! Each reader gets valid input damaged in the ways files get damaged (bit flips, truncation,
//! spliced garbage, rewritten length fields) and, where the format has structure worth aiming
//! at, structured damage (a safetensors header with out-of-range or overlapping offsets, wrong
//! dtypes, absurd shapes, a model config asking for gigabytes, NaN weights; TOML with every key
//! given values of every type; URDF numbers replaced by NaN, infinities, negatives, garbage).
//! Every case must end in `Ok` or a clear error — never a panic — and no single allocation
//! may be larger than a small multiple of the input (an allocation sized by an untrusted
//! length fails this). A case that loads must give a usable object.
//!
//! The runs are seeded, so CI runs the same cases every time: `LIFTRL_FUZZ_CASES` (default
//! 200 per target) and `LIFTRL_FUZZ_SEED` change that for a longer local run.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::Path;

use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestCaseError, TestRng, TestRunner};

/// The global allocator, recording the largest single allocation of threads that asked for it.
struct Tracking;

thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
    static LARGEST: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: every call is forwarded to `System`; the thread-locals are const-initialised `Cell`s
// (no allocation, no destructor), read with `try_with` so a thread's teardown cannot fail.
unsafe impl GlobalAlloc for Tracking {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

fn note(size: usize) {
    if ARMED.try_with(Cell::get).unwrap_or(false) {
        let _ = LARGEST.try_with(|l| l.set(l.get().max(size)));
    }
}

#[global_allocator]
static ALLOC: Tracking = Tracking;

/// Runs `f`, returning its result and the largest single allocation it made on this thread.
fn largest_allocation<T>(f: impl FnOnce() -> T) -> (T, usize) {
    LARGEST.with(|l| l.set(0));
    ARMED.with(|a| a.set(true));
    let out = f();
    ARMED.with(|a| a.set(false));
    (out, LARGEST.with(Cell::get))
}

/// The allocation bound for an input of `len` bytes: a few copies of it, plus a fixed amount
/// for what every reader allocates whatever its input (parsers' tables, an env's world).
fn allocation_bound(len: usize) -> usize {
    4 * len + (16 << 20)
}

fn cases() -> u32 {
    std::env::var("LIFTRL_FUZZ_CASES").ok().and_then(|s| s.parse().ok()).unwrap_or(200)
}

/// Runs `check` on `cases()` inputs drawn from `strategy`, seeded by `target`'s name (and
/// `LIFTRL_FUZZ_SEED`), and fails with the smallest failing input proptest finds.
fn fuzz<S: Strategy>(target: &str, strategy: S, check: impl Fn(S::Value) -> Result<(), TestCaseError>)
where
    S::Value: std::fmt::Debug,
{
    let extra = std::env::var("LIFTRL_FUZZ_SEED").unwrap_or_default();
    let mut seed = [0u8; 32];
    for (i, b) in format!("{target}/{extra}").bytes().enumerate() {
        seed[i % 32] = seed[i % 32].wrapping_mul(31).wrapping_add(b);
    }
    let config = Config { cases: cases(), failure_persistence: None, max_shrink_iters: 2000, ..Config::default() };
    let mut runner = TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &seed));
    if let Err(e) = runner.run(&strategy, check) {
        panic!("fuzz target {target}: {e}");
    }
    eprintln!("fuzz target {target}: {} cases, no panic, allocations bounded", cases());
}

/// Byte-level damage.
#[derive(Clone, Debug)]
enum Damage {
    /// XOR one byte (at a position taken modulo the length).
    Flip(usize, u8),
    /// Cut the file to this fraction of its length (parts per 1000).
    Truncate(u16),
    /// Overwrite 8 bytes with a little-endian u64 (a length field, an offset).
    U64(usize, u64),
    /// Insert bytes.
    Splice(usize, Vec<u8>),
}

fn damage() -> impl Strategy<Value = Damage> {
    let huge = prop_oneof![Just(u64::MAX), Just(i64::MAX as u64), Just(1u64 << 40), Just(0u64), any::<u64>(), 0u64..4096];
    prop_oneof![
        4 => (any::<usize>(), 1u8..=255).prop_map(|(at, x)| Damage::Flip(at, x)),
        1 => (0u16..1000).prop_map(Damage::Truncate),
        2 => (any::<usize>(), huge).prop_map(|(at, v)| Damage::U64(at, v)),
        1 => (any::<usize>(), proptest::collection::vec(any::<u8>(), 1..64)).prop_map(|(at, b)| Damage::Splice(at, b)),
    ]
}

fn apply(base: &[u8], damage: &[Damage]) -> Vec<u8> {
    let mut b = base.to_vec();
    for d in damage {
        if b.is_empty() {
            break;
        }
        match d {
            Damage::Flip(at, x) => {
                let i = at % b.len();
                b[i] ^= x;
            }
            Damage::Truncate(per_mille) => b.truncate(b.len() * *per_mille as usize / 1000),
            Damage::U64(at, v) => {
                // Length fields sit at the start of a record more often than anywhere else:
                // half the time aim at the first 64 bytes (the safetensors header length, the
                // MCAP magic and header record).
                let i = if at % 2 == 0 { at % b.len().min(64) } else { at % b.len() };
                let end = (i + 8).min(b.len());
                b[i..end].copy_from_slice(&v.to_le_bytes()[..end - i]);
            }
            Damage::Splice(at, bytes) => {
                let i = at % (b.len() + 1);
                b.splice(i..i, bytes.iter().copied());
            }
        }
    }
    b
}

fn byte_damage() -> impl Strategy<Value = Vec<Damage>> {
    proptest::collection::vec(damage(), 1..6)
}

fn bounded(what: &str, input_len: usize, largest: usize) -> Result<(), TestCaseError> {
    let bound = allocation_bound(input_len);
    prop_assert!(largest <= bound, "{what}: one allocation of {largest} bytes for a {input_len}-byte input (bound {bound})");
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Checkpoints

fn checkpoint_bytes() -> Vec<u8> {
    let cfg = shared::nn::ModelConfig::preset("small", 4).unwrap();
    let model = shared::nn::ActorCritic::new(cfg, 7).unwrap();
    shared::nn::checkpoint::encode(&model, None).unwrap()
}

/// Structured damage to a safetensors file: its JSON header rewritten.
#[derive(Clone, Debug)]
enum HeaderEdit {
    /// A tensor's `data_offsets` set to `[a, b]`.
    Offsets(usize, u64, u64),
    /// Two tensors made to overlap: the second gets the first's offsets.
    Overlap(usize, usize),
    /// A tensor's dtype replaced.
    Dtype(usize, &'static str),
    /// A tensor's shape replaced.
    Shape(usize, Vec<u64>),
    /// A model-config field set to a number.
    ConfigField(&'static str, u64),
    /// A metadata value replaced by a string.
    Metadata(&'static str, String),
    /// One weight set to NaN or an infinity (file otherwise intact).
    NonFinite(usize, u8),
}

fn header_edit() -> impl Strategy<Value = HeaderEdit> {
    let dtype = prop_oneof![Just("F16"), Just("BF16"), Just("F64"), Just("I64"), Just("U8"), Just("BOOL"), Just("F32"), Just("NOPE")];
    let field = prop_oneof![
        Just("d_model"),
        Just("n_heads"),
        Just("d_ff"),
        Just("enc_layers"),
        Just("dec_layers"),
        Just("chunk_len"),
        Just("head_hidden"),
        Just("obs_dim"),
        Just("act_dim")
    ];
    let number = prop_oneof![Just(0u64), Just(1u64 << 16), Just(1u64 << 31), Just(u64::MAX >> 1), 0u64..100_000];
    let key = prop_oneof![Just("liftrl.format_version"), Just("liftrl.kind"), Just("liftrl.model_config"), Just("liftrl.obs_norm")];
    let text =
        prop_oneof![Just(String::new()), Just("{}".to_string()), Just("{\"count\": -1, \"frozen\": false}".to_string()), "[ -~]{0,40}"];
    prop_oneof![
        (any::<usize>(), any::<u64>(), any::<u64>()).prop_map(|(t, a, b)| HeaderEdit::Offsets(t, a % (1 << 24), b % (1 << 24))),
        (any::<usize>(), any::<usize>()).prop_map(|(a, b)| HeaderEdit::Overlap(a, b)),
        (any::<usize>(), dtype).prop_map(|(t, d)| HeaderEdit::Dtype(t, d)),
        (any::<usize>(), proptest::collection::vec(prop_oneof![0u64..300, Just(1u64 << 40), Just(u64::MAX)], 0..4))
            .prop_map(|(t, s)| HeaderEdit::Shape(t, s)),
        (field, number).prop_map(|(f, n)| HeaderEdit::ConfigField(f, n)),
        (key, text).prop_map(|(k, t)| HeaderEdit::Metadata(k, t)),
        (any::<usize>(), 0u8..3).prop_map(|(i, w)| HeaderEdit::NonFinite(i, w)),
    ]
}

/// Splits a safetensors file into its header JSON and its data.
fn split_safetensors(bytes: &[u8]) -> (serde_json::Map<String, serde_json::Value>, &[u8]) {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    (header, &bytes[8 + n..])
}

fn join_safetensors(header: &serde_json::Map<String, serde_json::Value>, data: &[u8]) -> Vec<u8> {
    let json = serde_json::to_vec(header).unwrap();
    let mut out = (json.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&json);
    out.extend_from_slice(data);
    out
}

fn edit_header(base: &[u8], edit: &HeaderEdit) -> Vec<u8> {
    let (mut h, data) = split_safetensors(base);
    let mut data = data.to_vec();
    let names: Vec<String> = h.keys().filter(|k| *k != "__metadata__").cloned().collect();
    let tensor = |i: usize| names[i % names.len()].clone();
    match edit {
        HeaderEdit::Offsets(t, a, b) => h[&tensor(*t)]["data_offsets"] = serde_json::json!([a, b]),
        HeaderEdit::Overlap(a, b) => {
            let offsets = h[&tensor(*a)]["data_offsets"].clone();
            h[&tensor(*b)]["data_offsets"] = offsets;
        }
        HeaderEdit::Dtype(t, d) => h[&tensor(*t)]["dtype"] = serde_json::json!(d),
        HeaderEdit::Shape(t, s) => h[&tensor(*t)]["shape"] = serde_json::json!(s),
        HeaderEdit::ConfigField(f, n) => {
            let meta = &mut h["__metadata__"]["liftrl.model_config"];
            // (An earlier edit may have replaced the config with text that is not JSON.)
            if let Some(mut cfg) = meta.as_str().and_then(|s| serde_json::from_str::<serde_json::Value>(s).ok()).filter(|c| c.is_object()) {
                cfg[*f] = serde_json::json!(n);
                *meta = serde_json::json!(cfg.to_string());
            }
        }
        HeaderEdit::Metadata(k, text) => h["__metadata__"][*k] = serde_json::json!(text),
        HeaderEdit::NonFinite(i, which) => {
            let at = (i % (data.len() / 4)) * 4;
            let v = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY][*which as usize];
            data[at..at + 4].copy_from_slice(&v.to_le_bytes());
        }
    }
    join_safetensors(&h, &data)
}

fn check_checkpoint(what: &str, bytes: &[u8]) -> Result<Option<shared::nn::Checkpoint>, TestCaseError> {
    let (out, largest) = largest_allocation(|| shared::nn::checkpoint::decode(bytes, None));
    bounded(what, bytes.len(), largest)?;
    match out {
        Ok(ck) => {
            prop_assert!(ck.model.params().iter().all(|p| p.is_finite()), "{what}: loaded with non-finite weights");
            Ok(Some(ck))
        }
        Err(e) => {
            prop_assert!(!e.to_string().is_empty());
            Ok(None)
        }
    }
}

#[test]
fn checkpoints_with_damaged_bytes_are_refused_or_load_cleanly() {
    let base = checkpoint_bytes();
    assert!(check_checkpoint("the undamaged file", &base).unwrap().is_some());
    fuzz("checkpoint bytes", byte_damage(), |d| check_checkpoint(&format!("{d:?}"), &apply(&base, &d)).map(drop));
}

#[test]
fn checkpoints_with_damaged_headers_are_refused_or_load_cleanly() {
    let base = checkpoint_bytes();
    fuzz("checkpoint header", proptest::collection::vec(header_edit(), 1..4), |edits| {
        let mut bytes = base.clone();
        for e in &edits {
            bytes = edit_header(&bytes, e);
        }
        let loaded = check_checkpoint(&format!("{edits:?}"), &bytes)?;
        // A non-finite weight is always refused, naming the tensor.
        if edits.iter().any(|e| matches!(e, HeaderEdit::NonFinite(..))) && edits.len() == 1 {
            prop_assert!(loaded.is_none(), "a NaN/∞ weight was accepted");
        }
        Ok(())
    });
}

// ---------------------------------------------------------------------------------------------
// Demonstrations

fn demos_bytes() -> Vec<u8> {
    use shared::dataset::{DemoMeta, DemoRef, DemoWriter, Ending};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("demos.mcap");
    let mut w = DemoWriter::create(&path, DemoMeta::new(40, Default::default())).unwrap();
    for d in 0..3u32 {
        let n = 5 + d as usize;
        let obs: Vec<f32> = (0..n * 36).map(|i| (i as f32 * 0.01).sin()).collect();
        let act: Vec<f32> = (0..n * 8).map(|i| (i as f32 * 0.1).cos() * 0.5).collect();
        let rew: Vec<f32> = (0..n).map(|i| i as f32 * 0.1).collect();
        let ending = if d == 1 { Ending::Terminated } else { Ending::Cut };
        w.write_demo(&DemoRef {
            obs: &obs,
            actions: &act,
            rewards: &rew,
            next_obs: &[0.25; 36],
            source_episode: d as u64,
            start_step: 0,
            ending,
            success: d == 0,
            lifted: d < 2,
        })
        .unwrap();
    }
    w.finish().unwrap();
    std::fs::read(&path).unwrap()
}

#[test]
fn demonstrations_with_damaged_bytes_are_refused_or_read_cleanly() {
    let base = demos_bytes();
    assert!(shared::dataset::Demos::decode(&base).is_ok());
    fuzz("demonstrations", byte_damage(), |d| {
        let bytes = apply(&base, &d);
        let (out, largest) = largest_allocation(|| shared::dataset::Demos::decode(&bytes));
        bounded(&format!("{d:?}"), bytes.len(), largest)?;
        if let Ok(demos) = out {
            // What reads must be usable: every step's floats are there and the chunk cutter runs.
            prop_assert!(demos.num_demos() > 0 && demos.num_steps() >= demos.num_demos());
            let samples = shared::dataset::ChunkSamples::new(&demos, 2, 0.99, false);
            prop_assert!(samples.len() <= demos.num_steps());
        }
        Ok(())
    });
}

// ---------------------------------------------------------------------------------------------
// Run configs

/// Keys of every table (a sample; unknown keys are part of the test too).
const KEYS: &[&str] = &[
    "run.seed",
    "run.iterations",
    "run.checkpoint_every",
    "pipeline.workers",
    "pipeline.envs_per_worker",
    "pipeline.learner_threads",
    "pipeline.max_policy_lag",
    "pipeline.worker_timeout_s",
    "ppo.clip",
    "ppo.gamma",
    "ppo.epochs",
    "ppo.minibatches",
    "ppo.steps_per_env",
    "ppo.init_std_scale",
    "ppo.schedule",
    "model.d_model",
    "model.n_heads",
    "model.chunk_len",
    "model.enc_layers",
    "model.log_std_min",
    "env.decimation",
    "env.physics_dt",
    "env.episode_steps",
    "env.cube_size",
    "nosuch.key",
    "ppo.nosuch",
];

fn toml_value() -> impl Strategy<Value = String> {
    prop_oneof![
        any::<i64>().prop_map(|v| v.to_string()),
        prop_oneof![Just(0i64), Just(-1), Just(1), Just(3), Just(1 << 40)].prop_map(|v| v.to_string()),
        any::<f64>().prop_map(|v| format!("{v:?}")),
        prop_oneof![Just("nan"), Just("inf"), Just("-inf"), Just("1e308"), Just("-0.0")].prop_map(String::from),
        any::<bool>().prop_map(|v| v.to_string()),
        "[a-z ]{0,12}".prop_map(|s| format!("{s:?}")),
        Just("[1, 2, 3]".to_string()),
        Just("{ a = 1 }".to_string()),
    ]
}

fn toml_doc() -> impl Strategy<Value = String> {
    let line = (proptest::sample::select(KEYS), toml_value()).prop_map(|(k, v)| {
        let (table, key) = k.split_once('.').unwrap();
        (table.to_string(), format!("{key} = {v}"))
    });
    let structured = proptest::collection::vec(line, 0..6).prop_map(|lines| {
        let mut doc = String::new();
        for (table, kv) in lines {
            doc.push_str(&format!("[{table}]\n{kv}\n"));
        }
        doc
    });
    // Duplicate tables and keys, and raw garbage, are part of it.
    prop_oneof![4 => structured, 1 => "[\\[\\]a-z=. \"\n0-9]{0,80}"]
}

#[test]
fn run_configs_are_refused_with_the_key_or_load_valid() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.toml");
    fuzz("config toml", toml_doc(), |doc| {
        std::fs::write(&path, &doc).unwrap();
        let (out, largest) = largest_allocation(|| shared::config::RunConfig::resolve("default", Some(&path), &[]));
        bounded(&doc, doc.len(), largest)?;
        match out {
            Ok(cfg) => prop_assert!(cfg.validate().is_ok(), "loaded an invalid config from {doc:?}"),
            Err(e) => {
                let msg = e.to_string();
                // It names the file, or a key (`table.key`) it refuses.
                let names_key = ["run.", "pipeline.", "ppo.", "model.", "env."]
                    .iter()
                    .any(|t| msg.match_indices(t).any(|(i, _)| msg[i + t.len()..].starts_with(|c: char| c.is_ascii_lowercase())));
                prop_assert!(msg.contains("run.toml") || names_key, "{doc:?} → {msg}");
            }
        }
        Ok(())
    });
}

// ---------------------------------------------------------------------------------------------
// The robot

/// Structured damage to the URDF: one numeric attribute value replaced.
fn urdf_number() -> impl Strategy<Value = &'static str> {
    prop_oneof![
        Just("nan"),
        Just("inf"),
        Just("-inf"),
        Just("-1"),
        Just("0"),
        Just("1e30"),
        Just("-1e30"),
        Just(""),
        Just("abc"),
        Just("1 2")
    ]
}

/// Replaces the `n`-th number-looking attribute value of `text` (modulo their count).
fn replace_number(text: &str, n: usize, with: &str) -> String {
    let spans: Vec<(usize, usize)> = text
        .match_indices('"')
        .collect::<Vec<_>>()
        .chunks_exact(2)
        .map(|p| (p[0].0 + 1, p[1].0))
        .filter(|&(a, b)| b > a && text[a..b].chars().all(|c| c.is_ascii_digit() || " .-+e".contains(c)))
        .collect();
    let (a, b) = spans[n % spans.len()];
    format!("{}{with}{}", &text[..a], &text[b..])
}

fn check_urdf(what: &str, text: &str) -> Result<(), TestCaseError> {
    let (out, largest) = largest_allocation(|| simworker::robot::RobotModel::from_urdf_str(text, "fuzz.urdf"));
    bounded(what, text.len(), largest)?;
    match out {
        Err(e) => prop_assert!(e.to_string().contains("fuzz.urdf"), "{what}: the error does not name the file: {e}"),
        Ok(model) => {
            // A robot that loads must simulate: one env, a few control steps, finite or reset.
            let cfg = shared::env_config::EnvConfig::default();
            if let Ok(mut env) = simworker::batch::BatchEnv::with_robot(&cfg, std::sync::Arc::new(model), 1, 0) {
                let actions = [0.3f32; 8];
                for _ in 0..5 {
                    env.step(&actions);
                }
                let mut obs = vec![0.0; 36];
                env.observe_into(&mut obs);
                prop_assert!(obs.iter().all(|x| x.is_finite()), "{what}: a loaded robot gives non-finite observations");
            }
        }
    }
    Ok(())
}

#[test]
fn robots_with_damaged_urdf_are_refused_naming_the_file_or_simulate() {
    let base = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/franka_panda.urdf")).unwrap();
    check_urdf("the undamaged file", &base).unwrap();
    let strategy = prop_oneof![
        2 => proptest::collection::vec((any::<usize>(), urdf_number()), 1..4).prop_map(|e| (e, Vec::new())),
        1 => byte_damage().prop_map(|d| (Vec::new(), d)),
    ];
    fuzz("urdf", strategy, |(numbers, bytes)| {
        let mut text = base.clone();
        for (n, with) in &numbers {
            text = replace_number(&text, *n, with);
        }
        let text = String::from_utf8_lossy(&apply(text.as_bytes(), &bytes)).into_owned();
        check_urdf(&format!("{numbers:?} {bytes:?}"), &text)
    });
}
