//! Offline → online through the real binary: `demos`, `pretrain`, `eval`, and a pretrained
//! checkpoint in `train --init`.

mod util;

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use shared::dataset::{Demos, Ending, END_TOPIC, STEP_TOPIC};
use shared::layout::{ACT_DIM, OBS_DIM};
use util::*;

/// Every float the file holds is the simulator's, bit for bit: the test replays the same
/// expert on the same envs (seed, env count, noise) and compares observations, actions,
/// rewards and next observations; the file is a standard MCAP with the documented channels.
#[test]
fn demos_round_trip_through_mcap_bit_exactly() {
    use shared::env_config::EnvConfig;
    use simworker::{batch::BatchEnv, expert::Expert};
    let dir = TempDir::new("demos-rt");
    let path = dir.path().join("d.mcap");
    // 3 envs finish their 250-step episodes together: env 0 gives 7 windows (6 × 40 + 10),
    // env 1 the first 2 of its 7.
    ok(&["demos", "--episodes", "9", "--horizon", "40", "--envs", "3", "--noise", "0.1", "--seed", "5", "--out", s(&path), "--quiet"]);
    let demos = Demos::read(&path).unwrap();
    assert_eq!(demos.num_demos(), 9);
    let lens: Vec<usize> = demos.demos.iter().map(|d| d.len).collect();
    assert_eq!(lens, [40, 40, 40, 40, 40, 40, 10, 40, 40]);
    assert_eq!(demos.demos[6].ending, Ending::Truncated);
    assert!(demos.demos.iter().take(6).all(|d| d.ending == Ending::Cut));
    assert_eq!((demos.meta.horizon, demos.meta.expert_noise, demos.meta.seed, demos.meta.source_episodes), (40, 0.1, 5, 2));

    // Replay.
    let cfg = EnvConfig::default();
    let mut envs = BatchEnv::new(&cfg, 3, 5).unwrap();
    // Recorded with the curriculum's initial penalty weights (`--penalties initial`), what PPO
    // fine-tunes with: the replay's counter stays at 0.
    assert!(!demos.meta.curriculum_switched);
    let mut expert = Expert::new(&cfg, envs.model(), 3, 5, 0.1);
    let mut act = vec![0.0; 3 * ACT_DIM];
    let (mut obs, mut acts, mut rews) = (vec![Vec::new(); 3], vec![Vec::new(); 3], vec![Vec::new(); 3]);
    let mut after = Vec::new();
    for _ in 0..250 {
        let o = envs.buffers().obs.clone();
        expert.act(&o, &mut act);
        envs.step(&act);
        for i in 0..3 {
            obs[i].extend_from_slice(&o[i * OBS_DIM..(i + 1) * OBS_DIM]);
            acts[i].extend_from_slice(&act[i * ACT_DIM..(i + 1) * ACT_DIM]);
            rews[i].push(envs.buffers().reward[i]);
        }
    }
    assert!((0..3).all(|i| envs.buffers().truncated[i] == 1), "the replay must end with the time-outs");
    after.extend_from_slice(&envs.buffers().obs[..OBS_DIM]);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let n0 = 250;
    assert_eq!(bits(&demos.obs[..n0 * OBS_DIM]), bits(&obs[0]));
    assert_eq!(bits(&demos.actions[..n0 * ACT_DIM]), bits(&acts[0]));
    assert_eq!(bits(&demos.rewards[..n0]), bits(&rews[0]));
    assert_eq!(bits(&demos.obs[n0 * OBS_DIM..]), bits(&obs[1][..80 * OBS_DIM]));
    assert_eq!(bits(&demos.actions[n0 * ACT_DIM..]), bits(&acts[1][..80 * ACT_DIM]));
    assert_eq!(bits(&demos.rewards[n0..]), bits(&rews[1][..80]));
    // next_observation: the following step's observation for a cut, the env's after a time-out.
    assert_eq!(bits(&demos.next_obs[..OBS_DIM]), bits(&obs[0][40 * OBS_DIM..41 * OBS_DIM]));
    assert_eq!(bits(&demos.next_obs[6 * OBS_DIM..7 * OBS_DIM]), bits(&after));

    // A standard MCAP: the mcap crate's own reader sees the documented channels and counts.
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let topics: BTreeMap<String, (String, String, String)> = summary
        .channels
        .values()
        .map(|c| {
            let sc = c.schema.as_ref().unwrap();
            (c.topic.clone(), (c.message_encoding.clone(), sc.name.clone(), sc.encoding.clone()))
        })
        .collect();
    assert_eq!(topics[STEP_TOPIC], ("cdr".into(), "liftrl_msgs/msg/DemoStep".into(), "ros2msg".into()));
    assert_eq!(topics[END_TOPIC], ("cdr".into(), "liftrl_msgs/msg/DemoEnd".into(), "ros2msg".into()));
    assert_eq!(summary.stats.unwrap().message_count, 330 + 9);
    assert!(summary.chunk_indexes.iter().all(|c| c.compression == "lz4"));
}

/// A minimal MCAP with the demonstration topics but another schema or profile.
fn foreign_mcap(path: &Path, profile: &str, schema_text: &str) {
    let f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = mcap::WriteOptions::new().profile(profile).compression(None).create(f).unwrap();
    let sid = w.add_schema("liftrl_msgs/msg/DemoStep", "ros2msg", schema_text.as_bytes()).unwrap();
    let ch = w.add_channel(sid, STEP_TOPIC, "cdr", &BTreeMap::new()).unwrap();
    let sid2 = w.add_schema("liftrl_msgs/msg/DemoEnd", "ros2msg", shared::dataset::END_SCHEMA.as_bytes()).unwrap();
    w.add_channel(sid2, END_TOPIC, "cdr", &BTreeMap::new()).unwrap();
    let h = mcap::records::MessageHeader { channel_id: ch, sequence: 0, log_time: 0, publish_time: 0 };
    w.write_to_known_channel(&h, &[0u8; 16]).unwrap();
    w.finish().unwrap();
}

#[test]
fn truncated_corrupt_or_foreign_demonstrations_are_refused_naming_the_file() {
    let dir = TempDir::new("demos-bad");
    let good = dir.path().join("good.mcap");
    ok(&["demos", "--episodes", "8", "--envs", "2", "--out", s(&good), "--quiet"]);
    let bytes = std::fs::read(&good).unwrap();
    let pretrain =
        |p: &Path| fails(&["pretrain", "--algo", "bc", "--demos", s(p), "--steps", "1", "--out", s(&dir.path().join("x.safetensors"))]);

    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let e = pretrain(&cut);
    assert!(e.contains("cut.mcap") && e.contains("truncated"), "{e}");

    let flipped = dir.path().join("flipped.mcap");
    let mut b = bytes.clone();
    for pos in [b.len() / 3, b.len() / 3 + 1000] {
        b[pos] ^= 0xff;
    }
    std::fs::write(&flipped, &b).unwrap();
    let e = pretrain(&flipped);
    assert!(e.contains("flipped.mcap") && e.contains("corrupt"), "{e}");

    let schema = dir.path().join("schema.mcap");
    foreign_mcap(&schema, shared::dataset::PROFILE, "float32[36] observation\n");
    let e = pretrain(&schema);
    assert!(e.contains("schema.mcap") && e.contains("/demo/step") && e.contains("schema"), "{e}");

    let profile = dir.path().join("profile.mcap");
    foreign_mcap(&profile, "ros2", shared::dataset::STEP_SCHEMA);
    let e = pretrain(&profile);
    assert!(e.contains("profile.mcap") && e.contains("profile"), "{e}");

    let text = dir.path().join("text.mcap");
    std::fs::write(&text, "not an mcap file at all\n").unwrap();
    let e = pretrain(&text);
    assert!(e.contains("text.mcap") && e.contains("MCAP"), "{e}");
    assert!(!dir.path().join("x.safetensors").exists(), "a refused run wrote a checkpoint");
}

#[test]
fn bad_input_gives_clear_errors_and_a_nonzero_exit() {
    let dir = TempDir::new("offline-bad");
    let demos = dir.path().join("d.mcap");
    ok(&["demos", "--episodes", "8", "--envs", "2", "--out", s(&demos), "--quiet"]);
    let out = |n: &str| dir.path().join(n).display().to_string();

    let e = fails(&["pretrain", "--algo", "ppo", "--demos", s(&demos), "--out", &out("a.safetensors")]);
    assert!(e.contains("invalid value 'ppo'") && e.contains("bc") && e.contains("archer"), "{e}");

    let missing = dir.path().join("nope.mcap");
    let e = fails(&["pretrain", "--algo", "bc", "--demos", s(&missing), "--out", &out("a.safetensors")]);
    assert!(e.contains("nope.mcap") && e.contains("No such file"), "{e}");

    // A k = 4 checkpoint cannot start a k = 8 pretraining, nor be read as demonstrations.
    let ck = dir.path().join("k4.safetensors");
    ok(&["pretrain", "--algo", "bc", "--demos", s(&demos), "--steps", "0", "--out", s(&ck), "--quiet"]);
    let e = fails(&[
        "pretrain",
        "--algo",
        "archer",
        "--demos",
        s(&demos),
        "--init",
        s(&ck),
        "--set",
        "model.chunk_len=8",
        "--out",
        &out("b.safetensors"),
    ]);
    assert!(e.contains("k4.safetensors") && e.contains("chunk_len"), "{e}");
    let e = fails(&["pretrain", "--algo", "bc", "--demos", s(&ck), "--out", &out("b.safetensors")]);
    assert!(e.contains("k4.safetensors") && e.contains("MCAP"), "{e}");

    // Demonstrations are not a checkpoint.
    let e = fails(&["eval", "--checkpoint", s(&demos), "--envs", "2", "--episodes-per-env", "1"]);
    assert!(e.contains("d.mcap") && e.contains("safetensors"), "{e}");
    let runs = dir.path().join("runs");
    let e = fails(&["train", "--init", s(&demos), "--runs-dir", s(&runs), "--name", "x", "--iterations", "1"]);
    assert!(e.contains("d.mcap"), "{e}");
    let e = fails(&["eval", "--checkpoint", &out("missing.safetensors"), "--envs", "2"]);
    assert!(e.contains("missing.safetensors"), "{e}");

    // Out-of-range hyper-parameters name the flag's field.
    let e = fails(&[
        "pretrain",
        "--algo",
        "archer",
        "--demos",
        s(&demos),
        "--expectile",
        "1.5",
        "--steps",
        "1",
        "--out",
        &out("c.safetensors"),
    ]);
    assert!(e.contains("expectile") && e.contains("1.5"), "{e}");
    // Demonstrations shorter than a chunk.
    let short = dir.path().join("short.mcap");
    ok(&["demos", "--episodes", "4", "--horizon", "2", "--envs", "2", "--out", s(&short), "--quiet"]);
    let e = fails(&["pretrain", "--algo", "bc", "--demos", s(&short), "--out", &out("c.safetensors")]);
    assert!(e.contains("no chunk of 4 steps"), "{e}");
}

/// On a CI-sized run (a few hundred demonstrations, 400 gradient steps), BC's mean action
/// clearly beats the untrained model (whose mean action holds the arm near its start pose).
#[test]
fn bc_on_expert_demos_clearly_beats_the_untrained_policy() {
    let dir = TempDir::new("bc-beats");
    let demos = dir.path().join("d.mcap");
    ok(&["demos", "--episodes", "300", "--envs", "16", "--out", s(&demos), "--quiet"]);
    let (bc, untrained) = (dir.path().join("bc.safetensors"), dir.path().join("untrained.safetensors"));
    ok(&["pretrain", "--algo", "bc", "--demos", s(&demos), "--steps", "400", "--batch", "128", "--lr", "1e-3", "--out", s(&bc), "--quiet"]);
    ok(&["pretrain", "--algo", "bc", "--demos", s(&demos), "--steps", "0", "--out", s(&untrained), "--quiet"]);
    let eval = |ck: &Path| {
        json(&ok(&["eval", "--checkpoint", s(ck), "--envs", "24", "--episodes-per-env", "1", "--mean-action", "--json", "--quiet"]))
    };
    let (b, r) = (eval(&bc), eval(&untrained));
    for key in ["success_rate", "episodes", "threshold_m", "mean_return", "lift_rate", "ci95"] {
        assert!(b.get(key).is_some(), "eval --json lacks `{key}`: {b}");
    }
    assert_eq!(b["episodes"], 24);
    let (rb, rr) = (b["mean_return"].as_f64().unwrap(), r["mean_return"].as_f64().unwrap());
    let (lb, lr) = (b["lift_rate"].as_f64().unwrap(), r["lift_rate"].as_f64().unwrap());
    // 150 in raw reward units (the default `env.reward.scale` is 0.02).
    assert!(rb > rr + 150.0 * 0.02, "mean return: BC {rb:.1}, untrained {rr:.1}");
    assert!(lb >= lr + 0.1, "lift rate: BC {lb}, untrained {lr}");
}

/// An ArCHer checkpoint starts PPO (`train --init`, actor frozen), and its result evaluates.
#[test]
fn an_archer_checkpoint_starts_ppo_and_evaluates() {
    let dir = TempDir::new("archer-init");
    let demos = dir.path().join("d.mcap");
    ok(&["demos", "--episodes", "40", "--envs", "4", "--out", s(&demos), "--quiet"]);
    let ck = dir.path().join("archer.safetensors");
    let out = ok(&[
        "pretrain",
        "--algo",
        "archer",
        "--demos",
        s(&demos),
        "--steps",
        "20",
        "--batch",
        "32",
        "--eval-envs",
        "2",
        "--out",
        s(&ck),
        "--json",
        "--quiet",
    ]);
    let v = json(&out);
    assert_eq!(v["steps"], 20);
    assert!(v["last"]["loss/q"].as_f64().unwrap().is_finite(), "{v}");
    assert!(v["eval_mean"]["success_rate"].is_number(), "{v}");
    assert!(ck.with_extension("csv").exists());
    let mut a = small_train_args(dir.path(), "online", "2");
    a.extend(["--init".into(), ck.display().to_string(), "--freeze-actor-iters".into(), "1".into()]);
    a.extend(["--set".into(), "ppo.init_std_scale=0.5".into()]);
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    ok(&a);
    // The run's model is the pretrained one with σ halved: its log σ bounds moved by ln 0.5.
    let pre = shared::nn::checkpoint::load_model(&ck, None).unwrap();
    let run_cfg = shared::config::RunConfig::load_with_overrides(&dir.path().join("online/config.toml"), &[]).unwrap();
    assert_eq!(run_cfg.model, pre.config().with_std_scale(0.5));
    let fin = dir.path().join("online/checkpoints/final.safetensors");
    let e = json(&ok(&["eval", "--checkpoint", s(&fin), "--envs", "2", "--episodes-per-env", "1", "--json", "--quiet"]));
    assert_eq!(e["episodes"], 2);
    let e =
        json(&ok(&["eval", "--checkpoint", s(&fin), "--envs", "2", "--episodes-per-env", "1", "--std-scale", "0.5", "--json", "--quiet"]));
    assert_eq!((e["episodes"].as_u64(), e["std_scale"].as_f64()), (Some(2), Some(0.5)));
    let err = fails(&["eval", "--checkpoint", s(&fin), "--envs", "2", "--std-scale", "0", "--quiet"]);
    assert!(err.contains("--std-scale 0") && err.contains("log_std"), "{err}");
}

/// A pretraining stopped by SIGTERM before its steps are done saves what it has (a checkpoint
/// that loads) but exits 130, not 0: a script or `liftrl experiment` must not take the short
/// checkpoint for a finished one.
#[test]
fn a_pretraining_stopped_early_saves_its_checkpoint_and_exits_130() {
    let dir = TempDir::new("offline-sigterm");
    let demos = dir.path().join("d.mcap");
    ok(&["demos", "--episodes", "8", "--envs", "2", "--out", s(&demos), "--quiet"]);
    let ck = dir.path().join("short.safetensors");
    let csv = dir.path().join("short.csv");
    let mut p = Proc::start(
        dir.path(),
        "pretrain",
        &[
            "pretrain",
            "--algo",
            "bc",
            "--demos",
            s(&demos),
            "--steps",
            "10000000",
            "--log-every",
            "5",
            "--out",
            s(&ck),
            "--metrics",
            s(&csv),
        ],
    );
    let rows = wait_for(Duration::from_secs(120), || (read_csv(&csv).len() >= 2).then_some(()));
    assert!(rows.is_some(), "no metrics row in 120 s: {}", p.log());
    signal(p.pid(), libc::SIGTERM);
    let status = p.wait(Duration::from_secs(60)).expect("pretrain did not stop within 60 s of SIGTERM");
    assert_eq!(status.code(), Some(130), "{}", p.log());
    assert!(p.log().contains("interrupted: stopped after") && p.log().contains("of 10000000 steps"), "{}", p.log());
    shared::nn::checkpoint::load(&ck, None).unwrap_or_else(|e| panic!("the stopped run's checkpoint does not load: {e}"));
}
