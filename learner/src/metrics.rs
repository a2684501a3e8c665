//! The metrics CSV: one row per iteration, namespaced columns (`train/`, `perf/`, `loss/`,
//! `lag/`), appended across `--resume`.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Column names, in order.
pub const COLUMNS: &[&str] = &[
    "iteration",
    "env_steps",
    "wall_s",
    "perf/env_steps_per_s",
    "perf/collect_s",
    "perf/update_s",
    "perf/sim_s",
    "perf/wait_s",
    "perf/infer_s",
    "perf/transport_s",
    "data/payload_copied_bytes",
    "train/episodes",
    "train/mean_return",
    "train/step_reward",
    "train/success_rate",
    "train/lift_rate",
    "lag/min",
    "lag/mean",
    "lag/max",
    "data/lost_segments",
    "data/dropped_segments",
    "data/segments",
    "loss/policy",
    "loss/value",
    "loss/entropy",
    "loss/approx_kl",
    "loss/clip_fraction",
    "loss/explained_variance",
    "lr/actor",
    "lr/critic",
    "policy_version",
    "loss/value_rel",
    "critic/return_abs_mean",
    "critic/value_abs_mean",
    "ratio/first_mean",
    "ratio/first_max_abs_log",
    "loss/update_kl",
    "loss/grad_norm",
    "train/raise_rate",
    "data/learner_copied_bytes",
    "perf/worker_cpu_s",
    "perf/actor_cpu_s",
    "perf/learner_cpu_s",
    "perf/bound_env_steps_per_s",
    "perf/of_bound",
    "train/mean_length",
    "policy/std_mean",
    "reward/reach",
    "reward/lift",
    "reward/goal",
    "reward/precise",
    "reward/action_rate",
    "reward/joint_vel",
    "loss/kl_prior",
];

/// TensorBoard tags of the reward terms, in [`REWARD_TERMS`] order.
///
/// [`REWARD_TERMS`]: shared::layout::REWARD_TERMS
const REWARD_TAGS: [&str; shared::layout::REWARD_TERMS.len()] =
    ["Reward/reach", "Reward/lift", "Reward/goal", "Reward/precise", "Reward/action_rate", "Reward/joint_vel"];

/// Time spent in each pipeline stage by the processes that produced an iteration's data,
/// summed over all its chunks (seconds of process time, so with W workers the physics sum can
/// exceed the wall time), from the timestamps in the sample headers.
#[derive(Clone, Copy, Debug, Default)]
pub struct StageSums {
    /// Workers stepping physics (apply actions, step, observe, reward, reset).
    pub sim_s: f64,
    /// Workers waiting for action samples (transport + the actor's queue + inference).
    pub wait_s: f64,
    /// The actor's inference.
    pub infer_s: f64,
    /// Both transport legs: worker send → actor receive, actor send → worker receive
    /// (including the wake-ups).
    pub transport_s: f64,
    /// Payload bytes the producers copied into their samples from memory of their own (the
    /// workers' observation parts and per-env scalars, the actor's actions, log π and V).
    pub payload_copied_bytes: u64,
    /// CPU seconds the worker processes used producing the data (all their threads: physics
    /// and the per-chunk transport work), from the step headers' `cpu_ns`.
    pub worker_cpu_s: f64,
    /// CPU seconds the actor used for the data's action samples (inference and the work in
    /// between), from the action headers' `cpu_ns`.
    pub actor_cpu_s: f64,
}

/// One row; fields follow [`COLUMNS`].
#[derive(Clone, Debug, Default)]
#[allow(missing_docs)]
pub struct Row {
    pub iteration: u64,
    pub env_steps: u64,
    /// Wall-clock seconds of training so far, continued across `--resume`.
    pub wall_s: f64,
    pub env_steps_per_s: f64,
    pub collect_s: f64,
    pub update_s: f64,
    pub stages: StageSums,
    pub episodes: u64,
    pub mean_return: f64,
    /// Mean length of the episodes in the window, control steps.
    pub mean_length: f64,
    pub step_reward: f64,
    /// Each weighted reward term (`scale · weight · term`) per control step of this
    /// iteration's data, undiscounted, in `REWARD_TERMS` order: they add up to the
    /// undiscounted step reward.
    pub reward_terms: [f64; shared::layout::REWARD_TERMS.len()],
    pub success_rate: f64,
    pub lift_rate: f64,
    pub lag_min: f64,
    pub lag_mean: f64,
    pub lag_max: f64,
    pub lost_segments: u64,
    pub dropped_segments: u64,
    pub segments: u64,
    /// The update's losses, rates and critic/ratio diagnostics.
    pub update: crate::ppo::UpdateStats,
    pub policy_version: u64,
    pub raise_rate: f64,
    /// The learner process's CPU seconds over the iteration (collect, update, publish, log).
    pub learner_cpu_s: f64,
    /// Cores available to the run (the bound's numerator).
    pub cores: usize,
    /// Env steps in this iteration's data.
    pub iteration_env_steps: u64,
}

impl Row {
    /// Env-steps/s the machine would reach if its cores were busy all the time with this
    /// iteration's work: `cores × env steps / (worker + actor + learner CPU seconds)`. The CPU
    /// times are the stages' own costs (a stage that shares a core takes longer on the clock,
    /// not in CPU), so this is the bound the stages' standalone costs imply, and
    /// `env_steps_per_s / bound` is how much of the machine the pipeline keeps busy.
    pub fn bound_env_steps_per_s(&self) -> f64 {
        let cpu = self.stages.worker_cpu_s + self.stages.actor_cpu_s + self.learner_cpu_s;
        if cpu > 0.0 {
            self.cores as f64 * self.iteration_env_steps as f64 / cpu
        } else {
            f64::NAN
        }
    }

    /// The share of [`bound_env_steps_per_s`](Self::bound_env_steps_per_s) reached.
    pub fn of_bound(&self) -> f64 {
        self.env_steps_per_s / self.bound_env_steps_per_s()
    }

    fn values(&self) -> [String; 54] {
        let f = |x: f64| if x.is_finite() { format!("{x:.6}") } else { String::new() };
        // The penalty terms are small (1e-5 per step): 7 significant digits, not 6 decimals.
        let e = |x: f64| if x.is_finite() { format!("{x:.6e}") } else { String::new() };
        let e4 = |x: f64| if x.is_finite() { format!("{x:.4e}") } else { String::new() };
        let u = &self.update;
        [
            self.iteration.to_string(),
            self.env_steps.to_string(),
            format!("{:.3}", self.wall_s),
            format!("{:.1}", self.env_steps_per_s),
            format!("{:.4}", self.collect_s),
            format!("{:.4}", self.update_s),
            format!("{:.6}", self.stages.sim_s),
            format!("{:.6}", self.stages.wait_s),
            format!("{:.6}", self.stages.infer_s),
            format!("{:.6}", self.stages.transport_s),
            self.stages.payload_copied_bytes.to_string(),
            self.episodes.to_string(),
            f(self.mean_return),
            f(self.step_reward),
            f(self.success_rate),
            f(self.lift_rate),
            f(self.lag_min),
            f(self.lag_mean),
            f(self.lag_max),
            self.lost_segments.to_string(),
            self.dropped_segments.to_string(),
            self.segments.to_string(),
            f(u.policy_loss),
            f(u.value_loss),
            f(u.entropy),
            f(u.approx_kl),
            f(u.clip_fraction),
            f(u.explained_variance),
            e4(u.actor_lr),
            e4(u.critic_lr),
            self.policy_version.to_string(),
            f(u.value_loss_rel),
            f(u.return_abs_mean),
            f(u.value_abs_mean),
            f(u.first_ratio_mean),
            f(u.first_max_abs_log_ratio),
            f(u.update_kl),
            f(u.grad_norm),
            f(self.raise_rate),
            u.rollout_bytes_copied.to_string(),
            format!("{:.6}", self.stages.worker_cpu_s),
            format!("{:.6}", self.stages.actor_cpu_s),
            format!("{:.6}", self.learner_cpu_s),
            f(self.bound_env_steps_per_s()),
            f(self.of_bound()),
            f(self.mean_length),
            f(u.policy_std_mean),
            e(self.reward_terms[0]),
            e(self.reward_terms[1]),
            e(self.reward_terms[2]),
            e(self.reward_terms[3]),
            e(self.reward_terms[4]),
            e(self.reward_terms[5]),
            f(u.kl_prior),
        ]
    }

    /// The row as TensorBoard scalars: rsl_rl's tags (so its users' dashboards carry over),
    /// then ours. rsl_rl's `Train/mean_reward` is the mean episode return; its `/time`
    /// variants are the same values against whole seconds of wall-clock, which
    /// [`tensorboard_time_scalars`](Self::tensorboard_time_scalars) gives.
    pub fn tensorboard_scalars(&self) -> Vec<(&'static str, f64)> {
        let u = &self.update;
        let mut v = vec![
            ("Loss/value_function", u.value_loss),
            ("Loss/surrogate", u.policy_loss),
            ("Loss/entropy", u.entropy),
            ("Loss/learning_rate", u.actor_lr),
            ("Policy/mean_noise_std", u.policy_std_mean),
            ("Perf/total_fps", self.env_steps_per_s),
            ("Perf/collection time", self.collect_s),
            ("Perf/learning_time", self.update_s),
            ("Train/mean_reward", self.mean_return),
            ("Train/mean_episode_length", self.mean_length),
            ("Metrics/success", self.success_rate),
            ("Metrics/lift", self.lift_rate),
            ("Metrics/raise", self.raise_rate),
            ("Metrics/step_reward", self.step_reward),
            ("Loss/approx_kl", u.approx_kl),
            ("Loss/clip_fraction", u.clip_fraction),
            ("Loss/update_kl", u.update_kl),
            ("Loss/critic_learning_rate", u.critic_lr),
            ("Critic/explained_variance", u.explained_variance),
            ("Critic/value_loss_rel", u.value_loss_rel),
            ("Policy/lag_mean", self.lag_mean),
            ("Policy/lag_max", self.lag_max),
            ("Perf/of_bound", self.of_bound()),
            ("Data/lost_segments", self.lost_segments as f64),
            ("Data/dropped_segments", self.dropped_segments as f64),
        ];
        v.extend(REWARD_TAGS.into_iter().zip(self.reward_terms));
        v
    }

    /// rsl_rl's `Train/mean_reward/time` and `Train/mean_episode_length/time`, to be written at
    /// step = whole seconds since the run started.
    pub fn tensorboard_time_scalars(&self) -> [(&'static str, f64); 2] {
        [("Train/mean_reward/time", self.mean_return), ("Train/mean_episode_length/time", self.mean_length)]
    }
}

/// An append-only CSV file, flushed after every row (a killed run keeps every finished row).
pub struct CsvLog {
    out: BufWriter<File>,
    path: PathBuf,
}

impl CsvLog {
    /// Opens `path` for appending, writing `columns` as the header if the file is new or empty.
    pub fn open(path: &Path, columns: &[&str]) -> std::io::Result<Self> {
        let fresh = std::fs::metadata(path).map(|m| m.len() == 0).unwrap_or(true);
        let file = OpenOptions::new().create(true).append(true).open(path)?;
        let mut out = BufWriter::new(file);
        if fresh {
            writeln!(out, "{}", columns.join(","))?;
            out.flush()?;
        }
        Ok(Self { out, path: path.to_path_buf() })
    }

    /// Appends one row of already formatted values.
    pub fn write_row<S: AsRef<str>>(&mut self, values: &[S]) -> std::io::Result<()> {
        for (i, v) in values.iter().enumerate() {
            if i > 0 {
                self.out.write_all(b",")?;
            }
            self.out.write_all(v.as_ref().as_bytes())?;
        }
        self.out.write_all(b"\n")?;
        self.out.flush()
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Keeps the rows of the CSV at `path` whose `column` passes `keep`, dropping the others and
/// a torn last row (one without its newline: a write cut short by a crash or a full disk);
/// rewrites the file atomically if anything was dropped and returns how many rows were. A
/// missing file is left alone.
///
/// A resumed run calls this on its logs: rows written after the checkpoint it resumes from
/// describe updates that were lost with the process, and the resumed run writes those
/// iterations again, so the logs' iterations never go backwards.
pub fn keep_rows(path: &Path, column: &str, keep: impl Fn(u64) -> bool) -> std::io::Result<usize> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(e),
    };
    let mut lines = text.split_inclusive('\n');
    let Some(header) = lines.next() else { return Ok(0) };
    let col = header
        .trim_end()
        .split(',')
        .position(|c| c == column)
        .ok_or_else(|| std::io::Error::new(std::io::ErrorKind::InvalidData, format!("{}: no `{column}` column", path.display())))?;
    let mut kept = header.to_string();
    let mut dropped = 0;
    for line in lines {
        let whole = line.ends_with('\n');
        let value = line.trim_end().split(',').nth(col).and_then(|v| v.parse::<u64>().ok());
        if whole && value.is_some_and(&keep) {
            kept.push_str(line);
        } else {
            dropped += 1;
        }
    }
    if dropped > 0 {
        shared::fsutil::write_atomic(path, kept.as_bytes())?;
    }
    Ok(dropped)
}

/// The metrics CSV.
pub struct MetricsCsv(CsvLog);

impl MetricsCsv {
    /// Opens (appends to) the metrics CSV at `path`.
    pub fn open(path: &Path) -> std::io::Result<Self> {
        CsvLog::open(path, COLUMNS).map(Self)
    }

    /// Appends one row.
    pub fn write(&mut self, row: &Row) -> std::io::Result<()> {
        self.0.write_row(&row.values())
    }

    /// The file.
    pub fn path(&self) -> &Path {
        self.0.path()
    }
}

/// Columns of `segments.csv`.
pub const SEGMENT_COLUMNS: &[&str] =
    &["iteration", "worker", "incarnation", "segment", "first_seq", "last_seq", "min_version", "max_version", "fate", "learner_start"];

/// What became of a segment.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fate {
    /// Trained on.
    Trained,
    /// Older than the iteration being collected (a restarted worker re-collected it).
    Stale,
    /// Produced by a policy older than the lag bound allows.
    TooOld,
    /// The worker died before finishing it.
    Lost,
}

impl Fate {
    fn as_str(self) -> &'static str {
        match self {
            Fate::Trained => "trained",
            Fate::Stale => "stale",
            Fate::TooOld => "too_old",
            Fate::Lost => "lost",
        }
    }
}

/// One row of `segments.csv`.
#[derive(Clone, Copy, Debug, Default)]
#[allow(missing_docs)]
pub struct SegmentRow {
    pub iteration: u64,
    pub worker: usize,
    pub incarnation: u32,
    pub segment: u64,
    pub first_seq: Option<u64>,
    pub last_seq: Option<u64>,
    pub versions: Option<(u64, u64)>,
}

/// The segments CSV.
pub struct SegmentLog {
    csv: CsvLog,
    learner_start: u64,
}

impl SegmentLog {
    /// Opens (appends to) the segment log at `path` for a learner that started at iteration
    /// `learner_start` (0, or the checkpoint it resumed from). Every row carries it: worker
    /// incarnations count from 0 again in every launch, and with it (learner_start, worker,
    /// incarnation) names one worker process across `--resume`s.
    pub fn open(path: &Path, learner_start: u64) -> std::io::Result<Self> {
        CsvLog::open(path, SEGMENT_COLUMNS).map(|csv| Self { csv, learner_start })
    }

    /// Appends one row.
    pub fn write(&mut self, r: &SegmentRow, fate: Fate) -> std::io::Result<()> {
        let opt = |v: Option<u64>| v.map(|x| x.to_string()).unwrap_or_default();
        self.csv.write_row(&[
            r.iteration.to_string(),
            r.worker.to_string(),
            r.incarnation.to_string(),
            r.segment.to_string(),
            opt(r.first_seq),
            opt(r.last_seq),
            opt(r.versions.map(|v| v.0)),
            opt(r.versions.map(|v| v.1)),
            fate.as_str().to_string(),
            self.learner_start.to_string(),
        ])
    }

    /// The file.
    pub fn path(&self) -> &Path {
        self.csv.path()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An external learner names the update columns it reports by their CSV names: every name
    /// `UpdateStats::set` knows is a column, and setting it lands in that column.
    #[test]
    fn update_stats_columns_are_the_csv_columns() {
        for (i, name) in crate::ppo::UpdateStats::COLUMNS.iter().enumerate() {
            let mut u = crate::ppo::UpdateStats::not_measured();
            assert!(u.set(name, 1000.0 + i as f64), "{name}");
            let row = Row { update: u, ..Default::default() };
            let col = COLUMNS.iter().position(|c| c == name).unwrap_or_else(|| panic!("{name} is not a CSV column"));
            let cell = &row.values()[col];
            assert!(cell.parse::<f64>().is_ok_and(|v| v == 1000.0 + i as f64), "{name}: {cell}");
        }
        assert!(!crate::ppo::UpdateStats::not_measured().set("loss/nope", 1.0));
    }

    #[test]
    fn keep_rows_drops_rows_after_the_checkpoint_and_a_torn_last_row() {
        let dir = std::env::temp_dir().join(format!("liftrl-keep-rows-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("m.csv");
        std::fs::write(&path, "a,iteration\nx,1\ny,2\nz,3\nw,4").unwrap();
        assert_eq!(keep_rows(&path, "iteration", |i| i <= 2).unwrap(), 2);
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "a,iteration\nx,1\ny,2\n");
        // Nothing to drop: the file is left as it is.
        assert_eq!(keep_rows(&path, "iteration", |i| i <= 2).unwrap(), 0);
        // A torn row is dropped even if its value would pass.
        std::fs::write(&path, "a,iteration\nx,1\ny,2").unwrap();
        assert_eq!(keep_rows(&path, "iteration", |_| true).unwrap(), 1);
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "a,iteration\nx,1\n");
        assert!(keep_rows(&path, "nosuch", |_| true).unwrap_err().to_string().contains("nosuch"));
        assert_eq!(keep_rows(&dir.join("missing.csv"), "iteration", |_| true).unwrap(), 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn reward_term_columns_and_tags_follow_the_shared_term_order() {
        for (i, name) in shared::layout::REWARD_TERMS.iter().enumerate() {
            assert_eq!(REWARD_TAGS[i], format!("Reward/{name}"));
            let col = COLUMNS.iter().position(|c| *c == format!("reward/{name}")).unwrap();
            let row = Row { reward_terms: std::array::from_fn(|j| if j == i { -1.5e-5 } else { 0.0 }), ..Default::default() };
            assert_eq!(row.values()[col], "-1.500000e-5", "{name}");
            assert!(row.tensorboard_scalars().contains(&(REWARD_TAGS[i], -1.5e-5)));
        }
    }

    #[test]
    fn rows_have_one_value_per_column_and_the_header_is_written_once() {
        assert_eq!(Row::default().values().len(), COLUMNS.len());
        let path = std::env::temp_dir().join(format!("liftrl-metrics-{}.csv", std::process::id()));
        let _ = std::fs::remove_file(&path);
        MetricsCsv::open(&path).unwrap().write(&Row { iteration: 1, ..Default::default() }).unwrap();
        MetricsCsv::open(&path).unwrap().write(&Row { iteration: 2, mean_return: f64::NAN, ..Default::default() }).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3);
        assert!(lines[0].starts_with("iteration,env_steps"));
        assert!(lines[2].starts_with("2,"));
        assert_eq!(lines[2].split(',').count(), COLUMNS.len());
        std::fs::remove_file(&path).unwrap();
    }
}
