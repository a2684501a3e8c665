//! `liftrl eval`: the evaluation protocol (seed 1: 1,000 envs × 5 episodes), in one process,
//! and the library behind it ([`evaluate`]) that `pretrain --eval-every` and `experiment` use.
//!
//! A [`BatchEnv`] of `--envs` envs and the policy run on one rayon pool. A checkpoint acts in
//! chunks exactly like the pipeline: one [`ActorCritic::act`] for all envs gives k actions per
//! env, played open-loop by [`BatchEnv::step_chunk`]; an episode that ends inside a chunk ends
//! the chunk (the env auto-resets and the next chunk starts from its first observation). The
//! expert and the random policy act every control step. Each env counts its first
//! `--episodes-per-env` episodes; the run ends when every env has finished its quota.
//!
//! Reported: success rate (an episode succeeds when, at its time-out, the cube centre is within
//! `env.success_threshold` of the goal; the threshold is printed) with its 95 % **Wilson score
//! interval**, lift rate, drop rate, mean undiscounted return (± its standard deviation over
//! episodes) and mean length. Rewards use the curriculum's final penalty weights (the reward PPO
//! optimises after its first 10,000 steps per env), the same as `liftrl demos`.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use rand::{Rng, SeedableRng};
use serde::Serialize;
use shared::config::RunConfig;
use shared::env_config::EnvConfig;
use shared::layout::ACT_DIM;
use shared::nn::{checkpoint, ActMode, ActorCritic, InferWorkspace};
use simworker::batch::BatchEnv;
use simworker::expert::Expert;

/// Evaluate a policy: success rate (with its threshold and 95 % CI), lift rate, mean return.
#[derive(clap::Args, Debug)]
#[command(after_help = AFTER_HELP)]
pub struct Args {
    /// The checkpoint to evaluate (`liftrl pretrain` or `liftrl train` output).
    #[arg(long, value_name = "FILE", required_unless_present = "policy")]
    pub checkpoint: Option<PathBuf>,
    /// Evaluate a reference policy instead of a checkpoint: `expert` (the scripted expert,
    /// no noise) or `random` (uniform actions in [-1, 1]).
    #[arg(long, value_parser = ["expert", "random"], conflicts_with = "checkpoint")]
    pub policy: Option<String>,
    /// Envs stepped together (seed 1: 1000).
    #[arg(long, default_value_t = 1000)]
    pub envs: usize,
    /// Episodes counted per env (seed 1: 5).
    #[arg(long, default_value_t = 5)]
    pub episodes_per_env: usize,
    /// Act with the mean of the policy ("without sampling") instead of sampling from it.
    #[arg(long)]
    pub mean_action: bool,
    /// Sample with the checkpoint's σ multiplied by this factor (its log σ bounds shifted by
    /// ln f, as `ppo.init_std_scale` does at `train --init`): how much of the success the
    /// exploration noise costs.
    #[arg(long, default_value_t = 1.0, conflicts_with = "mean_action")]
    pub std_scale: f32,
    /// Seed of the envs' randomisation and of the action sampling.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Threads of the rayon pool [default: the machine's cores].
    #[arg(long)]
    pub threads: Option<usize>,
    /// Override one env config value (repeatable), e.g. `--set env.success_threshold=0.05`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Print one JSON object on stdout instead of the table.
    #[arg(long)]
    pub json: bool,
    /// No progress display.
    #[arg(long)]
    pub quiet: bool,
}

const AFTER_HELP: &str = "\
The confidence interval is the Wilson score interval at 95 % (z = 1.96) on the success rate.
Rewards use the curriculum's final penalty weights. Progress goes to stderr, the report to stdout.

Examples:
  liftrl eval --checkpoint runs/x/checkpoints/final.safetensors --envs 1000 --episodes-per-env 5
  liftrl eval --checkpoint pre/archer.safetensors --envs 200 --episodes-per-env 2 --mean-action --json
  liftrl eval --policy expert --envs 100 --episodes-per-env 1";

/// Who acts.
pub enum EvalPolicy<'a> {
    /// A model, in chunks of its k; `mean` = mean action, else sampled.
    Model {
        /// The model.
        model: &'a ActorCritic,
        /// Mean action instead of sampling.
        mean: bool,
    },
    /// The scripted expert (no noise), every control step.
    Expert,
    /// Uniform random actions in [-1, 1], every control step.
    Random,
}

/// How to evaluate.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    /// The task.
    pub env: EnvConfig,
    /// Envs stepped together.
    pub envs: usize,
    /// Episodes counted per env.
    pub episodes_per_env: usize,
    /// Seed of the envs and the sampling.
    pub seed: u64,
    /// Threads of the pool the caller runs [`evaluate`] on (for the model's shards).
    pub threads: usize,
}

/// What an evaluation measured.
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    /// Episodes counted.
    pub episodes: u64,
    /// Successful episodes.
    pub successes: u64,
    /// successes / episodes.
    pub success_rate: f64,
    /// Wilson 95 % interval on the success rate.
    pub ci95: [f64; 2],
    /// How `ci95` is computed.
    pub ci_method: &'static str,
    /// Success threshold (m).
    pub threshold_m: f32,
    /// Episodes in which the cube was lifted.
    pub lifted: u64,
    /// lifted / episodes.
    pub lift_rate: f64,
    /// Episodes that ended with the cube dropped.
    pub dropped: u64,
    /// Mean undiscounted episode return.
    pub mean_return: f64,
    /// Standard deviation of the episode return.
    pub return_std: f64,
    /// Mean episode length (control steps).
    pub mean_length: f64,
    /// Envs.
    pub envs: usize,
    /// Episodes per env.
    pub episodes_per_env: usize,
    /// Control steps played (all envs, including past their quota).
    pub env_steps: u64,
    /// Wall-clock seconds.
    pub wall_s: f64,
}

/// The Wilson score interval of `successes` out of `n` at the normal quantile `z`.
pub fn wilson(successes: u64, n: u64, z: f64) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (n, p) = (n as f64, successes as f64 / n as f64);
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = z / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// Runs the protocol (see the module docs) on the current rayon pool; `progress(done, total)`
/// is called after every chunk.
pub fn evaluate(policy: &EvalPolicy<'_>, opts: &EvalOptions, mut progress: impl FnMut(u64, u64)) -> anyhow::Result<EvalReport> {
    if opts.envs == 0 || opts.episodes_per_env == 0 {
        bail!("evaluation needs at least one env and one episode per env");
    }
    let t0 = Instant::now();
    let n = opts.envs;
    let mut batch = BatchEnv::new(&opts.env, n, opts.seed).context("cannot build the evaluation envs")?;
    batch.set_common_step_counter(opts.env.reward.curriculum_steps);
    let k = match policy {
        EvalPolicy::Model { model, .. } => model.config().chunk_len,
        _ => 1,
    };
    let mut ws = match policy {
        EvalPolicy::Model { model, .. } => Some(InferWorkspace::with_threads(model, n, opts.threads)),
        _ => None,
    };
    let mut expert = matches!(policy, EvalPolicy::Expert).then(|| Expert::new(&opts.env, batch.model(), n, opts.seed, 0.0));
    let mut rng = rand_pcg::Pcg64::seed_from_u64(opts.seed ^ 0x5eed_e7a1);
    let (mut actions, mut logp, mut value) = (vec![0.0f32; n * k * ACT_DIM], vec![0.0f32; n], vec![0.0f32; n]);
    let mut counted = vec![0usize; n];
    let total = (n * opts.episodes_per_env) as u64;
    let (mut episodes, mut successes, mut lifted, mut dropped, mut env_steps) = (0u64, 0u64, 0u64, 0u64, 0u64);
    let (mut ret_sum, mut ret_sq, mut len_sum) = (0.0f64, 0.0f64, 0.0f64);
    while episodes < total {
        match policy {
            EvalPolicy::Model { model, mean } => {
                let mode = if *mean { ActMode::Mean } else { ActMode::Sample(&mut rng) };
                let ws = ws.as_mut().expect("a workspace for a model");
                model.act(ws, &batch.buffers().obs, mode, &mut actions, &mut logp, &mut value).context("running the policy")?;
            }
            EvalPolicy::Expert => expert.as_mut().expect("an expert").act(&batch.buffers().obs, &mut actions),
            EvalPolicy::Random => actions.iter_mut().for_each(|a| *a = rng.random_range(-1.0..=1.0)),
        }
        batch.step_chunk(&actions, k, 1.0);
        let b = batch.buffers();
        env_steps += b.steps.iter().map(|&s| u64::from(s)).sum::<u64>();
        for (i, counted) in counted.iter_mut().enumerate() {
            if !b.done(i) {
                continue;
            }
            if let Some(e) = expert.as_mut() {
                e.episode_ended(i);
            }
            if *counted >= opts.episodes_per_env {
                continue;
            }
            *counted += 1;
            episodes += 1;
            successes += u64::from(b.ep_success[i]);
            lifted += u64::from(b.ep_lifted[i]);
            dropped += u64::from(b.terminated[i]);
            let r = f64::from(b.ep_return[i]);
            ret_sum += r;
            ret_sq += r * r;
            len_sum += f64::from(b.ep_length[i]);
        }
        progress(episodes, total);
    }
    let e = episodes as f64;
    let mean_return = ret_sum / e;
    Ok(EvalReport {
        episodes,
        successes,
        success_rate: successes as f64 / e,
        ci95: wilson(successes, episodes, 1.96),
        ci_method: "wilson",
        threshold_m: opts.env.success_threshold,
        lifted,
        lift_rate: lifted as f64 / e,
        dropped,
        mean_return,
        return_std: (ret_sq / e - mean_return * mean_return).max(0.0).sqrt(),
        mean_length: len_sum / e,
        envs: n,
        episodes_per_env: opts.episodes_per_env,
        env_steps,
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

/// A progress display for `total` episodes on stderr: a bar on a terminal, a plain line every
/// 10 s otherwise, nothing when `quiet`.
pub struct EpisodeProgress {
    bar: Option<ProgressBar>,
    plain: bool,
    last: Instant,
    label: String,
}

impl EpisodeProgress {
    /// A display labelled `label`.
    pub fn new(label: &str, total: u64, quiet: bool) -> Self {
        let tty = std::io::stderr().is_terminal();
        let bar = (!quiet && tty).then(|| {
            let b = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr_with_hz(4));
            b.set_style(
                ProgressStyle::with_template("{prefix} {elapsed_precise} [{bar:30}] {pos}/{len} episodes ({eta} left)")
                    .expect("valid template")
                    .progress_chars("=> "),
            );
            b.set_prefix(label.to_string());
            b
        });
        Self { bar, plain: !quiet && !tty, last: Instant::now(), label: label.into() }
    }

    /// Shows progress.
    pub fn update(&mut self, done: u64, total: u64) {
        if let Some(b) = &self.bar {
            b.set_position(done);
        } else if self.plain && self.last.elapsed() >= Duration::from_secs(10) {
            self.last = Instant::now();
            eprintln!("{}: {done}/{total} episodes", self.label);
        }
    }

    /// Removes the bar.
    pub fn finish(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
    }
}

/// A rayon pool of `threads` threads (default: the machine's cores).
pub fn pool(threads: Option<usize>) -> anyhow::Result<(rayon::ThreadPool, usize)> {
    let threads = match threads {
        Some(0) => bail!("--threads must be at least 1"),
        Some(t) => t,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().context("cannot start the thread pool")?;
    Ok((pool, threads))
}

/// The 1-minute load average, if the OS reports it.
pub fn loadavg() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg").ok()?.split_whitespace().next()?.parse().ok()
}

/// Runs `liftrl eval`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.envs == 0 {
        bail!("--envs must be at least 1");
    }
    if args.episodes_per_env == 0 {
        bail!("--episodes-per-env must be at least 1");
    }
    let cfg = RunConfig::resolve("default", None, &args.set)?;
    // Where the checkpoint came from (its `liftrl.provenance`), reported with the result.
    let mut provenance = serde_json::Value::Null;
    let model = match &args.checkpoint {
        Some(p) => {
            let ck = checkpoint::load_std_scaled(p, None, args.std_scale);
            let ck = ck.with_context(|| format!("--checkpoint {}: cannot evaluate it (--std-scale {})", p.display(), args.std_scale))?;
            provenance = crate::provenance::of_checkpoint(&ck);
            Some(ck.model)
        }
        None => None,
    };
    if args.std_scale != 1.0 && model.is_none() {
        bail!("--std-scale applies to a --checkpoint, not to --policy {}", args.policy.as_deref().unwrap_or(""));
    }
    if args.mean_action && model.is_none() {
        bail!("--mean-action applies to a --checkpoint, not to --policy {}", args.policy.as_deref().unwrap_or(""));
    }
    let (policy, name) = match (&model, args.policy.as_deref()) {
        (Some(m), _) => {
            (EvalPolicy::Model { model: m, mean: args.mean_action }, args.checkpoint.as_ref().expect("set").display().to_string())
        }
        (None, Some("expert")) => (EvalPolicy::Expert, "expert".to_string()),
        _ => (EvalPolicy::Random, "random".to_string()),
    };
    let (pool, threads) = pool(args.threads)?;
    let opts = EvalOptions { env: cfg.env.clone(), envs: args.envs, episodes_per_env: args.episodes_per_env, seed: args.seed, threads };
    let mut progress = EpisodeProgress::new("eval", (args.envs * args.episodes_per_env) as u64, args.quiet);
    let load_start = loadavg();
    let report = pool.install(|| evaluate(&policy, &opts, |d, t| progress.update(d, t)))?;
    progress.finish();
    let actions = match &policy {
        EvalPolicy::Model { mean: true, .. } => "mean",
        EvalPolicy::Model { mean: false, .. } => "sampled",
        _ => "-",
    };
    let k = model.as_ref().map_or(1, |m| m.config().chunk_len);
    if args.json {
        let mut v = serde_json::to_value(&report)?;
        let o = v.as_object_mut().expect("an object");
        o.insert("policy".into(), name.into());
        o.insert("actions".into(), actions.into());
        o.insert("mean_action".into(), args.mean_action.into());
        o.insert("std_scale".into(), args.std_scale.into());
        o.insert("chunk_len".into(), k.into());
        o.insert("seed".into(), args.seed.into());
        o.insert("threads".into(), threads.into());
        o.insert("loadavg_1min".into(), serde_json::json!({"start": load_start, "end": loadavg()}));
        o.insert("checkpoint_provenance".into(), provenance);
        o.insert("evaluated_by".into(), crate::provenance::build());
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        let r = &report;
        println!("policy        {name} ({actions} actions, k = {k})");
        if let Some(p) = provenance.as_object() {
            let s = |k: &str| p.get(k).map_or("?".to_string(), |v| v.as_str().map_or(v.to_string(), str::to_string));
            println!(
                "made by       liftrl {} (commit {}, dirty {}) in run {}",
                s("liftrl_version"),
                s("git_commit"),
                s("git_dirty"),
                s("run")
            );
        }
        println!("episodes      {} ({} envs × {})", r.episodes, r.envs, r.episodes_per_env);
        println!(
            "success rate  {:.1} % ({} episodes), 95 % CI [{:.1}, {:.1}] % (Wilson); threshold {:.3} m",
            100.0 * r.success_rate,
            r.successes,
            100.0 * r.ci95[0],
            100.0 * r.ci95[1],
            r.threshold_m
        );
        println!("lift rate     {:.1} %   dropped {:.1} %", 100.0 * r.lift_rate, 100.0 * r.dropped as f64 / r.episodes as f64);
        println!("mean return   {:.1} ± {:.1} (std), mean length {:.1} steps", r.mean_return, r.return_std, r.mean_length);
        println!("wall-clock    {:.1} s ({:.0} env-steps/s, {threads} threads)", r.wall_s, r.env_steps as f64 / r.wall_s);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_known_values() {
        // 8 of 10 at 95 %: [0.490, 0.943] (Wilson 1927; e.g. Newcombe 1998, table I).
        let [lo, hi] = wilson(8, 10, 1.96);
        assert!((lo - 0.4902).abs() < 1e-3 && (hi - 0.9433).abs() < 1e-3, "{lo} {hi}");
        let [lo, hi] = wilson(0, 20, 1.96);
        assert!(lo == 0.0 && (hi - 0.1611).abs() < 1e-3, "{lo} {hi}");
    }
}
