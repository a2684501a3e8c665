//! The live progress display of long commands.
//!
//! On a terminal: an indicatif bar with the latest figures. Elsewhere (CI, a log file): one
//! plain line every [`PLAIN_EVERY`], so logs stay readable.

use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use shared::ipc::payload::IterationMetrics;

/// Interval between plain progress lines when stderr is not a terminal.
const PLAIN_EVERY: Duration = Duration::from_secs(10);

/// Progress of a training run.
pub struct Progress {
    bar: Option<ProgressBar>,
    plain: bool,
    last_plain: Instant,
}

impl Progress {
    /// A display for `total` iterations; `quiet` shows nothing.
    pub fn new(total: u64, quiet: bool) -> Self {
        use std::io::IsTerminal;
        let tty = std::io::stderr().is_terminal();
        let bar = (!quiet && tty).then(|| {
            let b = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr_with_hz(4));
            b.set_style(
                ProgressStyle::with_template("{elapsed_precise} [{bar:30}] it {pos}/{len} {msg}")
                    .expect("valid template")
                    .progress_chars("=> "),
            );
            b
        });
        Self { bar, plain: !quiet && !tty, last_plain: Instant::now() - PLAIN_EVERY }
    }

    /// Shows one iteration's metrics.
    pub fn update(&mut self, m: &IterationMetrics) {
        let line = describe(m);
        if let Some(b) = &self.bar {
            b.set_position(m.iteration);
            b.set_message(line);
        } else if self.plain && self.last_plain.elapsed() >= PLAIN_EVERY {
            self.last_plain = Instant::now();
            eprintln!("it {} {line}", m.iteration);
        }
    }

    /// Removes the bar.
    pub fn finish(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish();
        }
    }
}

fn pct(x: f32) -> String {
    if x.is_finite() {
        format!("{:.0}%", 100.0 * x)
    } else {
        "–".into()
    }
}

/// One line: throughput, lag, return, success and lift rate, the critic's explained variance
/// and the update's KL.
pub fn describe(m: &IterationMetrics) -> String {
    let ret = if m.mean_return.is_finite() { format!("{:.2}", m.mean_return) } else { "–".into() };
    format!(
        "| {:.1}k steps/s{} | {:.2}M steps | lag {:.1} ({:.0}–{:.0}) | return {ret} | success {} | lift {} | EV {} | KL {}{}",
        m.env_steps_per_s / 1e3,
        if m.bound_env_steps_per_s.is_finite() && m.bound_env_steps_per_s > 0.0 {
            format!(" ({:.0}% of {:.1}k)", 100.0 * m.env_steps_per_s / m.bound_env_steps_per_s, m.bound_env_steps_per_s / 1e3)
        } else {
            String::new()
        },
        m.env_steps as f64 / 1e6,
        m.lag_mean,
        m.lag_min,
        m.lag_max,
        pct(m.success_rate),
        pct(m.lift_rate),
        if m.explained_variance.is_finite() { format!("{:.2}", m.explained_variance) } else { "–".into() },
        if m.update_kl.is_finite() { format!("{:.3}", m.update_kl) } else { "–".into() },
        if m.lost_segments + m.dropped_segments > 0 {
            format!(" | lost {} dropped {}", m.lost_segments, m.dropped_segments)
        } else {
            String::new()
        }
    )
}

/// Progress of a step-counted offline job (`pretrain`, `augment train`) on stderr: a bar on a
/// terminal, a plain line every 10 s otherwise.
pub struct StepLine {
    bar: Option<indicatif::ProgressBar>,
    plain: bool,
    last: Instant,
    total: u64,
}

impl StepLine {
    /// A display for `total` steps; `quiet` shows nothing.
    pub fn new(total: u64, quiet: bool) -> Self {
        let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
        let bar = (!quiet && tty).then(|| {
            let b = indicatif::ProgressBar::with_draw_target(Some(total), indicatif::ProgressDrawTarget::stderr_with_hz(4));
            b.set_style(
                indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:25}] step {pos}/{len} {msg}")
                    .expect("valid template")
                    .progress_chars("=> "),
            );
            b
        });
        Self { bar, plain: !quiet && !tty, last: Instant::now() - Duration::from_secs(10), total }
    }

    /// Shows step `step` with `msg`.
    pub fn update(&mut self, step: u64, msg: &str) {
        if let Some(b) = &self.bar {
            b.set_position(step);
            b.set_message(msg.to_string());
        } else if self.plain && (self.last.elapsed() >= Duration::from_secs(10) || step == self.total) {
            self.last = Instant::now();
            eprintln!("step {step}/{} {msg}", self.total);
        }
    }

    /// Ends the bar.
    pub fn finish(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish();
        }
    }
}
