//! A run's TensorBoard logs, read with TensorBoard's own loader (`EventAccumulator`, in a
//! virtual environment this test creates under `target/tmp` with the pinned `tensorboard` from
//! PyPI), match `metrics.csv` value for value — also after a learner is killed between two
//! checkpoints and the run resumed, when the steps logged after the checkpoint must disappear.

mod util;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use util::*;

const LONG: Duration = Duration::from_secs(240);

/// `{tb dir: {tag: [(step, value)]}}` as TensorBoard's loader sees the run.
fn read_tensorboard(run: &Path) -> BTreeMap<String, BTreeMap<String, Vec<(u64, f64)>>> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/read_tensorboard.py");
    let out = Command::new(python_venv("tb-venv", &["tensorboard==2.22.0"])).arg(&script).arg(run).output().unwrap();
    assert!(out.status.success(), "read_tensorboard.py: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn assert_matches_metrics(run: &Path, what: &str) {
    let tb = read_tensorboard(run);
    let metrics = read_csv(&run.join("metrics.csv"));
    // (iteration, value, half a unit of its last printed digit) of a metrics.csv column where
    // the value is finite: TensorBoard gets no point where the CSV has none (no episode ended
    // yet, say), and the CSV prints a rounded value.
    let finite = |col: &str| -> Vec<(u64, f64, f64)> {
        metrics
            .iter()
            .filter_map(|r| {
                let text = r.get(col)?;
                let v = text.parse::<f64>().ok().filter(|v| v.is_finite())?;
                let (mantissa, exp) = text.split_once('e').map_or((text.as_str(), 0), |(m, e)| (m, e.parse().unwrap_or(0)));
                let decimals = mantissa.split_once('.').map_or(0, |(_, d)| d.len() as i32);
                Some((r["iteration"].parse().ok()?, v, 0.5 * 10f64.powi(exp - decimals)))
            })
            .collect()
    };
    let by_it = &tb["tb"];
    for (tag, col) in [
        ("Perf/total_fps", "perf/env_steps_per_s"),
        ("Loss/value_function", "loss/value"),
        ("Loss/surrogate", "loss/policy"),
        ("Loss/entropy", "loss/entropy"),
        ("Loss/learning_rate", "lr/actor"),
        ("Policy/mean_noise_std", "policy/std_mean"),
        ("Train/mean_reward", "train/mean_return"),
        ("Train/mean_episode_length", "train/mean_length"),
        ("Critic/explained_variance", "loss/explained_variance"),
        ("Reward/reach", "reward/reach"),
        ("Reward/lift", "reward/lift"),
        ("Reward/goal", "reward/goal"),
        ("Reward/precise", "reward/precise"),
        ("Reward/action_rate", "reward/action_rate"),
        ("Reward/joint_vel", "reward/joint_vel"),
    ] {
        let want = finite(col);
        assert!(!want.is_empty(), "{what}: {col} has no value to compare");
        let got = by_it.get(tag).unwrap_or_else(|| panic!("{what}: no tag {tag} in {:?}", by_it.keys()));
        let (gs, ws): (Vec<u64>, Vec<u64>) = (got.iter().map(|p| p.0).collect(), want.iter().map(|p| p.0).collect());
        assert_eq!(gs, ws, "{what}: {tag}'s steps are not metrics.csv's iterations");
        for (&(step, g), &(_, w, half_unit)) in got.iter().zip(&want) {
            // The CSV's rounding, plus f32's.
            assert!((g - w).abs() <= half_unit + 1e-6 * w.abs(), "{what}: {tag} at {step}: {g} in TensorBoard, {w} in metrics.csv");
        }
    }
    // The time axis has whole seconds: a resume drops the points of its checkpoint's second
    // and later from earlier files, so no orphan survives (there are never more points than
    // rows with a value) and the axis never goes back. (This run lasts about a second, so
    // the resume may leave few or none.)
    let returns = finite("train/mean_return");
    for tag in ["Train/mean_reward/time", "Train/mean_episode_length/time"] {
        let series = tb["tb/time"].get(tag).cloned().unwrap_or_default();
        assert!(series.len() <= returns.len(), "{what}: {tag}: {} points for {} rows", series.len(), returns.len());
        assert!(series.windows(2).all(|w| w[1].0 >= w[0].0), "{what}: {tag}'s time axis goes back: {series:?}");
    }
}

#[test]
fn tensorboard_reads_what_metrics_csv_says_across_a_killed_learner_and_resume() {
    let dir = TempDir::new("tensorboard");
    let run_dir = dir.path().join("run");
    let mut a = small_train_args(dir.path(), "run", "100000");
    // Short episodes (25 control steps) end within every few iterations: the return and length
    // charts get points too.
    a.extend(["--set".into(), "run.checkpoint_every=3".into(), "--set".into(), "env.episode_length_s=0.5".into()]);
    let mut p = Proc::start(dir.path(), "train", &args(&a));
    wait_for(LONG, || (iterations(&run_dir) >= 8).then_some(())).expect("8 iterations");
    // Kill the learner: its events after its last checkpoint (every 3 iterations) are orphans.
    signal(processes(&run_dir)["learner"].0, libc::SIGKILL);
    assert!(!p.wait(LONG).expect("the run stops").success());
    let logged = iterations(&run_dir);
    let out = run(&["train", "--resume", run_dir.to_str().unwrap(), "--iterations", &(logged + 3).to_string()], LONG);
    assert!(out.status.success(), "resume: {}", String::from_utf8_lossy(&out.stderr));
    let files = std::fs::read_dir(run_dir.join("tb")).unwrap().filter(|e| e.as_ref().unwrap().path().is_file()).count();
    assert_eq!(files, 2, "one event file per launch");
    assert_matches_metrics(&run_dir, "after the resume");
}
