//! `liftrl demos`: expert demonstrations for offline pretraining, as an MCAP file.
//!
//! The scripted expert ([`simworker::expert::Expert`], optional Gaussian noise on its arm
//! actions) plays `--envs` lift envs in parallel ([`BatchEnv`] on a rayon pool), one control
//! step at a time. Every finished episode is cut into consecutive windows of at most
//! `--horizon` control steps, each written as one demonstration, until `--episodes`
//! demonstrations are written; the format, and why windows are cut from whole episodes, is in
//! [`shared::dataset`]. Rewards are recorded with the penalty weights PPO fine-tunes with
//! (`--penalties initial`, the default: the curriculum switches only after
//! `env.reward.curriculum_steps` steps per env, 41 M env steps at 256 envs, past any fine-tuning
//! budget here), so the critic ArCHer pretrains and the one PPO trains estimate the same
//! reward; `--penalties final` records the switched weights. The output is deterministic given
//! `--seed`, `--envs`, `--noise` and the env config (not the thread count), and written
//! atomically.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use shared::config::RunConfig;
use shared::dataset::{DemoMeta, DemoRef, DemoWriter, Ending};
use shared::layout::{ACT_DIM, OBS_DIM};
use simworker::batch::BatchEnv;
use simworker::expert::Expert;

use super::eval::{loadavg, pool};

/// Generate expert demonstrations (MCAP) for `liftrl pretrain`.
#[derive(clap::Args, Debug)]
#[command(after_help = AFTER_HELP)]
pub struct Args {
    /// Demonstrations to write (windows of at most --horizon steps; seed 1: ~10,000).
    #[arg(long, default_value_t = 10_000)]
    pub episodes: u64,
    /// Longest demonstration, in control steps: each expert episode (250 steps) is cut into
    /// consecutive windows of this length, the last one shorter (seed 1: 40).
    #[arg(long, default_value_t = 40)]
    pub horizon: u32,
    /// Output file (its folder is created if missing).
    #[arg(long, default_value = "data/demos.mcap", value_name = "FILE")]
    pub out: PathBuf,
    /// Standard deviation of Gaussian noise on the expert's arm actions (action units).
    #[arg(long, default_value_t = 0.05)]
    pub noise: f32,
    /// Seed of the envs and of the expert's noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Envs stepped in parallel.
    #[arg(long, default_value_t = 64)]
    pub envs: usize,
    /// Threads of the rayon pool [default: the machine's cores].
    #[arg(long)]
    pub threads: Option<usize>,
    /// Override one env config value (repeatable), e.g. `--set env.scene.cube_mass=0.1`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Penalty weights the rewards are recorded with: the curriculum's `initial` ones (what
    /// PPO trains with until `env.reward.curriculum_steps`) or its `final` ones.
    #[arg(long, value_enum, default_value_t = Penalties::Initial)]
    pub penalties: Penalties,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
    /// No progress display.
    #[arg(long)]
    pub quiet: bool,
}

/// Which of the curriculum's penalty weights the demonstrations' rewards use.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Penalties {
    /// `action_rate_weight`, `joint_vel_weight` (before the switch).
    Initial,
    /// `action_rate_weight_final`, `joint_vel_weight_final` (after it).
    Final,
}

const AFTER_HELP: &str = "\
Channels: /demo/step (one ROS 2 CDR message per control step: observation, action, reward,
terminated/truncated, demo id, step) and /demo/end (one per demonstration: length, source episode,
next observation, ending, success, lifted); schemas liftrl_msgs/msg/DemoStep and DemoEnd
(ros2msg, embedded). Details: docs/offline.md or `cargo doc` of shared::dataset.

Examples:
  liftrl demos --episodes 10000 --horizon 40 --out data/demos.mcap
  liftrl demos --episodes 500 --noise 0 --envs 16 --out /tmp/small.mcap --json";

/// What a generation run did.
#[derive(Default, serde::Serialize)]
struct Summary {
    demos: u64,
    steps: u64,
    source_episodes: u64,
    expert_success_rate: f64,
    expert_lift_rate: f64,
    expert_drop_rate: f64,
    bytes: u64,
    wall_s: f64,
    env_steps_per_s: f64,
}

/// One env's episode so far.
struct EpisodeBuf {
    obs: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    len: usize,
}

/// Runs `liftrl demos`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if args.horizon == 0 {
        bail!("--horizon must be at least 1 control step");
    }
    if args.envs == 0 {
        bail!("--envs must be at least 1");
    }
    if !(args.noise.is_finite() && args.noise >= 0.0) {
        bail!("--noise must be a finite standard deviation >= 0 (got {})", args.noise);
    }
    let env = RunConfig::resolve("default", None, &args.set)?.env;
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create the folder {}", dir.display()))?;
    }
    if args.out.is_dir() {
        bail!("--out {} is a folder; give a file name", args.out.display());
    }
    let (pool, threads) = pool(args.threads)?;
    let meta = DemoMeta {
        expert_noise: args.noise,
        seed: args.seed,
        curriculum_switched: args.penalties == Penalties::Final,
        ..DemoMeta::new(args.horizon, env.clone())
    };
    let mut writer = DemoWriter::create(&args.out, meta)?;
    let mut progress = Progress::new(args.episodes, args.quiet);
    let t0 = Instant::now();
    let load_start = loadavg();
    let mut summary = pool.install(|| generate(&args, &env, &mut writer, &mut progress))?;
    progress.finish();
    let meta = writer.finish()?;
    summary.demos = meta.demos;
    summary.steps = meta.steps;
    summary.wall_s = t0.elapsed().as_secs_f64();
    summary.bytes = std::fs::metadata(&args.out).map(|m| m.len()).unwrap_or(0);
    if args.json {
        let mut v = serde_json::to_value(&summary)?;
        let o = v.as_object_mut().expect("an object");
        o.insert("out".into(), args.out.display().to_string().into());
        o.insert("horizon".into(), args.horizon.into());
        o.insert("noise".into(), args.noise.to_string().parse::<f64>().unwrap_or(f64::NAN).into());
        o.insert("seed".into(), args.seed.into());
        o.insert("envs".into(), args.envs.into());
        o.insert("threads".into(), threads.into());
        o.insert("loadavg_1min".into(), serde_json::json!({"start": load_start, "end": loadavg()}));
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        eprintln!(
            "liftrl: wrote {} demonstrations ({} steps, ≤ {} each) from {} expert episodes (success {:.1} %, lift {:.1} %) to {} ({:.1} MB) in {:.1} s",
            summary.demos,
            summary.steps,
            args.horizon,
            summary.source_episodes,
            100.0 * summary.expert_success_rate,
            100.0 * summary.expert_lift_rate,
            args.out.display(),
            summary.bytes as f64 / 1e6,
            summary.wall_s
        );
    }
    Ok(())
}

/// Steps the envs with the expert and writes windows until the target count is reached.
fn generate(args: &Args, env: &shared::env_config::EnvConfig, writer: &mut DemoWriter, progress: &mut Progress) -> anyhow::Result<Summary> {
    let n = args.envs;
    let mut batch = BatchEnv::new(env, n, args.seed).context("cannot build the envs")?;
    if args.penalties == Penalties::Final {
        batch.set_common_step_counter(env.reward.curriculum_steps);
    }
    let mut expert = Expert::new(env, batch.model(), n, args.seed, args.noise);
    let max = env.max_episode_steps() as usize + 1;
    let mut bufs: Vec<EpisodeBuf> = (0..n)
        .map(|_| EpisodeBuf { obs: vec![0.0; max * OBS_DIM], actions: vec![0.0; max * ACT_DIM], rewards: vec![0.0; max], len: 0 })
        .collect();
    let mut actions = vec![0.0f32; n * ACT_DIM];
    let mut s = Summary::default();
    let (mut successes, mut lifted, mut dropped, mut env_steps) = (0u64, 0u64, 0u64, 0u64);
    let t0 = Instant::now();
    let h = args.horizon as usize;
    // The display is refreshed every REPORT_EVERY control steps (formatting allocates).
    const REPORT_EVERY: u32 = 50;
    let mut steps_since_report = 0;
    'outer: loop {
        let obs = &batch.buffers().obs;
        expert.act(obs, &mut actions);
        for (i, b) in bufs.iter_mut().enumerate() {
            let t = b.len;
            b.obs[t * OBS_DIM..(t + 1) * OBS_DIM].copy_from_slice(&obs[i * OBS_DIM..(i + 1) * OBS_DIM]);
            b.actions[t * ACT_DIM..(t + 1) * ACT_DIM].copy_from_slice(&actions[i * ACT_DIM..(i + 1) * ACT_DIM]);
        }
        batch.step(&actions);
        env_steps += n as u64;
        let out = batch.buffers();
        for (i, b) in bufs.iter_mut().enumerate() {
            b.rewards[b.len] = out.reward[i];
            b.len += 1;
            if !out.done(i) {
                continue;
            }
            expert.episode_ended(i);
            let source = s.source_episodes;
            s.source_episodes += 1;
            successes += u64::from(out.ep_success[i]);
            lifted += u64::from(out.ep_lifted[i]);
            dropped += u64::from(out.terminated[i]);
            let len = b.len;
            b.len = 0;
            for start in (0..len).step_by(h) {
                let w = h.min(len - start);
                let end = start + w;
                let (next_obs, ending) = if end < len {
                    (&b.obs[end * OBS_DIM..(end + 1) * OBS_DIM], Ending::Cut)
                } else if out.terminated[i] != 0 {
                    (&out.obs[i * OBS_DIM..(i + 1) * OBS_DIM], Ending::Terminated)
                } else {
                    (&out.obs[i * OBS_DIM..(i + 1) * OBS_DIM], Ending::Truncated)
                };
                writer.write_demo(&DemoRef {
                    obs: &b.obs[start * OBS_DIM..end * OBS_DIM],
                    actions: &b.actions[start * ACT_DIM..end * ACT_DIM],
                    rewards: &b.rewards[start..end],
                    next_obs,
                    source_episode: source,
                    start_step: start as u32,
                    ending,
                    success: out.ep_success[i] != 0,
                    lifted: out.ep_lifted[i] != 0,
                })?;
                if writer.demos() >= args.episodes {
                    break 'outer;
                }
            }
        }
        steps_since_report += 1;
        if steps_since_report == REPORT_EVERY {
            steps_since_report = 0;
            progress.update(writer.demos(), env_steps as f64 / t0.elapsed().as_secs_f64().max(1e-9), s.source_episodes, successes);
        }
    }
    let e = s.source_episodes.max(1) as f64;
    s.expert_success_rate = successes as f64 / e;
    s.expert_lift_rate = lifted as f64 / e;
    s.expert_drop_rate = dropped as f64 / e;
    s.env_steps_per_s = env_steps as f64 / t0.elapsed().as_secs_f64().max(1e-9);
    Ok(s)
}

/// Demonstrations written so far, on stderr.
struct Progress {
    bar: Option<ProgressBar>,
    plain: bool,
    last: Instant,
    total: u64,
}

impl Progress {
    fn new(total: u64, quiet: bool) -> Self {
        let tty = std::io::stderr().is_terminal();
        let bar = (!quiet && tty).then(|| {
            let b = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr_with_hz(4));
            b.set_style(
                ProgressStyle::with_template("demos {elapsed_precise} [{bar:30}] {pos}/{len} {msg}")
                    .expect("valid template")
                    .progress_chars("=> "),
            );
            b
        });
        Self { bar, plain: !quiet && !tty, last: Instant::now(), total }
    }

    fn update(&mut self, demos: u64, steps_per_s: f64, episodes: u64, successes: u64) {
        let msg = format!(
            "| {:.1}k steps/s | {episodes} expert episodes, success {:.0} %",
            steps_per_s / 1e3,
            if episodes > 0 { 100.0 * successes as f64 / episodes as f64 } else { 0.0 }
        );
        if let Some(b) = &self.bar {
            b.set_position(demos);
            b.set_message(msg);
        } else if self.plain && self.last.elapsed() >= Duration::from_secs(10) {
            self.last = Instant::now();
            eprintln!("demos {demos}/{} {msg}", self.total);
        }
    }

    fn finish(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
    }
}
