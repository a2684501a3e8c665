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
    "train/episodes",
    "train/mean_return",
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
];

/// One row; fields follow [`COLUMNS`].
#[derive(Clone, Debug, Default)]
#[allow(missing_docs)]
pub struct Row {
    pub iteration: u64,
    pub env_steps: u64,
    pub wall_s: f64,
    pub env_steps_per_s: f64,
    pub collect_s: f64,
    pub update_s: f64,
    pub episodes: u64,
    pub mean_return: f64,
    pub success_rate: f64,
    pub lift_rate: f64,
    pub lag_min: f64,
    pub lag_mean: f64,
    pub lag_max: f64,
    pub lost_segments: u64,
    pub dropped_segments: u64,
    pub segments: u64,
    pub loss_policy: f64,
    pub loss_value: f64,
    pub loss_entropy: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub explained_variance: f64,
    pub lr_actor: f64,
    pub lr_critic: f64,
    pub policy_version: u64,
}

impl Row {
    fn values(&self) -> [String; 25] {
        let f = |x: f64| if x.is_finite() { format!("{x:.6}") } else { String::new() };
        [
            self.iteration.to_string(),
            self.env_steps.to_string(),
            format!("{:.3}", self.wall_s),
            format!("{:.1}", self.env_steps_per_s),
            format!("{:.4}", self.collect_s),
            format!("{:.4}", self.update_s),
            self.episodes.to_string(),
            f(self.mean_return),
            f(self.success_rate),
            f(self.lift_rate),
            f(self.lag_min),
            f(self.lag_mean),
            f(self.lag_max),
            self.lost_segments.to_string(),
            self.dropped_segments.to_string(),
            self.segments.to_string(),
            f(self.loss_policy),
            f(self.loss_value),
            f(self.loss_entropy),
            f(self.approx_kl),
            f(self.clip_fraction),
            f(self.explained_variance),
            format!("{:.4e}", self.lr_actor),
            format!("{:.4e}", self.lr_critic),
            self.policy_version.to_string(),
        ]
    }
}

/// Appends rows to a metrics CSV, flushing each one (a killed run keeps every finished row).
pub struct MetricsCsv {
    out: BufWriter<File>,
    path: PathBuf,
}

impl MetricsCsv {
    /// Opens `path` for appending, writing the header if the file is new or empty.
    pub fn open(path: &Path) -> std::io::Result<Self> {
        let fresh = std::fs::metadata(path).map(|m| m.len() == 0).unwrap_or(true);
        let file = OpenOptions::new().create(true).append(true).open(path)?;
        let mut out = BufWriter::new(file);
        if fresh {
            writeln!(out, "{}", COLUMNS.join(","))?;
            out.flush()?;
        }
        Ok(Self { out, path: path.to_path_buf() })
    }

    /// Appends one row.
    pub fn write(&mut self, row: &Row) -> std::io::Result<()> {
        writeln!(self.out, "{}", row.values().join(","))?;
        self.out.flush()
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
