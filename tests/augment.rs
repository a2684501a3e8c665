//! Seed 2's augmentation through the real binary: `augment train`, `augment sample` (generator,
//! jitter, value guidance), the augmented file read back by liftrl and by Python's `mcap`, and
//! the unchanged consumers (`pretrain`) on it.

mod util;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use shared::dataset::{Demos, Ending};
use shared::layout::{ACT_DIM, OBS_DIM};
use simworker::robot::RobotModel;
use simworker::synthetic::{RealBounds, SegmentJudge};
use util::*;

const T: Duration = Duration::from_secs(300);

fn demos(dir: &Path) -> std::path::PathBuf {
    let p = dir.join("demos.mcap");
    ok(&["demos", "--episodes", "40", "--envs", "8", "--noise", "0.3", "--seed", "4", "--out", s(&p), "--quiet"]);
    p
}

/// The synthetic demonstrations of `path` carry the env's rewards for their observations and
/// actions, and the layout rules (goal constant, `last_action` = previous action, ±1 grippers).
fn check_synthetic(path: &Path, real: &Demos) -> Demos {
    let aug = Demos::read(path).unwrap();
    let n_real = real.num_demos();
    assert_eq!(aug.meta.synthetic_from, Some(n_real as u64));
    assert_eq!(&aug.obs[..real.obs.len()], &real.obs[..], "the real demonstrations come first, unchanged");
    assert!((0..n_real).all(|i| !aug.is_synthetic(i)) && (n_real..aug.num_demos()).all(|i| aug.is_synthetic(i)));
    let model = RobotModel::embedded().unwrap();
    let judge = SegmentJudge::new(
        &aug.meta.env,
        &model,
        aug.meta.curriculum_switched,
        RealBounds::of(&real.meta.env, &real.obs, &real.actions),
        1.0,
    );
    for i in n_real..aug.num_demos() {
        let d = aug.demo(i);
        let n = d.len();
        let mut obs = d.obs.to_vec();
        obs.extend_from_slice(d.next_obs);
        let mut r = vec![0.0f32; n];
        let j = judge.judge(&obs, d.actions, &mut r).unwrap();
        assert_eq!((j.len, j.terminated), (n, d.ending == Ending::Terminated), "demo {i}");
        assert_eq!(r, d.rewards, "demo {i}: the stored rewards are the env's");
        for t in 0..n {
            let o = &obs[t * OBS_DIM..(t + 1) * OBS_DIM];
            assert_eq!(&o[21..28], &obs[21..28], "demo {i} step {t}: the goal is constant");
            if t > 0 {
                assert_eq!(&o[28..36], &d.actions[(t - 1) * ACT_DIM..t * ACT_DIM], "demo {i} step {t}: last_action");
            }
            assert!(d.actions[t * ACT_DIM + 7].abs() == 1.0, "demo {i} step {t}: gripper snapped");
        }
    }
    aug
}

/// Jitter 0 copies real segments: every candidate passes the filters (they are real states),
/// and the rewards recomputed by the env's code for the copies are the ones the simulator paid.
#[test]
fn zero_jitter_copies_real_segments_with_their_real_rewards() {
    let dir = TempDir::new("aug-jitter");
    let d = demos(dir.path());
    let real = Demos::read(&d).unwrap();
    let out = dir.path().join("j.mcap");
    let j = json(&ok(&[
        "augment",
        "sample",
        "--jitter",
        "0",
        "--horizon",
        "4",
        "--demos",
        s(&d),
        "--ratio",
        "0.5",
        "--out",
        s(&out),
        "--json",
    ]));
    assert_eq!(j["valid"], j["candidates"], "{j}");
    assert!(j["after_value_guided"].is_null(), "no critic, no value-guided count: {j}");
    assert_eq!(j["rejected"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum::<u64>(), 0);
    let aug = check_synthetic(&out, &real);
    assert_eq!(aug.num_synthetic() as u64, j["kept"].as_u64().unwrap());
    assert_eq!(j["synthetic_steps"].as_u64().unwrap(), 4 * j["kept"].as_u64().unwrap());
    assert!(aug.num_synthetic() * 4 >= real.num_steps() / 2, "ratio 0.5 of {} steps", real.num_steps());
    // Each copy is a run of 4 consecutive real steps, and its rewards match the recorded ones.
    let key = |o: &[f32]| o.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    let index: std::collections::HashMap<Vec<u32>, usize> = real.obs.chunks_exact(OBS_DIM).enumerate().map(|(i, o)| (key(o), i)).collect();
    let mut worst = 0.0f32;
    for i in real.num_demos()..aug.num_demos() {
        let sd = aug.demo(i);
        let at = index[&key(&sd.obs[..OBS_DIM])];
        assert_eq!(sd.obs, &real.obs[at * OBS_DIM..(at + 4) * OBS_DIM]);
        assert_eq!(sd.actions, &real.actions[at * ACT_DIM..(at + 4) * ACT_DIM]);
        for (a, b) in sd.rewards.iter().zip(&real.rewards[at..at + 4]) {
            worst = worst.max((a - b).abs() / b.abs().max(1.0));
        }
    }
    assert!(worst < 1e-3, "recomputed vs recorded rewards: worst relative error {worst}");
}

/// The whole path with a (tiny) diffusion model and a flow: train, sample, filter by value,
/// read back (liftrl and Python's mcap), pretrain on the result; wrong kinds are refused.
#[test]
fn train_sample_value_guide_and_pretrain_on_the_augmented_file() {
    let dir = TempDir::new("aug-gen");
    let d = demos(dir.path());
    let real = Demos::read(&d).unwrap();
    let p = |n: &str| dir.path().join(n);
    let (ddpm, flow) = (p("ddpm.safetensors"), p("flow.safetensors"));
    let small = ["--blocks", "1", "--steps", "60", "--batch", "64", "--log-every", "20", "--horizon", "4", "--quiet", "--json"];
    // The ε-network is at least as wide as a segment (152 floats at H = 4).
    let e =
        fails(&[&["augment", "train", "--demos", s(&d), "--gen", "diffusion", "--width", "64", "--out", s(&ddpm)][..], &small].concat());
    assert!(e.contains("--width") && e.contains("152 floats"), "{e}");
    let t =
        json(&ok(
            &[
                &[
                    "augment",
                    "train",
                    "--demos",
                    s(&d),
                    "--gen",
                    "diffusion",
                    "--width",
                    "152",
                    "--diffusion-steps",
                    "10",
                    "--out",
                    s(&ddpm),
                ][..],
                &small,
            ]
            .concat(),
        ));
    assert_eq!((t["generator"].as_str(), t["steps"].as_u64(), t["dim"].as_u64()), (Some("ddpm"), Some(60), Some(7 + 8 + 21 * 5 + 8 * 4)));
    let rows = read_csv(&ddpm.with_extension("csv"));
    assert_eq!(column::<u64>(&rows, "step"), [20, 40, 60]);
    let loss = column::<f64>(&rows, "loss");
    assert!(loss[2] < loss[0], "the ε-loss falls: {loss:?}");
    ok(&[&["augment", "train", "--demos", s(&d), "--gen", "flow", "--width", "32", "--couplings", "2", "--out", s(&flow)][..], &small]
        .concat());

    // Sample from both; every count adds up, and the stored rewards are the env's.
    for (model, seed) in [(&ddpm, "3"), (&flow, "4")] {
        let out = p(&format!("{seed}.mcap"));
        let j = json(&ok(&[
            "augment",
            "sample",
            "--model",
            s(model),
            "--demos",
            s(&d),
            "--ratio",
            "0.3",
            "--seed",
            seed,
            "--out",
            s(&out),
            "--json",
        ]));
        let rejected: u64 = j["rejected"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
        assert_eq!(rejected + j["valid"].as_u64().unwrap(), j["candidates"].as_u64().unwrap(), "{j}");
        let aug = check_synthetic(&out, &real);
        assert_eq!(aug.num_synthetic() as u64, j["kept"].as_u64().unwrap());
        let meta: serde_json::Value = serde_json::from_str(aug.meta.augment.as_deref().unwrap()).unwrap();
        assert_eq!(meta["kept"], j["kept"]);
    }
    // Sampling is a function of the seed.
    let (a, b) = (p("a.mcap"), p("b.mcap"));
    for out in [&a, &b] {
        ok(&["augment", "sample", "--model", s(&ddpm), "--demos", s(&d), "--ratio", "0.2", "--seed", "9", "--out", s(out)]);
    }
    assert_eq!(Demos::read(&a).unwrap().obs, Demos::read(&b).unwrap().obs);

    // Value guidance with an ArCHer critic keeps half of the valid candidates, the better half.
    let archer = p("archer.safetensors");
    ok(&["pretrain", "--algo", "archer", "--demos", s(&d), "--steps", "30", "--batch", "64", "--out", s(&archer), "--quiet"]);
    let vg = p("vg.mcap");
    let j = json(&ok(&[
        "augment",
        "sample",
        "--jitter",
        "0.05",
        "--horizon",
        "4",
        "--demos",
        s(&d),
        "--ratio",
        "0.3",
        "--vg-critic",
        s(&archer),
        "--vg-keep",
        "0.5",
        "--out",
        s(&vg),
        "--json",
    ]));
    let v = &j["value_guided"];
    assert_eq!(v["scored"], j["valid"]);
    assert_eq!(j["after_value_guided"], v["kept"], "{j}");
    assert_eq!(v["kept"].as_u64().unwrap(), (j["valid"].as_f64().unwrap() * 0.5).round() as u64, "{j}");
    assert!(v["advantage_mean_kept"].as_f64().unwrap() >= v["advantage_mean_all"].as_f64().unwrap(), "{v}");
    check_synthetic(&vg, &real);

    // The consumers are unchanged: pretrain reads the augmented file.
    let o = json(&ok(&[
        "pretrain",
        "--algo",
        "bc",
        "--demos",
        s(&vg),
        "--steps",
        "5",
        "--batch",
        "32",
        "--out",
        s(&p("bc.safetensors")),
        "--quiet",
        "--json",
    ]));
    assert!(o["demos"].as_u64().unwrap() > real.num_demos() as u64);

    // Python's mcap reads it: the message counts and the synthetic marker.
    let python = python_venv(
        "py-package-venv",
        &["maturin==1.15.0", "numpy==2.4.6", "gymnasium==1.3.0", "pytest==9.2.0", "mcap==1.6.0", "lz4==4.4.5", "safetensors==0.8.0"],
    );
    let script = r#"
import json, sys
from mcap.reader import make_reader
with open(sys.argv[1], "rb") as f:
    r = make_reader(f)
    ends = sum(1 for _ in r.iter_messages(topics=["/demo/end"]))
    meta = {m.name: m.metadata for m in r.iter_metadata()}["liftrl.demos"]
print(json.dumps({"ends": ends, "demos": int(meta["demos"]), "synthetic_from": int(meta["synthetic_from"]), "generator": json.loads(meta["augment"])["generator"]}))
"#;
    let out = Command::new(&python).arg("-c").arg(script).arg(&vg).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let py: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let aug = Demos::read(&vg).unwrap();
    assert_eq!(py["ends"].as_u64().unwrap() as usize, aug.num_demos());
    assert_eq!(py["demos"].as_u64().unwrap() as usize, aug.num_demos());
    assert_eq!(py["synthetic_from"].as_u64().unwrap() as usize, real.num_demos());
    assert_eq!(py["generator"], "jitter");

    // Wrong kinds and bad input are refused, naming what was expected.
    let e = fails(&["augment", "sample", "--model", s(&archer), "--demos", s(&d), "--out", s(&p("x.mcap"))]);
    assert!(e.contains("\"actor_critic\"") && e.contains("generator"), "{e}");
    let e = fails(&["eval", "--checkpoint", s(&ddpm), "--envs", "1"]);
    assert!(e.contains("\"ddpm\"") && e.contains("\"actor_critic\""), "{e}");
    let bc = p("bc.safetensors");
    let e = fails(&["augment", "sample", "--jitter", "0", "--demos", s(&d), "--vg-critic", s(&bc), "--out", s(&p("y.mcap"))]);
    assert!(e.contains("not an ArCHer checkpoint"), "{e}");
    let e = fails(&["augment", "sample", "--model", s(&ddpm), "--demos", s(&vg), "--out", s(&p("z.mcap"))]);
    assert!(e.contains("already holds") && e.contains("synthetic"), "{e}");
    let e = fails(&["augment", "sample", "--demos", s(&d), "--out", s(&p("w.mcap"))]);
    assert!(e.contains("--model") || e.contains("--jitter"), "{e}");
    assert!(!p("x.mcap").exists() && !p("y.mcap").exists() && !p("z.mcap").exists());
}

/// `liftrl experiment augment` on a tiny budget: every condition gets its dataset, both
/// pretrainings and both evaluations, the fine-tuning runs report their update time, and a
/// second invocation reuses every step.
#[test]
fn the_augment_experiment_runs_end_to_end_and_resumes() {
    let dir = TempDir::new("aug-exp");
    let out = dir.path().join("exp");
    let args = [
        "experiment",
        "augment",
        "--out",
        s(&out),
        "--aug-seeds",
        "1",
        "--aug-demos",
        "40",
        "--aug-ratio",
        "1",
        "--pretrain-steps",
        "20",
        "--batch",
        "32",
        "--gen-steps",
        "30",
        "--small-eval-envs",
        "4",
        "--online-iterations",
        "1",
        "--envs",
        "8",
        "--freeze",
        "0",
        "--ramp",
        "0",
    ];
    ok(&args);
    let md = std::fs::read_to_string(out.join("augment.md")).unwrap();
    for row in ["No-Gen (real only)", "Gaussian jitter (control)", "RealNVP", "Diffusion, no VG", "Diffusion + VG", "Real ×10 (ceiling)"] {
        let line = md.lines().find(|l| l.starts_with(&format!("| {row} |"))).unwrap_or_else(|| panic!("no row {row}:\n{md}"));
        assert_eq!(line.matches(" % [").count(), 4, "{line}");
    }
    // Per run (ten cells, the final policy evaluated sampled and with the mean action), then
    // pooled over the seeds per start and variant (five cells).
    let ft: Vec<&str> = md.lines().filter(|l| l.starts_with("| nogen |") || l.starts_with("| diffusion_vg |")).collect();
    assert_eq!(ft.len(), 12, "{md}");
    let (per_run, pooled) = ft.split_at(6);
    for l in per_run {
        assert_eq!(l.matches(" | ").count(), 9, "ten cells: {l}");
        assert_eq!(l.matches(" % [").count(), 2, "two final evaluations: {l}");
    }
    for l in pooled {
        assert_eq!(l.matches(" | ").count(), 4, "five cells: {l}");
        assert_eq!(l.matches(" % [").count(), 2, "two pooled evaluations: {l}");
    }
    let record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("steps/eval_ft_s1_nogen_pet_mean.json")).unwrap()).unwrap();
    let eval: serde_json::Value = serde_json::from_str(record["stdout"].as_str().unwrap()).unwrap();
    assert_eq!(eval["episodes"], 4 * 5, "small-eval envs × eval episodes: {eval}");
    assert!(record["args"].to_string().contains("--mean-action"), "{record}");
    // The fine-tuning curves are drawn: one chart with a curve in each variant's colour.
    let (w, h, png) = read_png(&out.join("augment_online.png"));
    assert_eq!((w, h), (960, 560));
    for rgb in [[90u8, 90, 90], [200, 60, 40], [40, 90, 200]] {
        assert!(png.chunks_exact(3).any(|p| p == rgb), "no curve in colour {rgb:?}");
    }
    assert!(md.contains("](augment_online.png)"), "{md}");
    for name in ["s1_real", "s1_jitter", "s1_flow", "s1_diffusion", "s1_diffusion_vg", "s1_ceiling"] {
        assert!(Demos::read(&out.join(format!("data/{name}.mcap"))).is_ok(), "{name}");
    }
    assert!(std::fs::read_to_string(out.join("results.md")).unwrap().contains("## Augmentation"));
    let again = run(&args, T);
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(again.status.success() && !err.contains(": liftrl "), "the rerun reuses every step:\n{err}");

    // A subset of the conditions: only their rows (the steps are reused), and a bad name is
    // refused naming the flag.
    let mut sub: Vec<&str> = args.to_vec();
    sub.extend(["--aug-conditions", "nogen,diffusion_vg"]);
    let o = run(&sub, T);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let md = std::fs::read_to_string(out.join("augment.md")).unwrap();
    let offline = md.split("### ArCHer").next().unwrap();
    let rows: Vec<&str> =
        offline.lines().filter(|l| l.starts_with("| ") && l.contains(" % [")).map(|l| l.split(" | ").next().unwrap()).collect();
    assert_eq!(rows, ["| No-Gen (real only)", "| Diffusion + VG"], "{md}");
    sub.extend(["--aug-conditions", "nogen,vae"]);
    let e = fails(&sub);
    assert!(e.contains("--aug-conditions") && e.contains("\"vae\""), "{e}");

    // Another budget in the same folder is refused at the first step it changes, not answered
    // with the old budget's outputs.
    let mut longer: Vec<&str> = args.to_vec();
    let at = longer.iter().position(|&a| a == "--pretrain-steps").unwrap() + 1;
    longer[at] = "21";
    let e = fails(&longer);
    assert!(e.contains("step pretrain_s1_nogen_archer") && e.contains("--steps 20 ") && e.contains("--force"), "{e}");
}
