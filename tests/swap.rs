//! Hot-swapping checkpoints into a running actor (`liftrl serve` + `liftrl swap`), watched
//! from the outside: this test subscribes to the run's own services and checks every action
//! batch against the model its version tag names.

mod util;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use shared::config::RunConfig;
use shared::ipc::payload::{ActionLayout, StepLayout};
use shared::ipc::{stream_subscriber, RunServices};
use shared::nn::{ActMode, ActorCritic, InferWorkspace};
use shared::rundir::RunDir;
use util::*;

const LONG: Duration = Duration::from_secs(240);

/// Trains one iteration and returns the final checkpoint (a valid, small policy).
fn checkpoint(dir: &Path, name: &str, extra: &[&str]) -> PathBuf {
    let mut a = small_train_args(dir, name, "1");
    a.extend(extra.iter().map(|s| s.to_string()));
    let out = run(&a.iter().map(|s| s.as_str()).collect::<Vec<_>>(), LONG);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    dir.join(name).join("checkpoints/final.safetensors")
}

/// One action batch as seen from outside: its tags, its observation and its actions.
struct Batch {
    version: u64,
    received_at_ns: u64,
    obs: Vec<f32>,
    actions: Vec<f32>,
}

/// Watches a serve run's worker 0: pairs every step sample with the action sample answering it.
struct Watcher {
    _svc: RunServices,
    steps: iceoryx2::port::subscriber::Subscriber<shared::ipc::Ipc, [f32], shared::ipc::payload::StepHeader>,
    actions: iceoryx2::port::subscriber::Subscriber<shared::ipc::Ipc, [f32], shared::ipc::payload::ActionHeader>,
    weights: iceoryx2::port::subscriber::Subscriber<shared::ipc::Ipc, [f32], shared::ipc::payload::WeightsHeader>,
    /// (version, published_at_ns) of every weights sample seen.
    published: Vec<(u64, u64)>,
    step_layout: StepLayout,
    action_layout: ActionLayout,
    pending_obs: std::collections::HashMap<u64, Vec<f32>>,
}

impl Watcher {
    fn new(run: &Path) -> Self {
        let rd = RunDir::new(run);
        let cfg = RunConfig::load(&rd.config()).unwrap();
        shared::ipc::init_logging();
        let svc = RunServices::new(rd.run_id(), cfg.transport_limits(), &format!("test-watcher-{}", std::process::id())).unwrap();
        let buf = cfg.transport_limits().stream_buffer();
        let steps = stream_subscriber(&svc.steps().unwrap(), buf).unwrap();
        let actions = stream_subscriber(&svc.actions(0).unwrap(), buf).unwrap();
        let weights = stream_subscriber(&svc.weights().unwrap(), 2).unwrap();
        let envs = cfg.pipeline.envs_per_worker;
        Self {
            _svc: svc,
            steps,
            actions,
            weights,
            published: Vec::new(),
            step_layout: StepLayout::new(envs),
            action_layout: ActionLayout::new(envs, cfg.model.chunk_len),
            pending_obs: Default::default(),
        }
    }

    /// Receives for `secs` seconds (polling fast: our queues are lossless, so a watcher that
    /// stops receiving would make the actor wait).
    fn collect(&mut self, secs: f64, out: &mut Vec<Batch>) {
        let t0 = Instant::now();
        self.collect_while(out, || t0.elapsed().as_secs_f64() < secs);
    }

    /// Runs `liftrl args…` while receiving; returns its status, stdout and stderr.
    fn collect_during(&mut self, args: &[&str], out: &mut Vec<Batch>) -> (bool, String, String) {
        let child = liftrl().args(args).stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::piped()).spawn().unwrap();
        let handle = std::thread::spawn(move || child.wait_with_output().unwrap());
        let t0 = Instant::now();
        self.collect_while(out, || !handle.is_finished() && t0.elapsed() < LONG);
        let o = handle.join().unwrap();
        (o.status.success(), String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
    }

    fn collect_while(&mut self, out: &mut Vec<Batch>, mut go_on: impl FnMut() -> bool) {
        while go_on() {
            let mut got = false;
            while let Some(s) = self.steps.receive().unwrap() {
                if s.user_header().worker == 0 {
                    self.pending_obs.insert(s.user_header().seq, self.step_layout.view(s.payload()).obs.to_vec());
                }
                got = true;
            }
            while let Some(a) = self.actions.receive().unwrap() {
                let h = *a.user_header();
                if let Some(obs) = self.pending_obs.remove(&h.seq) {
                    let actions = self.action_layout.view(a.payload()).actions.to_vec();
                    out.push(Batch { version: h.version, received_at_ns: h.received_at_ns, obs, actions });
                }
                got = true;
            }
            while let Some(s) = self.weights.receive().unwrap() {
                self.published.push((s.user_header().version, s.user_header().published_at_ns));
            }
            if !got {
                std::thread::sleep(Duration::from_micros(300));
            }
        }
    }
}

/// The mean actions `model` gives for `obs`.
fn mean_actions(model: &ActorCritic, obs: &[f32]) -> Vec<f32> {
    let b = obs.len() / shared::layout::OBS_DIM;
    let mut ws = InferWorkspace::new(model, b);
    let k = model.config().chunk_len;
    let (mut a, mut lp, mut v) = (vec![0.0; b * k * 8], vec![0.0; b], vec![0.0; b]);
    model.act(&mut ws, obs, ActMode::Mean, &mut a, &mut lp, &mut v).unwrap();
    a
}

fn same(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-5 * (1.0 + y.abs()))
}

#[test]
fn swaps_take_effect_from_the_next_batch_and_misfits_are_refused_while_the_run_goes_on() {
    let dir = TempDir::new("swap");
    let a_path = checkpoint(dir.path(), "a", &["--seed", "1"]);
    let b_path = checkpoint(dir.path(), "b", &["--seed", "2"]);
    let misfit = checkpoint(dir.path(), "c", &["--set", "model.chunk_len=8"]);
    let model_a = shared::nn::checkpoint::load_model(&a_path, None).unwrap();
    let model_b = shared::nn::checkpoint::load_model(&b_path, None).unwrap();

    let runs = dir.path().join("serving");
    let mut serve = Proc::start(
        dir.path(),
        "serve",
        &[
            "serve",
            "--checkpoint",
            a_path.to_str().unwrap(),
            "--workers",
            "1",
            "--envs",
            "4",
            "--mean-action",
            "--runs-dir",
            runs.to_str().unwrap(),
            "--name",
            "s",
        ],
    );
    let run_dir = runs.join("s");
    wait_for(LONG, || processes(&run_dir).contains_key("worker-0").then_some(())).expect("serve starts");
    let mut w = Watcher::new(&run_dir);
    let mut batches = Vec::new();
    w.collect(1.0, &mut batches);
    assert!(!batches.is_empty(), "no batches observed: {}", serve.log());

    // 1. A swap that fits.
    let run_s = run_dir.to_str().unwrap();
    let (ok, stdout, stderr) = w.collect_during(&["swap", "--run", run_s, b_path.to_str().unwrap()], &mut batches);
    assert!(ok, "swap failed: {stderr}");
    assert!(stdout.contains("version 1"), "{stdout}");
    w.collect(1.0, &mut batches);

    let versions: Vec<u64> = batches.iter().map(|b| b.version).collect();
    assert!(versions.windows(2).all(|v| v[1] >= v[0]), "versions go back: {versions:?}");
    assert!(versions.contains(&0) && versions.contains(&1), "{versions:?}");
    for b in &batches {
        let model = if b.version == 0 { &model_a } else { &model_b };
        assert!(same(&b.actions, &mean_actions(model, &b.obs)), "a batch tagged v{} is not that policy's output", b.version);
    }
    // The new weights are in use within one batch of their publication: at most one batch
    // taken from the queue after it (the one in flight) still ran the old policy.
    let &(_, published_at) = w.published.iter().find(|p| p.0 == 1).expect("the swap's weights sample was seen");
    let late_old = batches.iter().filter(|b| b.version == 0 && b.received_at_ns > published_at).count();
    assert!(late_old <= 1, "{late_old} batches ran the old policy after the new weights were published");

    // 2. A checkpoint of another architecture: refused by `swap` itself, the run untouched.
    let (ok, _, err) = w.collect_during(&["swap", "--run", run_s, misfit.to_str().unwrap()], &mut batches);
    assert!(!ok);
    assert!(err.contains("chunk_len") && err.contains("refused"), "{err}");
    // 3. The same pushed past the local check: the actor refuses it and keeps running v1.
    let (ok, _, err) = w.collect_during(&["swap", "--run", run_s, misfit.to_str().unwrap(), "--no-check"], &mut batches);
    assert!(!ok);
    assert!(err.contains("the actor refused") && err.contains("version 1"), "{err}");
    let mut after = Vec::new();
    w.collect(1.0, &mut after);
    assert!(!after.is_empty(), "the run stopped after a refused swap");
    for b in &after {
        assert_eq!(b.version, 1);
        assert!(same(&b.actions, &mean_actions(&model_b, &b.obs)));
    }

    // 4. A restarted actor keeps the swapped-in policy.
    let actor = processes(&run_dir)["actor"].0;
    signal(actor, SIGKILL);
    let mut restarted = Vec::new();
    let t0 = Instant::now();
    w.collect_while(&mut restarted, || processes(&run_dir).get("actor").is_none_or(|a| a.1 == 0) && t0.elapsed() < LONG);
    assert_eq!(processes(&run_dir)["actor"].1, 1, "actor restarted");
    restarted.clear();
    w.collect(2.0, &mut restarted);
    assert!(!restarted.is_empty(), "no batches after the actor restart: {}", serve.log());
    for b in &restarted {
        assert!(same(&b.actions, &mean_actions(&model_b, &b.obs)), "the restarted actor does not run the swapped-in policy");
    }

    signal(serve.pid(), SIGINT);
    assert!(serve.wait(Duration::from_secs(60)).expect("serve stops").success(), "{}", serve.log());
}

/// A hundred bad checkpoints, each pushed with `liftrl swap` into one serving run: damaged files
/// (truncated, bytes flipped, the header length rewritten), which `swap` refuses before
/// sending anything, and well-formed checkpoints of other architectures pushed past that
/// check, which the actor refuses. Every one is refused (or, for the rare damage that leaves a
/// valid checkpoint of the run's model, accepted), and the actor answers all the while: it
/// never restarts, batches keep coming, and their policy is the one last accepted.
#[test]
fn a_hundred_bad_checkpoints_are_refused_and_the_actor_never_stops_answering() {
    use rand::{Rng, SeedableRng};
    let dir = TempDir::new("swap-bad");
    let good_path = checkpoint(dir.path(), "a", &["--seed", "1"]);
    let good = std::fs::read(&good_path).unwrap();
    let model = shared::nn::checkpoint::load_model(&good_path, None).unwrap();
    // Other architectures, one field each (the last only moves the σ bounds: the same number
    // of floats, another fingerprint).
    let mut misfits = Vec::new();
    for (i, edit) in [
        |c: &mut shared::nn::ModelConfig| c.chunk_len = 2,
        |c: &mut shared::nn::ModelConfig| c.chunk_len = 8,
        |c: &mut shared::nn::ModelConfig| c.d_ff *= 2,
        |c: &mut shared::nn::ModelConfig| c.enc_layers += 1,
        |c: &mut shared::nn::ModelConfig| c.head_hidden /= 2,
        |c: &mut shared::nn::ModelConfig| c.log_std_min -= 1.0,
    ]
    .into_iter()
    .enumerate()
    {
        let mut cfg = model.config().clone();
        edit(&mut cfg);
        let path = dir.path().join(format!("misfit{i}.safetensors"));
        shared::nn::checkpoint::save(&path, &ActorCritic::new(cfg, i as u64).unwrap(), None).unwrap();
        misfits.push(path);
    }

    let runs = dir.path().join("serving");
    let a = good_path.to_str().unwrap();
    let r = runs.to_str().unwrap();
    let mut serve = Proc::start(
        dir.path(),
        "serve",
        &["serve", "--checkpoint", a, "--workers", "1", "--envs", "4", "--mean-action", "--runs-dir", r, "--name", "s"],
    );
    let run_dir = runs.join("s");
    wait_for(LONG, || processes(&run_dir).contains_key("worker-0").then_some(())).expect("serve starts");
    let run_s = run_dir.to_str().unwrap().to_string();
    let mut w = Watcher::new(&run_dir);
    let mut batches = Vec::new();
    w.collect(0.5, &mut batches);

    let header_len = u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let (mut refused_here, mut refused_by_actor, mut accepted) = (0, 0, Vec::new());
    for i in 0..100 {
        let (path, no_check) = if i % 4 == 3 {
            (misfits[i / 4 % misfits.len()].clone(), true)
        } else {
            let mut bytes = good.clone();
            match i % 4 {
                0 => bytes.truncate(rng.random_range(0..good.len())),
                1 => {
                    // Flips in the header (names, shapes, offsets, metadata).
                    for _ in 0..rng.random_range(1..4) {
                        let at = rng.random_range(8..8 + header_len);
                        bytes[at] ^= rng.random_range(1..=255u8);
                    }
                }
                _ => bytes[..8].copy_from_slice(&rng.random::<u64>().to_le_bytes()),
            }
            let path = dir.path().join(format!("bad{i}.safetensors"));
            std::fs::write(&path, &bytes).unwrap();
            (path, false)
        };
        let p = path.to_str().unwrap();
        let mut args = vec!["swap", "--run", run_s.as_str(), p, "--timeout", "20"];
        if no_check {
            args.push("--no-check");
        }
        let (ok, _, err) = w.collect_during(&args, &mut batches);
        if ok {
            // Only damage that left a checkpoint of the run's own model may be taken.
            assert!(!no_check, "case {i}: the actor took a checkpoint of another architecture");
            shared::nn::checkpoint::load_model(&path, Some(model.config()))
                .unwrap_or_else(|e| panic!("case {i}: swap accepted a file that does not load: {e}"));
            accepted.push(i);
        } else if no_check {
            assert!(err.contains("the actor refused"), "case {i}: {err}");
            refused_by_actor += 1;
        } else {
            assert!(err.contains("refused") && err.contains("nothing was sent"), "case {i}: {err}");
            refused_here += 1;
        }
    }
    assert_eq!(refused_by_actor, 25);
    assert!(refused_here + accepted.len() == 75 && accepted.len() <= 5, "accepted {accepted:?}");

    // The actor answered throughout and still does, with the first (or last accepted) policy.
    let mut after = Vec::new();
    w.collect(1.0, &mut after);
    assert!(!after.is_empty(), "no batches after the bad swaps: {}", serve.log());
    assert_eq!(processes(&run_dir)["actor"].1, 0, "the actor restarted during the bad swaps");
    if accepted.is_empty() {
        assert!(after.iter().all(|b| b.version == 0 && same(&b.actions, &mean_actions(&model, &b.obs))));
    }
    eprintln!("100 bad checkpoints: {refused_here} refused by swap, {refused_by_actor} by the actor, {} accepted (valid)", accepted.len());

    signal(serve.pid(), SIGINT);
    assert!(serve.wait(Duration::from_secs(60)).expect("serve stops").success(), "{}", serve.log());
}
