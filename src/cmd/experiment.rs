//! `liftrl experiment table1|table2|chunks|all`: seed 1's comparisons on a CPU budget, as a
//! documented sequence of ordinary `liftrl` commands.
//!
//! Each step runs this same binary as a child process (`demos`, `pretrain`, `eval --json`,
//! `train`), exactly as a user would type it; its command line, wall-clock and the machine's
//! load are recorded in `<out>/steps/<name>.json` (stdout kept there too, stderr in
//! `<out>/logs/<name>.log`). A step whose output already exists is not run again (its recorded
//! figures are reused), so an interrupted experiment continues where it stopped; `--force`
//! reruns everything. The results go to markdown tables (`table1.md`, `table2.md`,
//! `chunks.md`, all of them in `results.md`) that list every command with its wall-clock, and to
//! PNG learning curves.
//!
//! - **table2** — offline success after pretraining: demos → BC and ArCHer (with periodic
//!   small evaluations for the curves) → `eval` of each, sampled and mean action, plus the
//!   expert and the untrained model for reference.
//! - **table1** — PPO from scratch vs BC → PPO vs ArCHer → PPO (seed 1's rates, `--preset
//!   seed1`; the pretrained starts freeze the actor for `--freeze` iterations, then ramp its
//!   rate over `--ramp`): the first iteration at which the training success rate (rolling mean
//!   over the last 100 episodes, sampled actions) reaches `--threshold`, then an `eval` of each
//!   final checkpoint.
//! - **chunks** — the chunk length k ∈ `--chunks`: PPO from scratch for `--chunk-iterations`
//!   iterations each (return, lift and success curves), and ArCHer pretrained offline at each k
//!   (offline success).

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{bail, ensure, Context};
use plotters::style::RGBColor;
use serde::{Deserialize, Serialize};

use super::eval::loadavg;
use crate::viz::chart::{line_chart, Csv};

/// Run seed 1's comparisons (Table 1, Table 2, chunk length) and write tables and curves.
#[derive(clap::Args, Debug)]
#[command(after_help = AFTER_HELP)]
pub struct Args {
    /// Which comparison.
    #[arg(value_enum)]
    pub which: Which,
    /// Folder for everything the experiment writes.
    #[arg(long, default_value = "experiments", value_name = "DIR")]
    pub out: PathBuf,
    /// Demonstrations to generate.
    #[arg(long, default_value_t = 10_000)]
    pub demos: u64,
    /// Longest demonstration (control steps).
    #[arg(long, default_value_t = 40)]
    pub horizon: u32,
    /// Expert action noise of the demonstrations.
    #[arg(long, default_value_t = 0.05)]
    pub noise: f32,
    /// Offline gradient steps (seed 1: 12,000).
    #[arg(long, default_value_t = 12_000)]
    pub pretrain_steps: u64,
    /// Offline minibatch.
    #[arg(long, default_value_t = 256)]
    pub batch: usize,
    /// Offline learning rate of the policy path (seed 1: 6e-5).
    #[arg(long, default_value_t = 6e-5)]
    pub lr: f32,
    /// Envs of the offline evaluations (Table 2; seed 1: 1000).
    #[arg(long, default_value_t = 1000)]
    pub eval_envs: usize,
    /// Episodes per env of the offline evaluations (seed 1: 5).
    #[arg(long, default_value_t = 5)]
    pub eval_episodes: usize,
    /// Envs of the periodic evaluations during pretraining (the offline curves; 1 episode
    /// each, every 1/6 of the steps).
    #[arg(long, default_value_t = 64)]
    pub curve_envs: usize,
    /// Envs of the smaller evaluations (final PPO checkpoints, chunk study).
    #[arg(long, default_value_t = 200)]
    pub small_eval_envs: usize,
    /// PPO iterations of the pretrained starts (Table 1; seed 1: 5,000).
    #[arg(long, default_value_t = 400)]
    pub iterations: u64,
    /// PPO iterations of the start from scratch [default: 1.5 × --iterations, so that scratch
    /// gets at least 1.5× the env steps of the pretrained starts].
    #[arg(long)]
    pub scratch_iterations: Option<u64>,
    /// Success rate that counts as reached (Table 1; seed 1: 0.9); 50 % is reported as well.
    #[arg(long, default_value_t = 0.9)]
    pub threshold: f64,
    /// Iterations the pretrained actor stays frozen (seed 1: 100 of its iterations; the `seed1`
    /// preset's 25 of ours, which are 4× larger, span the same 0.6 M env steps as 100 did at
    /// 6,144 per iteration).
    #[arg(long, default_value_t = 25)]
    pub freeze: u64,
    /// Iterations over which its learning rate then ramps to the target.
    #[arg(long, default_value_t = 25)]
    pub ramp: u64,
    /// Simworker processes of the PPO runs.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Envs per simworker of the PPO runs.
    #[arg(long, default_value_t = 128)]
    pub envs: usize,
    /// Chunk lengths of the chunk study.
    #[arg(long, value_delimiter = ',', default_value = "1,4,8")]
    pub chunks: Vec<usize>,
    /// PPO iterations per chunk length (chunk study).
    #[arg(long, default_value_t = 400)]
    pub chunk_iterations: u64,
    /// Override a config value in every `pretrain` and `train` step (and, for `env.*` keys, in
    /// every `eval`), e.g. `--set model.log_std_min=-3` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Master seed of every step.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// augment: real demonstrations of the small set (the ceiling has 10×).
    #[arg(long, default_value_t = 1000)]
    pub aug_demos: u64,
    /// augment: expert action noise of its demonstrations. A noisier expert leaves the
    /// filters something to select; at 0.15 it still succeeds in 82.5 % of its episodes, at
    /// 0.3 in 13.3 %, where everything pretrained on 1,000 demonstrations stayed at 0–0.5 %
    /// success (2,000 steps, 200 envs; docs/augment.md).
    #[arg(long, default_value_t = 0.15)]
    pub aug_noise: f32,
    /// augment: seeds (each a fresh real set, generators and pretrainings).
    #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
    pub aug_seeds: Vec<u64>,
    /// augment: the conditions to run, a subset of nogen, jitter, flow, diffusion,
    /// diffusion_vg, ceiling, in table order (the ArCHer of the real set, the VG critic, is
    /// trained in any case).
    #[arg(long, value_delimiter = ',', default_value = "nogen,jitter,flow,diffusion,diffusion_vg,ceiling")]
    pub aug_conditions: Vec<String>,
    /// augment: synthetic control steps per real one (ratio 1 with 12,000 pretraining steps is
    /// the run where Diffusion + VG beat No-Gen, docs/results/augment-long.md; ratio 9 hurt at
    /// 3,000 steps, docs/results/augment.md, and has not been run at 12,000).
    #[arg(long, default_value_t = 1.0)]
    pub aug_ratio: f64,
    /// augment: the jitter control's noise (per-dimension standard deviations).
    #[arg(long, default_value_t = 0.05)]
    pub aug_jitter: f32,
    /// augment: the fraction value guidance keeps.
    #[arg(long, default_value_t = 0.5)]
    pub aug_vg_keep: f64,
    /// augment: generator training steps (those of docs/results/augment-long.md).
    #[arg(long, default_value_t = 20_000)]
    pub gen_steps: u64,
    /// augment: RealNVP's training steps (default: `--gen-steps`). The flow trains ~5× slower
    /// per step than the diffusion model here (docs/results/augment.md).
    #[arg(long)]
    pub flow_steps: Option<u64>,
    /// augment: PPO iterations of each fine-tuning run (0: the offline table only).
    #[arg(long, default_value_t = 0)]
    pub online_iterations: u64,
    /// augment: β of the KL-to-prior fine-tuning runs.
    #[arg(long, default_value_t = 0.05)]
    pub kl_prior_coef: f32,
    /// Rerun steps whose outputs exist.
    #[arg(long)]
    pub force: bool,
}

const AFTER_HELP: &str = "\
Every step is an ordinary liftrl command (printed, and listed with its wall-clock in the tables);
steps whose outputs exist are reused, so an interrupted experiment continues; a step recorded
with other arguments (another budget or seed) is refused, not reused: use another --out or --force.
Budgets are flags: the defaults take a few hours on a 2-core machine (docs/offline.md has
measured times).

Examples:
  liftrl experiment table2 --out experiments
  liftrl experiment table1 --out experiments --iterations 400 --threshold 0.9
  liftrl experiment chunks --out experiments --chunks 1,4,8 --chunk-iterations 400
  liftrl experiment all --out /tmp/quick --demos 500 --pretrain-steps 300 --eval-envs 16 \\
      --eval-episodes 1 --iterations 20 --chunk-iterations 10 --envs 16
  liftrl experiment augment --out experiments/augment --pretrain-steps 3000 --small-eval-envs 200
  liftrl experiment augment --out experiments/augment --online-iterations 200";

/// The comparison to run.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Which {
    /// Iterations to a success threshold: PPO from scratch vs BC → PPO vs ArCHer → PPO.
    Table1,
    /// Offline success of BC vs ArCHer, sampled vs mean action.
    Table2,
    /// Chunk length 1/4/8.
    Chunks,
    /// All three of seed 1.
    All,
    /// Seed 2: generative augmentation of a small noisy set (No-Gen, jitter, RealNVP,
    /// Diffusion, Diffusion + VG, 10× real), offline BC-NLL and ArCHer; optionally ArCHer → PPO
    /// with PET and KL-to-prior (`--online-iterations`).
    Augment,
}

/// What a step did (saved in `steps/<name>.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(super) struct StepRecord {
    pub(super) name: String,
    pub(super) command: String,
    pub(super) wall_s: f64,
    pub(super) load_start: Option<f64>,
    pub(super) load_end: Option<f64>,
    pub(super) stdout: String,
    /// The arguments with the output folder written `<out>` (what a rerun compares; absent in
    /// records made before it was kept).
    #[serde(default)]
    pub(super) args: Option<Vec<String>>,
}

/// Runs the steps and remembers them.
pub(super) struct Runner {
    exe: PathBuf,
    dir: PathBuf,
    force: bool,
    /// `--set` overrides of `env.*` keys, passed to every `eval`.
    env_sets: Vec<String>,
    pub(super) done: Vec<StepRecord>,
}

/// Shell-quotes an argument for display.
fn quote(a: &str) -> String {
    if a.chars().all(|c| c.is_ascii_alphanumeric() || "-_./=,:".contains(c)) {
        a.to_string()
    } else {
        format!("'{}'", a.replace('\'', "'\\''"))
    }
}

impl Runner {
    fn new(dir: &Path, force: bool, sets: &[String]) -> anyhow::Result<Self> {
        for sub in ["steps", "logs", "runs"] {
            std::fs::create_dir_all(dir.join(sub)).with_context(|| format!("cannot create {}", dir.join(sub).display()))?;
        }
        let env_sets = sets.iter().filter(|s| s.trim_start().starts_with("env.")).cloned().collect();
        Ok(Self {
            exe: std::env::current_exe().context("cannot find the liftrl executable")?,
            dir: dir.to_path_buf(),
            force,
            env_sets,
            done: Vec::new(),
        })
    }

    pub(super) fn path(&self, rel: &str) -> PathBuf {
        self.dir.join(rel)
    }

    /// `args` with the output folder written `<out>`: the same step run from another working
    /// directory, or with `--out` spelt another way, compares equal.
    fn relative_args(&self, args: &[String]) -> Vec<String> {
        let dir = self.dir.display().to_string();
        // Only whole path components: with `--out aug`, the argument `augment` stays as it is.
        let inside = |a: &String| {
            a.strip_prefix(&dir).filter(|rest| rest.is_empty() || rest.starts_with(std::path::MAIN_SEPARATOR)).map(str::to_string)
        };
        args.iter().map(|a| inside(a).map_or_else(|| a.clone(), |rest| format!("<out>{rest}"))).collect()
    }

    /// Recorded arguments with `<out>` written back as this run's output folder: what a rerun
    /// compares with its own arguments. (Comparing the expanded form also accepts records
    /// made when a bare `augment` was written `<out>ment` with `--out aug`.)
    fn expand_args(&self, rel: &[String]) -> Vec<String> {
        let dir = self.dir.display().to_string();
        rel.iter().map(|a| a.strip_prefix("<out>").map_or_else(|| a.clone(), |rest| format!("{dir}{rest}"))).collect()
    }

    /// Runs `liftrl args…` unless `output` exists (and a record of the step does), returning
    /// the record. A recorded step whose arguments differ from these (another budget, seed or
    /// flag) is refused rather than reused: its output, and every later step built on it, would
    /// describe the other settings.
    pub(super) fn step(&mut self, name: &str, args: &[String], output: &Path) -> anyhow::Result<StepRecord> {
        let record_path = self.path(&format!("steps/{name}.json"));
        let command = std::iter::once("liftrl".to_string()).chain(args.iter().map(|a| quote(a))).collect::<Vec<_>>().join(" ");
        let rel = self.relative_args(args);
        if !self.force && output.exists() {
            if let Some(r) = std::fs::read_to_string(&record_path).ok().and_then(|t| serde_json::from_str::<StepRecord>(&t).ok()) {
                if r.args.as_ref().is_some_and(|old| self.expand_args(old) != args) {
                    bail!(
                        "step {name}: {} holds the output of `{}`, not of `{command}` (the experiment's settings changed since). \
                         Use another --out, or --force to rerun every step",
                        output.display(),
                        r.command
                    );
                }
                eprintln!("liftrl experiment: {name}: reusing {} ({:.0} s when it ran)", output.display(), r.wall_s);
                self.done.push(r.clone());
                return Ok(r);
            }
        }
        let log = self.path(&format!("logs/{name}.log"));
        eprintln!("liftrl experiment: {name}: {command}  (log: {})", log.display());
        let err = std::fs::File::create(&log).with_context(|| format!("cannot create {}", log.display()))?;
        let (t0, load_start) = (Instant::now(), loadavg());
        let out = Command::new(&self.exe)
            .args(args)
            .env("IOX2_LOG_LEVEL", "Error")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(err)
            .output()
            .with_context(|| format!("cannot run {command}"))?;
        let wall_s = t0.elapsed().as_secs_f64();
        if !out.status.success() {
            let text = std::fs::read_to_string(&log).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(8).collect();
            bail!("step {name} failed ({}): {command}\n{}", out.status, tail.into_iter().rev().collect::<Vec<_>>().join("\n"));
        }
        let r = StepRecord {
            name: name.into(),
            command,
            wall_s,
            load_start,
            load_end: loadavg(),
            stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
            args: Some(rel),
        };
        shared::fsutil::write_atomic(&record_path, serde_json::to_string_pretty(&r)?.as_bytes())
            .with_context(|| format!("cannot write {}", record_path.display()))?;
        eprintln!("liftrl experiment: {name}: done in {wall_s:.0} s");
        self.done.push(r.clone());
        Ok(r)
    }

    /// `liftrl eval … --json` of a checkpoint (or `--policy expert`).
    pub(super) fn eval(
        &mut self,
        name: &str,
        policy: &[String],
        envs: usize,
        episodes: usize,
        mean: bool,
        seed: u64,
    ) -> anyhow::Result<(Eval, StepRecord)> {
        let out = self.path(&format!("steps/{name}.json"));
        let mut a: Vec<String> = vec!["eval".into()];
        a.extend(policy.iter().cloned());
        a.extend([
            "--envs".into(),
            envs.to_string(),
            "--episodes-per-env".into(),
            episodes.to_string(),
            "--seed".into(),
            seed.to_string(),
            "--json".into(),
            "--quiet".into(),
        ]);
        if mean {
            a.push("--mean-action".into());
        }
        for s in &self.env_sets {
            a.extend(["--set".into(), s.clone()]);
        }
        let r = self.step(name, &a, &out)?;
        let e: Eval = serde_json::from_str(&r.stdout).with_context(|| format!("step {name}: cannot read its JSON report"))?;
        Ok((e, r))
    }
}

/// The fields of `liftrl eval --json` the tables use.
#[derive(Clone, Debug, Deserialize)]
pub(super) struct Eval {
    pub(super) success_rate: f64,
    pub(super) ci95: [f64; 2],
    pub(super) episodes: u64,
    pub(super) threshold_m: f64,
    pub(super) lift_rate: f64,
    pub(super) mean_return: f64,
}

/// Runs `liftrl experiment`.
pub fn run(args: Args) -> anyhow::Result<()> {
    ensure!(!args.chunks.is_empty() && args.chunks.iter().all(|&k| (1..=16).contains(&k)), "--chunks must list chunk lengths in 1..=16");
    ensure!((0.0..=1.0).contains(&args.threshold), "--threshold must be a success rate in 0..=1");
    let mut r = Runner::new(&args.out, args.force, &args.set)?;
    let started = Instant::now();
    let mut sections = Vec::new();
    type Section = fn(&mut Runner, &Args) -> anyhow::Result<String>;
    if args.which == Which::Augment {
        super::experiment_augment::check(&args)?;
    }
    let plan: [(Which, &str, Section); 4] = [
        (Which::Table2, "table2", table2),
        (Which::Table1, "table1", table1),
        (Which::Chunks, "chunks", chunks),
        (Which::Augment, "augment", super::experiment_augment::augment),
    ];
    for (which, name, section) in plan {
        if args.which == which || (args.which == Which::All && which != Which::Augment) {
            let md = section(&mut r, &args)?;
            // Written as soon as the section is done: a long experiment shows its tables early.
            let p = r.path(&format!("{name}.md"));
            shared::fsutil::write_atomic(&p, md.as_bytes()).with_context(|| format!("cannot write {}", p.display()))?;
            sections.push(md);
        }
    }
    // results.md: every table written so far in this folder.
    let b = crate::provenance::build();
    let mut all = format!(
        "# liftrl experiment results\n\nMade with liftrl {} (commit {}, uncommitted changes: {}, Cargo.lock SHA-256 {}); each evaluated \
         checkpoint's own provenance is in `steps/<name>.json` (`checkpoint_provenance`).\n\n",
        b["liftrl_version"].as_str().unwrap_or("?"),
        b["git_commit"].as_str().unwrap_or("?"),
        b["git_dirty"],
        b["cargo_lock_sha256"].as_str().unwrap_or("?")
    );
    for name in ["table2", "table1", "chunks", "augment"] {
        if let Ok(t) = std::fs::read_to_string(r.path(&format!("{name}.md"))) {
            all.push_str(&t);
            all.push('\n');
        }
    }
    shared::fsutil::write_atomic(&r.path("results.md"), all.as_bytes())?;
    eprintln!("liftrl experiment: done in {:.0} s; results in {}", started.elapsed().as_secs_f64(), r.path("results.md").display());
    for md in &sections {
        println!("{md}");
    }
    Ok(())
}

/// demos → BC and ArCHer checkpoints (shared by every comparison).
fn pretrained(r: &mut Runner, a: &Args, k: usize) -> anyhow::Result<(PathBuf, PathBuf)> {
    let demos = demos(r, a)?;
    let mut out = Vec::new();
    for algo in ["bc", "archer"] {
        let tag = if k == 4 { algo.to_string() } else { format!("{algo}_k{k}") };
        if algo == "bc" && k != 4 {
            out.push(PathBuf::new());
            continue;
        }
        let ckpt = r.path(&format!("{tag}.safetensors"));
        let args = vec![
            "pretrain".into(),
            "--algo".into(),
            algo.into(),
            "--demos".into(),
            demos.display().to_string(),
            "--steps".into(),
            a.pretrain_steps.to_string(),
            "--lr".into(),
            a.lr.to_string(),
            "--batch".into(),
            a.batch.to_string(),
            "--set".into(),
            format!("model.chunk_len={k}"),
            "--seed".into(),
            a.seed.to_string(),
            "--eval-every".into(),
            (a.pretrain_steps / 6).max(1).to_string(),
            "--eval-envs".into(),
            a.curve_envs.to_string(),
            "--out".into(),
            ckpt.display().to_string(),
            "--json".into(),
            "--quiet".into(),
        ];
        let args = [args, sets(a)].concat();
        r.step(&format!("pretrain_{tag}"), &args, &ckpt)?;
        out.push(ckpt);
    }
    Ok((out[0].clone(), out[1].clone()))
}

fn demos(r: &mut Runner, a: &Args) -> anyhow::Result<PathBuf> {
    let path = r.path("demos.mcap");
    let args = vec![
        "demos".into(),
        "--episodes".into(),
        a.demos.to_string(),
        "--horizon".into(),
        a.horizon.to_string(),
        "--noise".into(),
        a.noise.to_string(),
        "--seed".into(),
        a.seed.to_string(),
        "--out".into(),
        path.display().to_string(),
        "--json".into(),
        "--quiet".into(),
    ];
    r.step("demos", &args, &path)?;
    Ok(path)
}

pub(super) fn pct(x: f64) -> String {
    format!("{:.1} %", 100.0 * x)
}

pub(super) fn with_ci(e: &Eval) -> String {
    format!("{} [{:.1}, {:.1}]", pct(e.success_rate), 100.0 * e.ci95[0], 100.0 * e.ci95[1])
}

pub(super) fn load(rec: &StepRecord) -> String {
    let f = |l: Option<f64>| l.map_or("?".into(), |l| format!("{l:.1}"));
    format!("load {}→{}", f(rec.load_start), f(rec.load_end))
}

/// The "Commands" list of a table: every step it used, with wall-clock and load.
pub(super) fn commands(recs: &[StepRecord]) -> String {
    let mut s = String::from("Commands (wall-clock on this machine, 1-minute load average at start→end):\n\n");
    let mut seen = std::collections::HashSet::new();
    for rec in recs.iter().filter(|r| seen.insert(r.name.clone())) {
        let _ = writeln!(s, "- `{}` — {:.0} s, {}", rec.command, rec.wall_s, load(rec));
    }
    s
}

fn table2(r: &mut Runner, a: &Args) -> anyhow::Result<String> {
    let first = r.done.len();
    let (bc, archer) = pretrained(r, a, 4)?;
    let untrained = r.path("untrained.safetensors");
    let demos = r.path("demos.mcap");
    r.step(
        "pretrain_untrained",
        &[
            vec![
                "pretrain".into(),
                "--algo".into(),
                "bc".into(),
                "--demos".into(),
                demos.display().to_string(),
                "--steps".into(),
                "0".into(),
                "--seed".into(),
                a.seed.to_string(),
                "--out".into(),
                untrained.display().to_string(),
                "--quiet".into(),
            ],
            sets(a),
        ]
        .concat(),
        &untrained,
    )?;
    let (ee, ep) = (a.eval_envs, a.eval_episodes);
    let seed = 1000 + a.seed;
    let mut rows = Vec::new();
    let mut evals = HashMap::new();
    for (name, ck) in [("BC", &bc), ("ArCHer", &archer), ("untrained model", &untrained)] {
        let tag = name.split(' ').next().unwrap_or(name).to_lowercase();
        let pol = vec!["--checkpoint".into(), ck.display().to_string()];
        let (s, _) = r.eval(&format!("eval_{tag}_sampled"), &pol, ee, ep, false, seed)?;
        let (m, _) = r.eval(&format!("eval_{tag}_mean"), &pol, ee, ep, true, seed)?;
        rows.push(format!(
            "| {name} | {} | {} | {} / {} | {:.0} / {:.0} |",
            with_ci(&s),
            with_ci(&m),
            pct(s.lift_rate),
            pct(m.lift_rate),
            s.mean_return,
            m.mean_return
        ));
        evals.insert(tag, (s, m));
    }
    let (x, _) = r.eval("eval_expert", &["--policy".into(), "expert".into()], ee.min(200), 1, false, seed)?;
    rows.push(format!("| scripted expert (no noise; reference) | {} | — | {} | {:.0} |", with_ci(&x), pct(x.lift_rate), x.mean_return));
    let (_, m) = &evals["bc"];
    let mut md = String::new();
    let _ = writeln!(md, "## Table 2: offline success after {} steps (seed 1: BC 14 % / 14 %, ArCHer 70 % / 78 %)\n", a.pretrain_steps);
    let _ = writeln!(
        md,
        "{} envs × {} episodes per cell ({} episodes), success threshold {:.3} m, 95 % Wilson intervals in brackets; lift and return as sampled / mean.\n",
        ee,
        ep,
        m.episodes,
        m.threshold_m
    );
    md.push_str("| method | success, sampled | success, mean action | lift rate | mean return |\n|---|---|---|---|---|\n");
    for row in rows {
        md.push_str(&row);
        md.push('\n');
    }
    md.push('\n');
    // Offline learning curves from the pretraining CSVs.
    let png = r.path("table2.png");
    let mut series = Vec::new();
    for (name, ck, color) in [("BC", &bc, RGBColor(200, 60, 40)), ("ArCHer", &archer, RGBColor(40, 90, 200))] {
        let csv = Csv::read(&ck.with_extension("csv"))?;
        series.push((format!("{name}, mean action"), csv.series("step", "eval/success_mean"), color, false));
        series.push((format!("{name}, sampled"), csv.series("step", "eval/success_sampled"), color, true));
    }
    line_chart(
        &png,
        &format!("Offline success during pretraining ({} envs × 1 episode per point)", a.curve_envs),
        "gradient step",
        "success rate",
        &series,
        None,
        Some((0.0, 1.0)),
    )?;
    let _ = writeln!(md, "![offline curves](table2.png)\n");
    md.push_str(&commands(&r.done[first..]));
    Ok(md)
}

/// The mean of the finite values among a column's last `n` rows (0 if there are none).
pub(super) fn mean_of_last(csv: &Csv, col: &str, n: usize) -> f64 {
    let v = csv.col(col);
    let (sum, count) = v[v.len().saturating_sub(n)..].iter().filter(|x| x.is_finite()).fold((0.0, 0usize), |(s, c), x| (s + x, c + 1));
    sum / count.max(1) as f64
}

/// First iteration whose rolling success reaches `thr`.
pub(super) fn first_reaching(csv: &Csv, thr: f64) -> Option<f64> {
    csv.series("iteration", "train/success_rate").into_iter().find(|&(_, s)| s >= thr).map(|(i, _)| i)
}

pub(super) fn train_args(r: &Runner, a: &Args, name: &str, iterations: u64, extra: &[String]) -> Vec<String> {
    let mut v: Vec<String> = vec![
        "train".into(),
        "--runs-dir".into(),
        r.path("runs").display().to_string(),
        "--name".into(),
        name.into(),
        "--preset".into(),
        "seed1".into(),
        "--iterations".into(),
        iterations.to_string(),
        "--workers".into(),
        a.workers.to_string(),
        "--envs".into(),
        a.envs.to_string(),
        "--seed".into(),
        a.seed.to_string(),
        "--quiet".into(),
    ];
    v.extend(extra.iter().cloned());
    v.extend(sets(a));
    v
}

/// `--set K=V` for every experiment-wide override.
pub(super) fn sets(a: &Args) -> Vec<String> {
    a.set.iter().flat_map(|s| ["--set".to_string(), s.clone()]).collect()
}

/// Runs a PPO training step; an unfinished run directory (interrupted) is removed first.
pub(super) fn train(r: &mut Runner, name: &str, args: &[String]) -> anyhow::Result<(Csv, StepRecord)> {
    let run = r.path(&format!("runs/{name}"));
    let fin = run.join("checkpoints/final.safetensors");
    if run.exists() && (r.force || !fin.exists()) {
        std::fs::remove_dir_all(&run).with_context(|| format!("cannot remove the unfinished run {}", run.display()))?;
    }
    let rec = r.step(name, args, &fin)?;
    Ok((Csv::read(&run.join("metrics.csv"))?, rec))
}

fn table1(r: &mut Runner, a: &Args) -> anyhow::Result<String> {
    let first = r.done.len();
    let (bc, archer) = pretrained(r, a, 4)?;
    let ramp = vec!["--freeze-actor-iters".into(), a.freeze.to_string(), "--lr-ramp-iters".into(), a.ramp.to_string()];
    let starts: [(&str, &str, Vec<String>); 3] = [
        ("PPO from scratch", "t1_scratch", vec!["--freeze-actor-iters".into(), "0".into(), "--lr-ramp-iters".into(), "0".into()]),
        ("BC → PPO", "t1_bc", [vec!["--init".into(), bc.display().to_string()], ramp.clone()].concat()),
        ("ArCHer → PPO", "t1_archer", [vec!["--init".into(), archer.display().to_string()], ramp].concat()),
    ];
    let mut rows = Vec::new();
    let mut curves = Vec::new();
    let colors = [RGBColor(90, 90, 90), RGBColor(200, 60, 40), RGBColor(40, 90, 200)];
    let mut reached = Vec::new();
    let scratch_iterations = a.scratch_iterations.unwrap_or(a.iterations * 3 / 2);
    for (((label, name, extra), color), frozen) in starts.iter().zip(colors).zip([0, a.freeze, a.freeze]) {
        let iterations = if *name == "t1_scratch" { scratch_iterations } else { a.iterations };
        let (csv, rec) = train(r, name, &train_args(r, a, name, iterations, extra))?;
        let hit = first_reaching(&csv, a.threshold);
        // Iterations and env steps to 50 % and to the threshold; a hit while the actor was
        // still frozen is the pretrained policy's level, not PPO's progress.
        let to = |thr: f64| {
            let it = first_reaching(&csv, thr);
            let steps = it.and_then(|i| csv.series("iteration", "env_steps").into_iter().find(|p| p.0 == i).map(|p| p.1));
            match (it, steps) {
                (Some(i), Some(st)) => {
                    format!("{i:.0} / {:.2} M{}", st / 1e6, if i <= frozen as f64 { " (actor frozen)" } else { "" })
                }
                _ => format!("> {iterations} / > {:.2} M", csv.col("env_steps").last().copied().unwrap_or(0.0) / 1e6),
            }
        };
        let last = mean_of_last(&csv, "train/success_rate", 20);
        let steps = csv.col("env_steps").last().copied().unwrap_or(0.0);
        let fin = r.path(&format!("runs/{name}/checkpoints/final.safetensors"));
        let (e, _) = r.eval(
            &format!("eval_{name}_final"),
            &["--checkpoint".into(), fin.display().to_string()],
            a.small_eval_envs,
            2,
            false,
            2000 + a.seed,
        )?;
        let peak = csv.series("iteration", "train/success_rate").into_iter().fold((f64::NAN, 0.0), |b, p| {
            if p.1 > b.1 || b.0.is_nan() {
                (p.0, p.1)
            } else {
                b
            }
        });
        rows.push(format!(
            "| {label} | {} | {} | {} (iteration {:.0}) | {} | {} | {:.2} M | {:.0} min |",
            to(0.5),
            to(a.threshold),
            pct(peak.1),
            peak.0,
            pct(last),
            with_ci(&e),
            steps / 1e6,
            rec.wall_s / 60.0
        ));
        reached.push(hit);
        curves.push((label.to_string(), csv.series("iteration", "train/success_rate"), color, false));
        curves.push((format!("{label}: lift"), csv.series("iteration", "train/lift_rate"), color, true));
    }
    let png = r.path("table1.png");
    line_chart(
        &png,
        "PPO: training success (solid) and lift rate (dashed), rolling 100 episodes",
        "PPO iteration",
        "rate",
        &curves,
        Some(a.threshold),
        Some((0.0, 1.0)),
    )?;
    let mut md = String::new();
    let _ = writeln!(
        md,
        "## Table 1: PPO iterations to {} success (seed 1: 90 % — scratch 3,700, BC → PPO > 5,000, ArCHer → PPO 2,500)\n",
        pct(a.threshold)
    );
    let _ = writeln!(
        md,
        "{} iterations per pretrained start, {scratch_iterations} from scratch, {} workers × {} envs, {} control steps per env per iteration (the same data per update for all three), `--preset seed1` (actor lr 4e-5, critic lr 2e-3, adaptive KL); pretrained starts freeze the actor for {} iterations, then ramp its rate over {}. Success = rolling mean of the last 100 training episodes (sampled actions); the final checkpoint is also evaluated ({} envs × 2 episodes, sampled).\n",
        a.iterations,
        a.workers,
        a.envs,
        shared::config::RunConfig::resolve("seed1", None, &[]).map_or(0, |c| c.ppo.steps_per_env),
        a.freeze,
        a.ramp,
        a.small_eval_envs
    );
    let _ = writeln!(
        md,
        "| start | iterations / env steps to 50 % | iterations / env steps to {} | peak training success | training success, last 20 iterations | final checkpoint eval (95 % CI) | env steps | wall-clock |\n|---|---|---|---|---|---|---|---|",
        pct(a.threshold)
    );
    for row in rows {
        md.push_str(&row);
        md.push('\n');
    }
    if let (Some(s), Some(ar)) = (reached[0], reached[2]) {
        let _ = writeln!(
            md,
            "\nArCHer → PPO reached the threshold in {:.0} % fewer iterations than PPO from scratch (seed 1: 32 %).",
            100.0 * (1.0 - ar / s.max(1.0))
        );
    }
    let _ = writeln!(md, "\n![PPO curves](table1.png)\n");
    md.push_str(&commands(&r.done[first..]));
    Ok(md)
}

fn chunks(r: &mut Runner, a: &Args) -> anyhow::Result<String> {
    let first = r.done.len();
    let mut rows = Vec::new();
    let mut succ = Vec::new();
    let mut ret = Vec::new();
    let palette = [RGBColor(200, 60, 40), RGBColor(40, 90, 200), RGBColor(40, 150, 60), RGBColor(140, 60, 160)];
    for (i, &k) in a.chunks.iter().enumerate() {
        let color = palette[i % palette.len()];
        let (_, archer) = pretrained(r, a, k)?;
        let pol = vec!["--checkpoint".into(), archer.display().to_string()];
        let (m, _) = r.eval(&format!("eval_archer_k{k}_mean"), &pol, a.small_eval_envs, 2, true, 3000 + a.seed)?;
        let (s, _) = r.eval(&format!("eval_archer_k{k}_sampled"), &pol, a.small_eval_envs, 2, false, 3000 + a.seed)?;
        let name = format!("chunk_k{k}");
        let extra = vec![
            "--set".into(),
            format!("model.chunk_len={k}"),
            "--freeze-actor-iters".into(),
            "0".into(),
            "--lr-ramp-iters".into(),
            "0".into(),
        ];
        let (csv, rec) = train(r, &name, &train_args(r, a, &name, a.chunk_iterations, &extra))?;
        let tail = |col: &str| mean_of_last(&csv, col, 20);
        rows.push(format!(
            "| {k} | {} | {} | {:.0} | {} | {} | {:.1} min |",
            with_ci(&s),
            with_ci(&m),
            tail("train/mean_return"),
            pct(tail("train/lift_rate")),
            pct(tail("train/success_rate")),
            rec.wall_s / 60.0
        ));
        succ.push((format!("k = {k}: success"), csv.series("iteration", "train/success_rate"), color, false));
        succ.push((format!("k = {k}: lift"), csv.series("iteration", "train/lift_rate"), color, true));
        ret.push((format!("k = {k}"), csv.series("iteration", "train/mean_return"), color, false));
    }
    line_chart(
        &r.path("chunks.png"),
        "PPO from scratch: success (solid) and lift rate (dashed) by chunk length",
        "PPO iteration",
        "rate",
        &succ,
        None,
        Some((0.0, 1.0)),
    )?;
    line_chart(
        &r.path("chunks_return.png"),
        "PPO from scratch: mean episode return by chunk length",
        "PPO iteration",
        "return",
        &ret,
        None,
        None,
    )?;
    let mut md = String::new();
    let _ = writeln!(md, "## Chunk length k (seed 1: k = 4 beats 1 and 8)\n");
    let _ = writeln!(
        md,
        "Offline: ArCHer pretrained at each k ({} steps), evaluated on {} envs × 2 episodes. Online: PPO from scratch, {} iterations, `--preset seed1`, {} workers × {} envs; return, lift and success are means over the last 20 iterations (rolling 100 episodes).\n",
        a.pretrain_steps,
        a.small_eval_envs,
        a.chunk_iterations,
        a.workers,
        a.envs
    );
    md.push_str("| k | ArCHer offline, sampled | ArCHer offline, mean | PPO return | PPO lift | PPO success | PPO wall-clock |\n|---|---|---|---|---|---|---|\n");
    for row in rows {
        md.push_str(&row);
        md.push('\n');
    }
    let _ = writeln!(md, "\n![chunk study](chunks.png) ![returns](chunks_return.png)\n");
    md.push_str(&commands(&r.done[first..]));
    Ok(md)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_steps_arguments_name_the_output_folder_by_whole_path_components() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("aug");
        let r = Runner::new(&dir, false, &[]).unwrap();
        let d = dir.display().to_string();
        let args: Vec<String> = [
            "augment".into(),
            format!("{d}{}data{}a.mcap", std::path::MAIN_SEPARATOR, std::path::MAIN_SEPARATOR),
            d.clone(),
            format!("{d}ment"),
        ]
        .to_vec();
        let rel = r.relative_args(&args);
        let sep = std::path::MAIN_SEPARATOR;
        assert_eq!(rel, ["augment".to_string(), format!("<out>{sep}data{sep}a.mcap"), "<out>".into(), format!("{d}ment")]);
        // What a rerun compares: the recorded form expanded back is the arguments themselves,
        // also for a record that wrote `{d}ment` as `<out>ment`.
        assert_eq!(r.expand_args(&rel), args);
        let legacy = ["<out>ment".to_string()];
        assert_eq!(r.expand_args(&legacy), [format!("{d}ment")]);
        // Rerun with the folder spelt another way, the record expands to that run's arguments.
        let other = Runner::new(&tmp.path().join(".").join("aug"), false, &[]).unwrap();
        let od = other.dir.display().to_string();
        let other_args = ["augment".to_string(), format!("{od}{sep}data{sep}a.mcap"), od.clone(), format!("{d}ment")];
        assert_eq!(other.expand_args(&rel), other_args);
    }
}
