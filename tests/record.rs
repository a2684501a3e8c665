//! `liftrl record` and `liftrl render`, run as the real binary, each test in its own temp dir.
//!
//! - the MCAP file: topics, schemas (the embedded Foxglove JSON schemas, each message validated
//!   against them), message counts, log times, frame-tree consistency;
//! - its poses and observations equal the simulator's for the same seed (`BatchEnv` + expert);
//! - a checkpoint policy records deterministically with `--mean-action`, and renders;
//! - the filmstrip PNG: size, not blank, different seeds give different pictures;
//! - the GIF: read back with imageio (frames, size, delay, loop, motion);
//! - bad input (unknown policy, unreadable or incompatible checkpoint, missing output folder,
//!   misplaced flag):
//!   a clear error, a non-zero exit, and nothing written.

mod util;

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;
use std::process::{Command, Output};

use serde_json::Value;
use shared::env_config::EnvConfig;
use shared::layout::{ACT_DIM, OBS_DIM, OBS_GROUPS};
use shared::nn::{checkpoint, ActorCritic, ModelConfig};
use simworker::batch::BatchEnv;
use simworker::expert::Expert;
use simworker::snapshot::{ObjectSnapshot, SceneSnapshot, ShapeKind};
use util::read_png;

const STEP_NS: u64 = 20_000_000;

/// A fresh temp dir; the binary runs inside it.
fn temp_dir() -> tempfile::TempDir {
    tempfile::tempdir().expect("creating a temp dir")
}

fn liftrl(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_liftrl")).args(args).current_dir(dir).output().expect("running liftrl")
}

fn ok(dir: &Path, args: &[&str]) -> Output {
    let out = liftrl(dir, args);
    assert!(out.status.success(), "liftrl {args:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    out
}

/// Runs a command that must fail; returns its stderr.
fn fails(dir: &Path, args: &[&str]) -> String {
    let out = liftrl(dir, args);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "liftrl {args:?} should have failed; stderr:\n{stderr}");
    assert!(stderr.contains("error"), "{stderr}");
    stderr
}

/// File names in `dir`, sorted.
fn listing(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    names
}

/// A small freshly initialised model saved as a checkpoint.
fn write_checkpoint(path: &Path) {
    let model = ActorCritic::new(ModelConfig::preset("small", 4).unwrap(), 5).unwrap();
    checkpoint::save(path, &model, None).unwrap();
}

/// One MCAP message, decoded.
struct Msg {
    topic: String,
    log_time: u64,
    json: Value,
}

struct Recording {
    messages: Vec<Msg>,
    /// topic → (schema name, schema encoding, schema data, message encoding)
    channels: BTreeMap<String, (String, String, Vec<u8>, String)>,
    summary: mcap::Summary,
}

fn read_mcap(path: &Path) -> Recording {
    let bytes = std::fs::read(path).unwrap();
    let mut messages = Vec::new();
    let mut channels = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let schema = m.channel.schema.as_ref().expect("every channel has a schema");
        channels
            .entry(m.channel.topic.clone())
            .or_insert_with(|| (schema.name.clone(), schema.encoding.clone(), schema.data.to_vec(), m.channel.message_encoding.clone()));
        messages.push(Msg { topic: m.channel.topic.clone(), log_time: m.log_time, json: serde_json::from_slice(&m.data).unwrap() });
    }
    let summary = mcap::Summary::read(&bytes).unwrap().expect("the file has a summary");
    Recording { messages, channels, summary }
}

impl Recording {
    fn topic(&self, topic: &str) -> Vec<&Msg> {
        self.messages.iter().filter(|m| m.topic == topic).collect()
    }
}

fn f32_of(v: &Value) -> f32 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}")) as f32
}

fn floats(v: &Value) -> Vec<f32> {
    v.as_array().unwrap().iter().map(f32_of).collect()
}

fn time_ns(t: &Value) -> u64 {
    t["sec"].as_u64().unwrap() * 1_000_000_000 + t["nsec"].as_u64().unwrap()
}

/// The embedded schema files, as the repository has them.
fn schema_file(name: &str) -> Vec<u8> {
    std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("src/viz/schemas").join(format!("{name}.json"))).unwrap()
}

#[test]
fn mcap_has_the_topics_schemas_counts_and_increasing_log_times() {
    let dir = temp_dir();
    let out = ok(dir.path(), &["record", "--policy", "expert", "--episodes", "2", "--seed", "7", "--out", "episode.mcap"]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("episode.mcap"));
    let rec = read_mcap(&dir.path().join("episode.mcap"));

    // Topics and schemas: the embedded Foxglove JSON schemas, JSON messages.
    let expect = [("/scene", "foxglove.SceneUpdate"), ("/tf", "foxglove.FrameTransforms"), ("/step", "liftrl.Step")];
    assert_eq!(rec.channels.keys().map(String::as_str).collect::<Vec<_>>(), vec!["/scene", "/step", "/tf"]);
    for (topic, schema) in expect {
        let (name, encoding, data, message_encoding) = &rec.channels[topic];
        assert_eq!((name.as_str(), encoding.as_str(), message_encoding.as_str()), (schema, "jsonschema", "json"), "{topic}");
        assert_eq!(data, &schema_file(schema), "{topic}: the file's schema is the embedded one");
    }

    // Counts: one message per topic per step; two episodes, steps 0.. consecutive in each.
    let steps = rec.topic("/step");
    let ends: Vec<usize> = steps.iter().enumerate().filter(|(_, m)| m.json["done"] == true).map(|(i, _)| i).collect();
    assert_eq!(ends.len(), 2, "two episodes, each ending once");
    assert_eq!(*ends.last().unwrap(), steps.len() - 1, "the file ends with an episode's end");
    let cfg = EnvConfig::default();
    for (i, m) in steps.iter().enumerate() {
        let episode = usize::from(i > ends[0]);
        let first = if episode == 0 { 0 } else { ends[0] + 1 };
        assert_eq!(m.json["episode"], episode);
        assert_eq!(m.json["step"], i - first);
        assert!((m.json["time"].as_f64().unwrap() - (i - first) as f64 * 0.02).abs() < 1e-9);
    }
    assert!(ends[0] < cfg.max_episode_steps() as usize);
    for topic in ["/scene", "/tf"] {
        assert_eq!(rec.topic(topic).len(), steps.len(), "{topic}");
    }
    let stats = rec.summary.stats.as_ref().unwrap();
    assert_eq!(stats.message_count, 3 * steps.len() as u64);
    assert_eq!(stats.channel_count, 3);
    assert_eq!(stats.message_start_time, 0);
    assert_eq!(stats.message_end_time, (steps.len() as u64 - 1) * STEP_NS);

    // Log times: 0.02 s per step from 0, strictly increasing per topic, never decreasing overall.
    for (topic, _) in expect {
        let times: Vec<u64> = rec.topic(topic).iter().map(|m| m.log_time).collect();
        assert_eq!(times, (0..steps.len() as u64).map(|i| i * STEP_NS).collect::<Vec<_>>(), "{topic}");
    }
    assert!(rec.messages.windows(2).all(|w| w[0].log_time <= w[1].log_time));

    // Every message validates against its channel's schema.
    for (topic, (_, _, data, _)) in &rec.channels {
        let schema: Value = serde_json::from_slice(data).unwrap();
        let validator = jsonschema::validator_for(&schema).unwrap_or_else(|e| panic!("{topic}: schema does not compile: {e}"));
        for m in rec.topic(topic) {
            let errors: Vec<String> = validator.iter_errors(&m.json).map(|e| format!("{} at {}", e, e.instance_path())).collect();
            assert!(errors.is_empty(), "{topic} at {} ns: {errors:?}", m.log_time);
        }
    }

    // The validation has teeth: a timestamp out of range or a primitive list that is not a
    // list is rejected.
    let scene_schema: Value = serde_json::from_slice(&rec.channels["/scene"].2).unwrap();
    let validator = jsonschema::validator_for(&scene_schema).unwrap();
    let mut bad = rec.topic("/scene")[0].json.clone();
    bad["entities"][0]["timestamp"]["nsec"] = 1_000_000_000u64.into();
    assert!(!validator.is_valid(&bad));
    let mut bad = rec.topic("/scene")[0].json.clone();
    bad["entities"][0]["cubes"] = "box".into();
    assert!(!validator.is_valid(&bad));

    // Foxglove needs no setup: one root frame, every entity in a frame that /tf defines at the
    // same time, timestamps equal to log times.
    for (scene, tf) in rec.topic("/scene").iter().zip(rec.topic("/tf")) {
        let transforms = tf.json["transforms"].as_array().unwrap();
        let children: BTreeSet<&str> = transforms.iter().map(|t| t["child_frame_id"].as_str().unwrap()).collect();
        assert_eq!(children.len(), transforms.len(), "child frames are unique");
        assert!(!children.contains("world"));
        for t in transforms {
            assert_eq!(t["parent_frame_id"], "world");
            assert_eq!(time_ns(&t["timestamp"]), tf.log_time);
        }
        let entities = scene.json["entities"].as_array().unwrap();
        let ids: BTreeSet<&str> = entities.iter().map(|e| e["id"].as_str().unwrap()).collect();
        for id in ["panda_link0", "panda_hand", "panda_leftfinger", "panda_rightfinger", "cube", "table", "goal"] {
            assert!(ids.contains(id), "entity {id} missing");
        }
        for e in entities {
            assert!(children.contains(e["frame_id"].as_str().unwrap()), "entity {} in an unknown frame", e["id"]);
            assert_eq!(e["frame_locked"], true);
            assert_eq!(time_ns(&e["timestamp"]), scene.log_time);
            let n: usize = ["cubes", "spheres", "cylinders"].iter().map(|k| e[k].as_array().unwrap().len()).sum();
            assert!(n > 0, "entity {} has no primitive", e["id"]);
        }
    }

    // The file's metadata names how it was made.
    let bytes = std::fs::read(dir.path().join("episode.mcap")).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    assert_eq!(summary.metadata_indexes.len(), 1);
    assert_eq!(summary.metadata_indexes[0].name, "liftrl.recording");
}

/// Object pose from a `/tf` transform, as `(pos, quat wxyz)`.
fn tf_pose(t: &Value) -> ([f32; 3], [f32; 4]) {
    let (p, q) = (&t["translation"], &t["rotation"]);
    ([f32_of(&p["x"]), f32_of(&p["y"]), f32_of(&p["z"])], [f32_of(&q["w"]), f32_of(&q["x"]), f32_of(&q["y"]), f32_of(&q["z"])])
}

fn objects(s: &SceneSnapshot) -> impl Iterator<Item = &ObjectSnapshot> {
    s.links.iter().chain([&s.cube, &s.table, &s.goal])
}

fn xyz(v: &Value) -> [f32; 3] {
    [f32_of(&v["x"]), f32_of(&v["y"]), f32_of(&v["z"])]
}

/// Every shape of every object appears in its entity: a box as a cube, a sphere as a sphere, a
/// cylinder as a cylinder, a capsule as a cylinder plus two spheres capping its ends.
fn check_primitives(snap: &SceneSnapshot, scene: &Value) {
    let entities: HashMap<&str, &Value> = scene["entities"].as_array().unwrap().iter().map(|e| (e["id"].as_str().unwrap(), e)).collect();
    for o in objects(snap).filter(|o| !o.shapes.is_empty()) {
        let e = entities[o.name.as_str()];
        let (mut cubes, mut spheres, mut cylinders) = (0, 0, 0);
        for shape in &o.shapes {
            let at = |list: &str, i: usize| &e[list][i];
            match shape.kind {
                ShapeKind::Box { half_extents } => {
                    assert_eq!(xyz(&at("cubes", cubes)["size"]), half_extents.map(|h| 2.0 * h), "{}", o.name);
                    assert_eq!(xyz(&at("cubes", cubes)["pose"]["position"]), shape.local_pose.pos, "{}", o.name);
                    cubes += 1;
                }
                ShapeKind::Sphere { radius } => {
                    assert_eq!(xyz(&at("spheres", spheres)["size"]), [2.0 * radius; 3], "{}", o.name);
                    spheres += 1;
                }
                ShapeKind::Cylinder { radius, half_length } => {
                    assert_eq!(xyz(&at("cylinders", cylinders)["size"]), [2.0 * radius, 2.0 * radius, 2.0 * half_length]);
                    cylinders += 1;
                }
                ShapeKind::Capsule { radius, half_length } => {
                    let cyl = at("cylinders", cylinders);
                    assert_eq!(xyz(&cyl["size"]), [2.0 * radius, 2.0 * radius, 2.0 * half_length], "{}", o.name);
                    let centre = xyz(&cyl["pose"]["position"]);
                    assert_eq!(centre, shape.local_pose.pos, "{}", o.name);
                    let (a, b) = (xyz(&at("spheres", spheres)["pose"]["position"]), xyz(&at("spheres", spheres + 1)["pose"]["position"]));
                    let gap = (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f32>().sqrt();
                    assert!((gap - 2.0 * half_length).abs() < 1e-5, "{}: end spheres {gap} m apart", o.name);
                    assert!((0..3).all(|i| ((a[i] + b[i]) / 2.0 - centre[i]).abs() < 1e-5), "{}: caps not centred", o.name);
                    assert_eq!(xyz(&at("spheres", spheres)["size"]), [2.0 * radius; 3]);
                    cylinders += 1;
                    spheres += 2;
                }
            }
        }
        let counts = ["cubes", "spheres", "cylinders"].map(|k| e[k].as_array().unwrap().len());
        assert_eq!(counts, [cubes, spheres, cylinders], "{}: primitive counts", o.name);
    }
    let goal = &entities["goal"]["spheres"][0]["size"];
    assert_eq!(xyz(goal), [2.0 * EnvConfig::default().success_threshold; 3], "the goal sphere shows the success radius");
}

#[test]
fn poses_and_observations_equal_the_simulator_for_the_same_seed() {
    let dir = temp_dir();
    let seed = 3;
    ok(dir.path(), &["record", "--policy", "expert", "--seed", "3", "--out", "ep.mcap"]);
    let rec = read_mcap(&dir.path().join("ep.mcap"));
    let (tfs, steps, scenes) = (rec.topic("/tf"), rec.topic("/step"), rec.topic("/scene"));

    // The same episode through BatchEnv, env 0, with the expert as the crate docs run it.
    let cfg = EnvConfig::default();
    let mut envs = BatchEnv::new(&cfg, 1, seed).unwrap();
    let mut expert = Expert::new(&cfg, envs.model(), 1, seed, 0.0);
    let mut actions = vec![0.0; ACT_DIM];
    let mut lifted = false;
    for (t, ((tf, step), scene)) in tfs.iter().zip(&steps).zip(&scenes).enumerate() {
        let snap = envs.snapshot(0);
        let by_name: HashMap<&str, &Value> =
            tf.json["transforms"].as_array().unwrap().iter().map(|t| (t["child_frame_id"].as_str().unwrap(), t)).collect();
        assert_eq!(by_name.len(), objects(&snap).count(), "step {t}: one transform per object");
        for o in objects(&snap) {
            let (pos, quat) = tf_pose(by_name[o.name.as_str()]);
            assert_eq!(pos, o.pose.pos, "step {t}: {} position", o.name);
            assert_eq!(quat, o.pose.quat, "step {t}: {} orientation", o.name);
        }
        // The observation the file shows is the simulator's, group by group.
        let obs = &envs.buffers().obs[..OBS_DIM];
        for g in OBS_GROUPS {
            assert_eq!(floats(&step.json["observation"][g.name]), &obs[g.offset..g.offset + g.len], "step {t}: {}", g.name);
        }
        // The shapes are the snapshot's collision primitives, posed in their object's frame.
        if t == 0 {
            check_primitives(&snap, &scene.json);
        }

        expert.act(&envs.buffers().obs, &mut actions);
        assert_eq!(floats(&step.json["action"]), actions, "step {t}: action");
        envs.step(&actions);
        let b = envs.buffers();
        assert_eq!(f32_of(&step.json["reward"]), b.reward[0], "step {t}: reward");
        let terms = &step.json["reward_terms"];
        let names = ["reach", "lift", "goal", "precise", "action_rate", "joint_vel"];
        for (k, name) in names.iter().enumerate() {
            assert_eq!(f32_of(&terms[name]), b.reward_terms[k], "step {t}: {name}");
        }
        assert_eq!(step.json["done"], b.done(0), "step {t}: done");
        if b.done(0) {
            assert_eq!(step.json["flags"]["success"], b.ep_success[0] != 0);
            lifted = b.ep_lifted[0] != 0;
            assert_eq!(step.json["flags"]["lifted"], lifted);
            assert_eq!(t + 1, steps.len(), "the recording stops at the episode's end");
        }
    }
    assert!(lifted, "the expert lifts the cube in this episode (else the comparison saw no grasp)");
}

#[test]
fn checkpoint_policy_records_deterministically_with_the_mean_action_and_renders() {
    let dir = temp_dir();
    write_checkpoint(&dir.path().join("policy.safetensors"));
    for out in ["a.mcap", "b.mcap"] {
        ok(dir.path(), &["record", "--policy", "policy.safetensors", "--mean-action", "--seed", "5", "--out", out]);
    }
    let (a, b) = (std::fs::read(dir.path().join("a.mcap")).unwrap(), std::fs::read(dir.path().join("b.mcap")).unwrap());
    assert!(a == b, "the same checkpoint, seed and mean action give the same file");
    let rec = read_mcap(&dir.path().join("a.mcap"));
    let steps = rec.topic("/step");
    assert!(!steps.is_empty());
    assert_eq!(steps.last().unwrap().json["done"], true);

    ok(dir.path(), &["record", "--policy", "policy.safetensors", "--seed", "5", "--out", "sampled.mcap"]);
    assert!(std::fs::read(dir.path().join("sampled.mcap")).unwrap() != a, "sampling differs from the mean");
    ok(dir.path(), &["render", "--policy", "policy.safetensors", "--mean-action", "--seed", "5", "--out", "strip.png"]);
    assert!(dir.path().join("strip.png").is_file());
}

#[test]
fn filmstrip_has_its_size_is_not_blank_and_depends_on_the_seed() {
    let dir = temp_dir();
    for seed in ["1", "2"] {
        ok(dir.path(), &["render", "--policy", "expert", "--seed", seed, "--out", &format!("seed{seed}.png")]);
    }
    let (w1, h1, a) = read_png(&dir.path().join("seed1.png"));
    let (w2, h2, b) = read_png(&dir.path().join("seed2.png"));
    // 8 frames of 260 px; title 28 + caption 40 + two 260 px views.
    assert_eq!((w1, h1), (8 * 260, 28 + 40 + 2 * 260));
    assert_eq!((w2, h2), (w1, h1));
    let mean = a.iter().map(|&v| f64::from(v)).sum::<f64>() / a.len() as f64;
    let var = a.iter().map(|&v| (f64::from(v) - mean).powi(2)).sum::<f64>() / a.len() as f64;
    assert!(var > 100.0, "the picture is nearly uniform (variance {var:.1})");
    let differing = a.chunks(3).zip(b.chunks(3)).filter(|(p, q)| p != q).count();
    assert!(differing > 1000, "seeds 1 and 2 differ in only {differing} pixels");
}

#[test]
fn a_gif_of_an_episode_opens_with_imageio_and_plays_in_real_time() {
    let dir = temp_dir();
    // 1 s episodes: 50 control steps; at 10 fps every 5th step, plus the last: 11 frames.
    std::fs::write(dir.path().join("short.toml"), "[env]\nepisode_length_s = 1.0\n").unwrap();
    let out = ok(dir.path(), &["render", "--policy", "expert", "--seed", "3", "--config", "short.toml", "--out", "ep.gif", "--fps", "10"]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("GIF of 11 frames, 100 ms each"), "{}", String::from_utf8_lossy(&out.stdout));
    let python = util::python_venv("img-venv", &["imageio==2.38.2", "pillow==13.0.0"]);
    let script = "import json, sys, imageio.v3 as iio\n\
                  f = iio.imread(sys.argv[1], index=None); m = iio.immeta(sys.argv[1])\n\
                  print(json.dumps({'shape': list(f.shape), 'distinct': len({x.tobytes() for x in f}), 'version': m['version'].decode(), 'loop': m.get('loop'), 'duration': m.get('duration'), 'mean': float(f.mean())}))";
    let read = Command::new(python).args(["-c", script]).arg(dir.path().join("ep.gif")).output().unwrap();
    assert!(read.status.success(), "imageio: {}", String::from_utf8_lossy(&read.stderr));
    let v: Value = serde_json::from_slice(&read.stdout).unwrap();
    assert_eq!(v["shape"], serde_json::json!([11, 28 + 40 + 260, 2 * 260, 3]), "{v}");
    assert_eq!((v["version"].as_str(), v["loop"].as_u64(), v["duration"].as_f64()), (Some("GIF89a"), Some(0), Some(100.0)), "{v}");
    assert!(v["distinct"].as_u64().unwrap() >= 10, "the robot does not move: {v}");
    assert!(v["mean"].as_f64().unwrap() < 250.0, "blank frames: {v}");
    // A bad rate is refused, naming the flag, before anything is written.
    let err = fails(dir.path(), &["render", "--policy", "expert", "--out", "x.gif", "--fps", "0"]);
    assert!(err.contains("--fps"), "{err}");
    assert!(!dir.path().join("x.gif").exists());
}

#[test]
fn an_mp4_of_an_episode_decodes_cleanly_in_ffmpeg_and_shows_the_gifs_frames() {
    let dir = temp_dir();
    std::fs::write(dir.path().join("short.toml"), "[env]\nepisode_length_s = 1.0\n").unwrap();
    let common = ["render", "--policy", "expert", "--seed", "3", "--config", "short.toml", "--fps", "10"];
    let out = ok(dir.path(), &[&common[..], &["--out", "ep.mp4"]].concat());
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("MP4 (H.264) of 11 frames, 100 ms each"),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    assert!(String::from_utf8_lossy(&out.stderr).is_empty(), "the encoder printed: {}", String::from_utf8_lossy(&out.stderr));
    ok(dir.path(), &[&common[..], &["--out", "ep.gif"]].concat());
    let python = util::python_venv("video-venv", &["imageio==2.38.2", "pillow==13.0.0", "imageio-ffmpeg==0.8.2", "numpy==2.4.6"]);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/read_mp4.py");
    let read = Command::new(python).arg(script).arg(dir.path().join("ep.mp4")).arg(dir.path().join("ep.gif")).output().unwrap();
    assert!(read.status.success(), "read_mp4.py: {}", String::from_utf8_lossy(&read.stderr));
    let v: Value = serde_json::from_slice(&read.stdout).unwrap();
    assert_eq!(v["codec"], "h264", "{v}");
    assert_eq!(v["errors"], "", "ffmpeg found errors decoding the stream");
    assert_eq!(
        (v["size"].clone(), v["frames"].as_u64(), v["gif_frames"].as_u64()),
        (serde_json::json!([2 * 260, 28 + 40 + 260]), Some(11), Some(11)),
        "{v}"
    );
    // 11 frames of 0.1 s: real time, like the GIF.
    assert_eq!(v["fps"].as_f64(), Some(10.0), "{v}");
    assert!((v["duration"].as_f64().unwrap() - 1.1).abs() < 0.01, "{v}");
    assert!(v["distinct"].as_u64().unwrap() >= 10, "the robot does not move: {v}");
    // Frame by frame the picture is the GIF's: only compression and colour quantisation differ.
    for (i, d) in v["diff_to_gif"].as_array().unwrap().iter().enumerate() {
        assert!(d.as_f64().unwrap() < 4.0, "frame {i}: mean |MP4 − GIF| = {d} of 255: {v}");
    }
    // --format overrides the extension.
    let out = ok(dir.path(), &[&common[..], &["--out", "video.bin", "--format", "mp4"]].concat());
    assert!(String::from_utf8_lossy(&out.stdout).contains("MP4"));
    let bytes = std::fs::read(dir.path().join("video.bin")).unwrap();
    assert_eq!(&bytes[4..8], b"ftyp", "an ISO base media file");
}

#[test]
fn unknown_policy_fails_clearly_and_writes_nothing() {
    let dir = temp_dir();
    for cmd in ["record", "render"] {
        let err = fails(dir.path(), &[cmd, "--policy", "greedy", "--out", "x.out"]);
        assert!(err.contains("unknown policy `greedy`") && err.contains("random") && err.contains("expert"), "{err}");
    }
    assert!(listing(dir.path()).is_empty(), "{:?}", listing(dir.path()));
}

#[test]
fn unreadable_or_incompatible_checkpoint_fails_clearly_and_writes_nothing() {
    let dir = temp_dir();
    std::fs::write(dir.path().join("junk.safetensors"), b"this is not a checkpoint").unwrap();
    std::fs::write(dir.path().join("empty.safetensors"), b"").unwrap();
    // A real checkpoint cut short.
    write_checkpoint(&dir.path().join("full.safetensors"));
    let full = std::fs::read(dir.path().join("full.safetensors")).unwrap();
    std::fs::write(dir.path().join("cut.safetensors"), &full[..full.len() / 2]).unwrap();
    // A real checkpoint from an incompatible format version.
    let (from, to) = (br#""liftrl.format_version":"1""#, br#""liftrl.format_version":"9""#);
    let at = full.windows(from.len()).position(|w| w == from).expect("the checkpoint header names its format version");
    let mut other = full.clone();
    other[at..at + to.len()].copy_from_slice(to);
    std::fs::write(dir.path().join("version9.safetensors"), other).unwrap();
    std::fs::remove_file(dir.path().join("full.safetensors")).unwrap();
    let before = listing(dir.path());
    for file in ["junk.safetensors", "empty.safetensors", "cut.safetensors", "version9.safetensors"] {
        for (cmd, out) in [("record", "ep.mcap"), ("render", "strip.png")] {
            let err = fails(dir.path(), &[cmd, "--policy", file, "--out", out]);
            assert!(err.contains(file) && err.contains("checkpoint"), "{cmd} {file}: {err}");
        }
    }
    assert_eq!(listing(dir.path()), before, "nothing written (no output, no temp file)");
}

#[test]
fn output_in_a_missing_folder_fails_clearly() {
    let dir = temp_dir();
    for (cmd, out) in [("record", "no/such/dir/ep.mcap"), ("render", "no/such/dir/strip.png")] {
        let err = fails(dir.path(), &[cmd, "--policy", "expert", "--out", out]);
        assert!(err.contains(out) && err.contains("does not exist"), "{cmd}: {err}");
    }
    let err = fails(dir.path(), &["record", "--policy", "expert", "--out", "."]);
    assert!(err.contains("is a folder"), "{err}");
    assert!(listing(dir.path()).is_empty());
}

#[test]
fn mean_action_without_a_checkpoint_and_zero_episodes_are_refused() {
    let dir = temp_dir();
    let err = fails(dir.path(), &["record", "--policy", "expert", "--mean-action", "--out", "ep.mcap"]);
    assert!(err.contains("--mean-action") && err.contains("checkpoint"), "{err}");
    let out = liftrl(dir.path(), &["record", "--policy", "expert", "--episodes", "0", "--out", "ep.mcap"]);
    assert!(!out.status.success());
    assert!(listing(dir.path()).is_empty());
}

#[test]
fn help_explains_the_commands() {
    let dir = temp_dir();
    let record = String::from_utf8(ok(dir.path(), &["record", "--help"]).stdout).unwrap();
    for word in ["--policy", "--episodes", "--seed", "--out", "--mean-action", "/scene", "/tf", "/step", "Foxglove"] {
        assert!(record.contains(word), "record --help lacks {word}:\n{record}");
    }
    let render = String::from_utf8(ok(dir.path(), &["render", "--help"]).stdout).unwrap();
    for word in ["--policy", "--seed", "--out", "side view", "top view", "grasp", "lift", "gif", "mp4", "H.264"] {
        assert!(render.contains(word), "render --help lacks {word}:\n{render}");
    }
    let top = String::from_utf8(ok(dir.path(), &["--help"]).stdout).unwrap();
    assert!(top.contains("record") && top.contains("render"));
}
