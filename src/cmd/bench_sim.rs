//! `liftrl bench sim`: throughput of the raw simulator — batched lift envs stepped by a random
//! or the scripted policy, no IPC, no model.
//!
//! The envs step on a rayon pool of `--threads` threads for `--seconds` of wall time after a
//! short warm-up. Env-steps are **control steps** (each `decimation` = 2 physics steps) summed
//! over all envs. The report has the rates, the episodes that finished and their success rate,
//! and where the time went: the env stages (CPU time summed over threads, from
//! [`simworker::env::StageTimes`]), the policy, and the parallel efficiency. The load average
//! and the process CPU time are reported too: on a shared machine other processes take cores
//! away, and env-steps per CPU-second stays meaningful when the wall-clock rate does not.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use shared::env_config::EnvConfig;
use shared::layout::ACT_DIM;
use simworker::batch::BatchEnv;
use simworker::env::StageTimes;
use simworker::expert::Expert;

/// Step batched lift envs with a random or scripted policy and report env-steps/s.
#[derive(clap::Args, Debug)]
#[command(after_help = AFTER_HELP)]
pub struct Args {
    /// Envs in the batch (each its own rapier world).
    #[arg(long, default_value_t = 64)]
    envs: usize,
    /// Threads of the rayon pool that steps the envs [default: the machine's cores].
    #[arg(long)]
    threads: Option<usize>,
    /// Wall-clock seconds to measure (after a warm-up of at most 1 s that is not counted).
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Who acts: `random` (uniform in [-1, 1] on all 8 action dims, a fresh draw every control
    /// step) or `expert` (the scripted grasp-and-carry policy).
    #[arg(long, value_enum, default_value_t = Policy::Random)]
    policy: Policy,
    /// Actions per chunk played open-loop (random policy only; the expert is closed-loop).
    #[arg(long, default_value_t = 1)]
    chunk: usize,
    /// Standard deviation of Gaussian noise on the expert's arm actions (action units).
    #[arg(long, default_value_t = 0.0)]
    noise: f32,
    /// Robot URDF to load instead of the built-in assets/franka_panda.urdf.
    #[arg(long, value_name = "PATH")]
    urdf: Option<PathBuf>,
    /// Seed of the envs' randomisation and of the policy.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Override one env config value (repeatable), e.g. `--set env.solver.implicit_coriolis=true` (rapier's semi-implicit velocity forces).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Print one JSON object on stdout instead of the table.
    #[arg(long)]
    json: bool,
}

/// What the numbers mean, shown after the options.
const AFTER_HELP: &str = "\
Env-steps are control steps (0.02 s of simulated time = 2 physics steps) summed over all envs.
us_per_env_step is the core time one control step of one env costs (threads / env_steps_per_s),
comparable across thread counts. Progress goes to stderr, the report to stdout. Timings move
with the machine's load: the report includes the load average, and the host's pace before and
after the run (pace.*.l1_fma_of_peak: FMAs fed from L1 against the register-only FMA peak; on
the first-generation EPYC ~1.0 when the core's caches serve us alone, 0.6–0.7 when they are
shared, most likely by another tenant's hyperthread, which slows the simulator too; ~0.5
throughout on the one Zen 5 (AVX-512) host measured, where it told nothing apart).

Examples:
  liftrl bench sim --envs 64 --threads 1 --seconds 10 --json
  liftrl bench sim --policy expert --envs 64 --threads 2 --seconds 20";

/// The policy that produces the actions.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum Policy {
    /// Uniform random actions in [-1, 1].
    Random,
    /// The scripted expert (simworker::expert).
    Expert,
}

/// The validated run.
struct Plan {
    envs: usize,
    threads: usize,
    seconds: f64,
    policy: Policy,
    chunk: usize,
}

impl Args {
    fn plan(&self) -> anyhow::Result<Plan> {
        if self.envs == 0 {
            bail!("--envs must be at least 1");
        }
        let threads = match self.threads {
            Some(0) => bail!("--threads must be at least 1"),
            Some(t) => t,
            None => std::thread::available_parallelism().map_or(1, |n| n.get()),
        };
        if !(self.seconds.is_finite() && self.seconds > 0.0) {
            bail!("--seconds must be a positive number of seconds (got {})", self.seconds);
        }
        if self.chunk == 0 {
            bail!("--chunk must be at least 1");
        }
        if self.policy == Policy::Expert && self.chunk != 1 {
            bail!("--policy expert acts on every observation: use --chunk 1 (got {})", self.chunk);
        }
        if !(self.noise.is_finite() && self.noise >= 0.0) {
            bail!("--noise must be a finite standard deviation >= 0 (got {})", self.noise);
        }
        if self.noise > 0.0 && self.policy != Policy::Expert {
            bail!("--noise only applies to --policy expert");
        }
        Ok(Plan { envs: self.envs, threads, seconds: self.seconds, policy: self.policy, chunk: self.chunk })
    }
}

/// Episode statistics of the finished episodes.
#[derive(Default)]
struct Episodes {
    finished: u64,
    successes: u64,
    lifted: u64,
    terminated: u64,
    bad_action: u64,
    bad_state: u64,
}

impl Episodes {
    fn success_rate(&self) -> Option<f64> {
        (self.finished > 0).then(|| self.successes as f64 / self.finished as f64)
    }
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let plan = args.plan()?;
    let cfg = shared::config::RunConfig::resolve("default", None, &args.set)?.env;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(plan.threads)
        .thread_name(|i| format!("sim-{i}"))
        .build()
        .context("cannot start the thread pool")?;
    let load_start = super::machine::load_average();
    // The pace on a pool thread: with one thread, the one that steps.
    let pace_start = pool.install(super::machine::pace);
    // The whole loop runs on a pool thread: handing every step from the main thread to the pool
    // would cost two thread wake-ups (~40 µs each on this VM) per step.
    let measured = pool.install(|| measure(&plan, &args, &cfg))?;
    let load = (load_start, super::machine::load_average());
    let report = Report { plan: &plan, args: &args, cfg: &cfg, m: &measured, load, pace: (pace_start, pool.install(super::machine::pace)) };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report.json())?);
    } else {
        report.print();
    }
    Ok(())
}

/// What one run measured.
struct Measured {
    wall: f64,
    /// CPU time of the whole process over the measured window (s), if the OS reports it.
    cpu: Option<f64>,
    env_steps: u64,
    policy: Duration,
    step: Duration,
    stages: StageTimes,
    episodes: Episodes,
}

/// Builds the envs and the policy, warms up, then steps for `plan.seconds`.
fn measure(plan: &Plan, args: &Args, cfg: &EnvConfig) -> anyhow::Result<Measured> {
    let mut batch = match &args.urdf {
        Some(path) => BatchEnv::with_urdf(cfg, path, plan.envs, args.seed),
        None => BatchEnv::new(cfg, plan.envs, args.seed),
    }?;
    let mut expert = (plan.policy == Policy::Expert).then(|| Expert::new(cfg, batch.model(), plan.envs, args.seed, args.noise));
    let mut rng = StdRng::seed_from_u64(args.seed ^ 0xbe_4c4d);
    let mut actions = vec![0.0f32; plan.envs * plan.chunk * ACT_DIM];

    let mut progress = BenchProgress::new(plan.seconds);
    let warmup = Duration::from_secs_f64((plan.seconds * 0.1).min(1.0));
    let mut measuring = false;
    let mut start = Instant::now();
    let mut cpu_start = None;
    let (mut env_steps, mut policy_time, mut step_time) = (0u64, Duration::ZERO, Duration::ZERO);
    let mut episodes = Episodes::default();
    loop {
        if !measuring && start.elapsed() >= warmup {
            // Start the clock: everything before was warm-up.
            measuring = true;
            start = Instant::now();
            cpu_start = process_cpu_seconds();
            batch.take_stage_times();
            (env_steps, policy_time, step_time) = (0, Duration::ZERO, Duration::ZERO);
            episodes = Episodes::default();
        }
        if measuring && start.elapsed().as_secs_f64() >= plan.seconds {
            break;
        }

        let t0 = Instant::now();
        match expert.as_mut() {
            Some(e) => e.act(&batch.buffers().obs, &mut actions),
            None => actions.iter_mut().for_each(|a| *a = rng.random_range(-1.0..=1.0)),
        }
        let t1 = Instant::now();
        batch.step_chunk(&actions, plan.chunk, 1.0);
        let t2 = Instant::now();
        policy_time += t1 - t0;
        step_time += t2 - t1;

        let b = batch.buffers();
        env_steps += b.steps.iter().map(|&s| u64::from(s)).sum::<u64>();
        for i in 0..plan.envs {
            if b.done(i) {
                episodes.finished += 1;
                episodes.successes += u64::from(b.ep_success[i]);
                episodes.lifted += u64::from(b.ep_lifted[i]);
                episodes.terminated += u64::from(b.terminated[i]);
                episodes.bad_action += u64::from(b.bad_action[i]);
                episodes.bad_state += u64::from(b.bad_state[i]);
                if let Some(e) = expert.as_mut() {
                    e.episode_ended(i);
                }
            }
        }
        if measuring {
            progress.update(start.elapsed().as_secs_f64(), env_steps, &episodes);
        }
    }
    let wall = start.elapsed().as_secs_f64();
    let cpu = process_cpu_seconds().zip(cpu_start).map(|(end, start)| end - start);
    progress.finish();
    Ok(Measured { wall, cpu, env_steps, policy: policy_time, step: step_time, stages: batch.take_stage_times(), episodes })
}

/// User + system CPU time of this process so far (s), from `/proc/self/stat` (10 ms ticks).
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// The report of one run.
struct Report<'a> {
    plan: &'a Plan,
    args: &'a Args,
    cfg: &'a EnvConfig,
    m: &'a Measured,
    load: (Option<f64>, Option<f64>),
    /// [`super::machine::pace`] before and after the run.
    pace: (serde_json::Value, serde_json::Value),
}

impl Report<'_> {
    fn env_steps_per_s(&self) -> f64 {
        self.m.env_steps as f64 / self.m.wall
    }

    /// Core-µs per control step of one env.
    fn us_per_env_step(&self) -> f64 {
        1e6 * self.plan.threads as f64 / self.env_steps_per_s()
    }

    /// Fraction of the env stages' CPU time spent in each stage.
    fn stage_fractions(&self) -> [(&'static str, f64); 5] {
        let s = &self.m.stages;
        let total = s.total_ns().max(1) as f64;
        [
            ("apply_action", s.apply_action_ns as f64 / total),
            ("physics", s.physics_ns as f64 / total),
            ("observe", s.observe_ns as f64 / total),
            ("reward", s.reward_ns as f64 / total),
            ("reset", s.reset_ns as f64 / total),
        ]
    }

    /// CPU time of the env stages over the thread time of the step calls.
    fn parallel_efficiency(&self) -> f64 {
        self.m.stages.total_ns() as f64 * 1e-9 / (self.m.step.as_secs_f64() * self.plan.threads as f64)
    }

    fn json(&self) -> serde_json::Value {
        let s = &self.m.stages;
        let e = &self.m.episodes;
        let secs = |ns: u64| ns as f64 * 1e-9;
        serde_json::json!({
            "policy": match self.plan.policy { Policy::Random => "random", Policy::Expert => "expert" },
            "envs": self.plan.envs,
            "threads": self.plan.threads,
            "chunk": self.plan.chunk,
            "seed": self.args.seed,
            "set": self.args.set,
            "urdf": self.args.urdf.as_ref().map(|p| p.display().to_string()),
            "wall_s": self.m.wall,
            "env_steps": self.m.env_steps,
            "env_steps_per_s": self.env_steps_per_s(),
            "env_steps_per_s_per_thread": self.env_steps_per_s() / self.plan.threads as f64,
            "physics_steps_per_s": self.env_steps_per_s() * self.cfg.decimation as f64,
            "us_per_env_step": self.us_per_env_step(),
            "us_per_physics_step": self.us_per_env_step() / self.cfg.decimation as f64,
            "cpu_s": self.m.cpu,
            "env_steps_per_cpu_s": self.m.cpu.map(|c| self.m.env_steps as f64 / c),
            "episodes": e.finished,
            "successes": e.successes,
            "success_rate": e.success_rate(),
            "success_threshold_m": self.cfg.success_threshold,
            "lifted": e.lifted,
            "terminated": e.terminated,
            "bad_action_resets": e.bad_action,
            "bad_state_resets": e.bad_state,
            "stages": {
                "env_cpu_s": {
                    "apply_action": secs(s.apply_action_ns),
                    "physics": secs(s.physics_ns),
                    "observe": secs(s.observe_ns),
                    "reward": secs(s.reward_ns),
                    "reset": secs(s.reset_ns),
                },
                "env_cpu_fraction": self.stage_fractions().iter().map(|(k, v)| ((*k).to_owned(), serde_json::json!(v))).collect::<serde_json::Map<_, _>>(),
                "policy_wall_s": self.m.policy.as_secs_f64(),
                "step_wall_s": self.m.step.as_secs_f64(),
                "parallel_efficiency": self.parallel_efficiency(),
            },
            "loadavg_1min": { "start": self.load.0, "end": self.load.1 },
            "pace": { "start": self.pace.0, "end": self.pace.1 },
            "cpu": super::machine::cpu(),
        })
    }

    fn print(&self) {
        let e = &self.m.episodes;
        let p = self.plan;
        println!("bench sim: {} envs, {} threads, {:?} policy, chunk {}, {:.1} s", p.envs, p.threads, p.policy, p.chunk, self.m.wall);
        println!("  env-steps/s        {:>10.0}   ({:.0} per thread)", self.env_steps_per_s(), self.env_steps_per_s() / p.threads as f64);
        println!("  physics-steps/s    {:>10.0}", self.env_steps_per_s() * self.cfg.decimation as f64);
        println!(
            "  µs per env-step    {:>10.2}   (core time; {:.2} per physics step)",
            self.us_per_env_step(),
            self.us_per_env_step() / self.cfg.decimation as f64
        );
        if let Some(cpu) = self.m.cpu {
            println!(
                "  env-steps/CPU-s    {:>10.0}   (process CPU time {cpu:.1} s: immune to waiting for a busy core)",
                self.m.env_steps as f64 / cpu
            );
        }
        match e.success_rate() {
            Some(r) => println!(
                "  episodes           {:>10}   success {:.1}% (within {} m), lifted {}, dropped {}",
                e.finished,
                100.0 * r,
                self.cfg.success_threshold,
                e.lifted,
                e.terminated
            ),
            None => println!("  episodes           {:>10}   (run longer than 5 s of simulated time per env to finish one)", 0),
        }
        if e.bad_action + e.bad_state > 0 {
            println!("  resets             bad action {}, bad state {}", e.bad_action, e.bad_state);
        }
        println!(
            "  time: step {:.2} s wall, policy {:.2} s wall, parallel efficiency {:.0}%",
            self.m.step.as_secs_f64(),
            self.m.policy.as_secs_f64(),
            100.0 * self.parallel_efficiency()
        );
        let fractions: Vec<String> = self.stage_fractions().iter().map(|(k, v)| format!("{k} {:.1}%", 100.0 * v)).collect();
        println!("  env stages (CPU): {}", fractions.join(", "));
        let fmt = |l: Option<f64>| l.map_or("?".to_owned(), |v| format!("{v:.2}"));
        println!("  load average (1 min): {} at start, {} at end", fmt(self.load.0), fmt(self.load.1));
        let share = |p: &serde_json::Value| p["l1_fma_of_peak"].as_f64().map_or("?".to_owned(), |v| format!("{:.0}%", 100.0 * v));
        println!(
            "  pace: FMAs fed from L1 at {} of the FMA peak at start, {} at end ({})",
            share(&self.pace.0),
            share(&self.pace.1),
            super::machine::PACE_HINT
        );
        println!("  cpu: {}", super::machine::cpu_line());
    }
}

/// The progress line on stderr: an indicatif bar on a terminal, a plain line every second
/// otherwise.
struct BenchProgress {
    bar: Option<ProgressBar>,
    seconds: f64,
    last_plain: Instant,
}

impl BenchProgress {
    fn new(seconds: f64) -> Self {
        let bar = std::io::stderr().is_terminal().then(|| {
            let b = ProgressBar::with_draw_target(Some((seconds * 10.0) as u64), ProgressDrawTarget::stderr_with_hz(4));
            b.set_style(ProgressStyle::with_template("bench sim [{bar:30}] {msg}").expect("valid template").progress_chars("=> "));
            b
        });
        Self { bar, seconds, last_plain: Instant::now() }
    }

    fn update(&mut self, elapsed: f64, env_steps: u64, e: &Episodes) {
        let rate = env_steps as f64 / elapsed.max(1e-9);
        let success = e.success_rate().map_or("-".to_owned(), |r| format!("{:.1}%", 100.0 * r));
        let line =
            format!("{elapsed:.1}/{:.1} s  {:.1}k env-steps/s  episodes {}  success {success}", self.seconds, rate / 1e3, e.finished);
        if let Some(b) = &self.bar {
            b.set_position((elapsed * 10.0) as u64);
            b.set_message(line);
        } else if self.last_plain.elapsed() >= Duration::from_secs(1) {
            self.last_plain = Instant::now();
            eprintln!("bench sim: {line}");
        }
    }

    fn finish(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
    }
}
