//! `liftrl bench pipeline`: end-to-end env-steps/s of the multi-process pipeline, against the
//! same simulator + policy in one process, measured in the same command.
//!
//! The pipeline part starts W simworkers, the actor and a learner that consumes and accounts
//! for every rollout segment and publishes a new policy version per iteration (so hot-swaps
//! and the policy-lag bound run at full rate) but skips the gradient step — the comparison is
//! about collection, which is what the transport can slow down. The single-process part steps
//! the same W × E envs on a rayon pool of all cores and runs the same model for every worker's
//! batch between chunks, with no IPC.
//!
//! Stage times come from the timestamps in the sample headers (see
//! `learner::metrics::StageSums`); payload bytes copied come from the producers' copy counters
//! in the same headers.

use std::ffi::OsString;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use rand::SeedableRng;
use shared::config::RunConfig;
use shared::layout::{ACT_DIM, OBS_DIM};
use shared::nn::{ActMode, ActorCritic, InferWorkspace};
use shared::rundir::RunDir;
use simworker::batch::BatchEnv;

use crate::launch::{Launched, Learner, Topology};

/// Measure the whole pipeline's env-steps/s and compare it with one process.
#[derive(clap::Args, Debug)]
#[command(after_help = AFTER_HELP)]
pub struct Args {
    /// Simworker processes.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Envs per simworker.
    #[arg(long, default_value_t = 64)]
    envs: usize,
    /// Seconds measured, for each of the two parts (after a warm-up that is not counted).
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Warm-up seconds before measuring.
    #[arg(long, default_value_t = 3.0)]
    warmup: f64,
    /// The last this many workers run as on another host: behind a bridge pair over zenoh on
    /// loopback, in their own iceoryx2 domain (`liftrl workers`), as two machines would.
    #[arg(long, default_value_t = 0)]
    remote: usize,
    /// Override one config value (repeatable), e.g. `--set model.chunk_len=8`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Print one JSON object on stdout instead of the table.
    #[arg(long)]
    json: bool,
}

const AFTER_HELP: &str = "\
Env-steps are control steps summed over all envs. efficiency = pipeline env-steps/s divided by
the single-process env-steps/s of the same envs and model on the same cores, where both stages
use every core (physics on all threads, then one inference batch of all W × E observations on
all threads). Stage times are
process time per env step, from the sample headers: physics and waiting in the workers,
inference in the actor, transport = both legs between worker and actor including the wake-ups
and the time a step batch queues while the actor answers another worker.
payload_bytes_copied_per_env_step counts the bytes the producers copy into their loaned samples
from memory of their own, incremented where the copies happen: the workers' observation parts
taken unchanged from the env state and the per-env outcome scalars, the actor's actions, log π
and V (computed in its workspace, then copied in). The learner's copies out of the samples
(minibatch gathers) are `data/learner_copied_bytes` in a training run's metrics.csv (this
benchmark's learner only accounts). The weights published once per update are reported
separately. round_trip_us_per_chunk is what a worker waits per chunk for its actions (both
transport legs, the actor's inference, queueing behind other workers).

With --remote N the last N workers run behind the bridge (zenoh over TCP on loopback, a second
iceoryx2 domain): wire_bytes_per_remote_env_step counts the bytes bridge A put on and took from
the network (its counters, written when it stops) per env step of the remote workers. Compare
`--remote` with the same run without it for what the bridge costs.

Examples:
  liftrl bench pipeline --workers 2 --envs 64 --seconds 10 --json
  liftrl bench pipeline --workers 2 --envs 64 --remote 2 --json";

/// Runs `liftrl bench pipeline`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.workers == 0 || args.envs == 0 {
        bail!("--workers and --envs must be at least 1");
    }
    if !(args.seconds > 0.0 && args.warmup >= 0.0) {
        bail!("--seconds must be positive and --warmup non-negative");
    }
    if args.remote > args.workers {
        bail!("--remote {}: at most --workers ({})", args.remote, args.workers);
    }
    let mut overrides = args.set.clone();
    overrides.push(format!("pipeline.workers={}", args.workers));
    overrides.push(format!("pipeline.envs_per_worker={}", args.envs));
    overrides.push("run.iterations=1000000000".into());
    overrides.push("run.checkpoint_every=0".into());
    if args.remote > 0 {
        let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
        overrides.push(format!("pipeline.remote_workers={}", args.remote));
        overrides.push(format!("pipeline.remote_listen=tcp/127.0.0.1:{port}"));
    }
    let cfg = RunConfig::resolve("default", None, &overrides)?;

    let tmp = std::env::temp_dir().join(format!("liftrl-bench-pipeline-{}", std::process::id()));
    let run = RunDir::new(tmp.join("run"));
    run.create().with_context(|| format!("cannot create {}", run.root().display()))?;
    cfg.save(&run.config())?;
    let result = measure(&args, &cfg, &run);
    if std::env::var_os("LIFTRL_KEEP_BENCH").is_none() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    let report = result?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_table(&report);
    }
    Ok(())
}

fn measure(args: &Args, cfg: &RunConfig, run: &RunDir) -> anyhow::Result<serde_json::Value> {
    let stop = crate::launch::stop_flag()?;
    eprintln!(
        "bench pipeline: {} workers × {} envs, k = {}: pipeline for {:.0} s ...",
        args.workers,
        args.envs,
        cfg.model.chunk_len,
        args.warmup + args.seconds
    );
    let pipe = pipeline(args, cfg, run, &stop)?;
    eprintln!("bench pipeline: the same envs and model in one process for {:.0} s ...", args.warmup + args.seconds);
    let single = single_process(args, cfg)?;
    let efficiency = pipe.env_steps_per_s / single;
    let chunks = pipe.env_steps as f64 / (args.envs * cfg.model.chunk_len) as f64;
    let per_step = |s: f64| 1e6 * s / pipe.env_steps.max(1) as f64;
    let flat_bytes = ActorCritic::new(cfg.model.clone(), 0)?.flat_len() * std::mem::size_of::<f32>();
    Ok(serde_json::json!({
        "env_steps_per_s": pipe.env_steps_per_s,
        "single_process_env_steps_per_s": single,
        "efficiency": efficiency,
        "payload_bytes_copied_per_env_step": pipe.copied_bytes as f64 / pipe.env_steps.max(1) as f64,
        "policy_lag_mean": pipe.lag_mean,
        "policy_lag_max": pipe.lag_max,
        "stage_us_per_env_step": {
            "physics": per_step(pipe.sim_s),
            "waiting": per_step(pipe.wait_s),
            "inference": per_step(pipe.infer_s),
            "transport": per_step(pipe.transport_s),
        },
        "round_trip_us_per_chunk": 1e6 * pipe.wait_s / chunks.max(1.0),
        "remote_workers": args.remote,
        "wire_bytes_per_remote_env_step": pipe.wire.as_ref().map(|w| (w["sent_bytes"].as_f64().unwrap_or(0.0) + w["received_bytes"].as_f64().unwrap_or(0.0)) / w["env_steps"].as_f64().unwrap_or(0.0).max(1.0)),
        "wire": pipe.wire,
        "weights_bytes_per_update": flat_bytes,
        "updates": pipe.iterations,
        "env_steps": pipe.env_steps,
        "workers": args.workers,
        "envs_per_worker": args.envs,
        "chunk_len": cfg.model.chunk_len,
        "seconds": args.seconds,
        "cores": std::thread::available_parallelism().map_or(1, |n| n.get()),
        "load_average": super::machine::load_average(),
        "cpu": super::machine::cpu(),
    }))
}

/// What the pipeline part measured.
struct Pipe {
    env_steps_per_s: f64,
    env_steps: u64,
    iterations: u64,
    lag_mean: f64,
    lag_max: f64,
    sim_s: f64,
    wait_s: f64,
    infer_s: f64,
    transport_s: f64,
    copied_bytes: u64,
    /// Bridge A's counters (with `--remote`).
    wire: Option<serde_json::Value>,
}

fn pipeline(args: &Args, cfg: &RunConfig, run: &RunDir, stop: &AtomicBool) -> anyhow::Result<Pipe> {
    let learner: Vec<OsString> = vec!["--consume-only".into()];
    let Some(mut launched) = Launched::start(run, cfg, Topology { learner: Learner::Process(learner), actor: Vec::new() }, stop)? else {
        anyhow::bail!("stopped during start-up; nothing was measured");
    };
    // The remote workers' host: `liftrl workers` in its own iceoryx2 domain.
    let host_b = if args.remote > 0 { Some(start_host_b(cfg, run)?) } else { None };
    let t0 = Instant::now();
    let (warm, end) = (Duration::from_secs_f64(args.warmup), Duration::from_secs_f64(args.warmup + args.seconds));
    // (time, iteration, env steps) at the first metrics after the warm-up and after the end.
    let mut first: Option<(Instant, u64, u64)> = None;
    let last: std::cell::Cell<Option<(Instant, u64, u64)>> = std::cell::Cell::new(None);
    let outcome = launched.watch(
        stop,
        || last.get().is_some(),
        |m| {
            let now = Instant::now();
            let el = now.duration_since(t0);
            if el >= warm && first.is_none() {
                first = Some((now, m.iteration, m.env_steps));
            } else if el >= end && first.is_some() {
                last.set(Some((now, m.iteration, m.env_steps)));
            }
        },
    );
    launched.shutdown();
    if let Some(mut b) = host_b {
        // Bridge A told it the run ended; it stops its workers and exits.
        let t = Instant::now();
        while b.try_wait()?.is_none() && t.elapsed() < Duration::from_secs(20) {
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = b.kill();
        let _ = b.wait();
    }
    outcome?;
    let (Some((ta, ia, sa)), Some((tb, ib, sb))) = (first, last.get()) else {
        bail!("the pipeline stopped before the measurement ended (see {})", run.logs().display());
    };
    let rows = read_rows(&run.metrics())?;
    let window: Vec<&std::collections::HashMap<String, String>> =
        rows.iter().filter(|r| r.get("iteration").and_then(|v| v.parse::<u64>().ok()).is_some_and(|i| i > ia && i <= ib)).collect();
    let sum = |c: &str| window.iter().filter_map(|r| r.get(c)?.parse::<f64>().ok()).sum::<f64>();
    let n = window.len().max(1) as f64;
    let lag_max = window.iter().filter_map(|r| r.get("lag/max")?.parse::<f64>().ok()).fold(0.0, f64::max);
    Ok(Pipe {
        env_steps_per_s: (sb - sa) as f64 / (tb - ta).as_secs_f64(),
        env_steps: sb - sa,
        iterations: ib - ia,
        lag_mean: sum("lag/mean") / n,
        lag_max,
        sim_s: sum("perf/sim_s"),
        wait_s: sum("perf/wait_s"),
        infer_s: sum("perf/infer_s"),
        transport_s: sum("perf/transport_s"),
        copied_bytes: sum("data/payload_copied_bytes") as u64,
        wire: (args.remote > 0)
            .then(|| std::fs::read_to_string(bridge::counters_file(run)).ok().and_then(|t| serde_json::from_str(&t).ok()))
            .flatten(),
    })
}

/// Starts `liftrl workers --connect` for the remote slots, as another host would, in an iceoryx2
/// domain of its own; it dies with this process.
fn start_host_b(cfg: &RunConfig, run: &RunDir) -> anyhow::Result<std::process::Child> {
    use std::os::unix::process::CommandExt;
    let exe = std::env::current_exe()?;
    let dir = run.root().with_file_name("host-b");
    let log = std::fs::File::create(run.root().with_file_name("host-b.log"))?;
    let mut cmd = std::process::Command::new(exe);
    cmd.args(["workers", "--connect", &cfg.pipeline.remote_listen, "--run-dir"])
        .arg(&dir)
        .args(["--ipc-domain", &format!("bench{}", std::process::id()), "--connect-timeout", "60"])
        .stdin(std::process::Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log);
    // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    cmd.spawn().context("cannot start `liftrl workers` for the remote slots")
}

/// The same W × E envs and the same model in one process, every stage on all cores: the envs
/// step on the pool's threads, then the model answers all W × E observations in one batch split
/// over the same threads (the stages alternate; they cannot overlap in one loop). Returns
/// env-steps/s.
fn single_process(args: &Args, cfg: &RunConfig) -> anyhow::Result<f64> {
    let (w, e, k) = (args.workers, args.envs, cfg.model.chunk_len);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let mut envs = BatchEnv::new(&cfg.env, w * e, cfg.run.seed)?;
    let model = ActorCritic::new(cfg.model.clone(), cfg.run.seed)?;
    let mut ws = InferWorkspace::with_threads(&model, w * e, threads);
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(cfg.run.seed);
    let (mut actions, mut logp, mut value) = (vec![0.0f32; w * e * k * ACT_DIM], vec![0.0f32; w * e], vec![0.0f32; w * e]);
    let mut obs = vec![0.0f32; w * e * OBS_DIM];
    pool.install(|| {
        let t0 = Instant::now();
        let warm = Duration::from_secs_f64(args.warmup.min(1.0));
        let mut measured: Option<(Instant, u64)> = None;
        let mut steps = 0u64;
        loop {
            obs.copy_from_slice(&envs.buffers().obs);
            model.act(&mut ws, &obs, ActMode::Sample(&mut rng), &mut actions, &mut logp, &mut value)?;
            envs.step_chunk(&actions, k, cfg.ppo.gamma);
            steps += envs.buffers().steps.iter().map(|&s| u64::from(s)).sum::<u64>();
            match measured {
                None if t0.elapsed() >= warm => measured = Some((Instant::now(), steps)),
                Some((tm, s0)) if tm.elapsed().as_secs_f64() >= args.seconds => {
                    return Ok((steps - s0) as f64 / tm.elapsed().as_secs_f64());
                }
                _ => {}
            }
        }
    })
}

fn read_rows(path: &std::path::Path) -> anyhow::Result<Vec<std::collections::HashMap<String, String>>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut lines = text.lines();
    let cols: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    Ok(lines.map(|l| cols.iter().zip(l.split(',')).map(|(c, v)| (c.to_string(), v.to_string())).collect()).collect())
}

fn print_table(r: &serde_json::Value) {
    let f = |k: &str| r[k].as_f64().unwrap_or(f64::NAN);
    let s = &r["stage_us_per_env_step"];
    println!(
        "pipeline        {:>10.0} env-steps/s  ({} workers × {} envs, k = {})",
        f("env_steps_per_s"),
        r["workers"],
        r["envs_per_worker"],
        r["chunk_len"]
    );
    println!("single process  {:>10.0} env-steps/s", f("single_process_env_steps_per_s"));
    println!("efficiency      {:>10.3}", f("efficiency"));
    println!(
        "copied payload  {:>10.1} bytes per env step (weights: {} bytes per update)",
        f("payload_bytes_copied_per_env_step"),
        r["weights_bytes_per_update"]
    );
    println!("policy lag      {:>10.2} mean, {} max", f("policy_lag_mean"), r["policy_lag_max"]);
    println!("round trip      {:>10.0} µs per chunk (a worker waiting for its actions)", f("round_trip_us_per_chunk"));
    if let Some(w) = r["wire_bytes_per_remote_env_step"].as_f64() {
        println!("on the wire     {w:>10.1} bytes per env step of the {} remote workers", r["remote_workers"]);
    }
    for stage in ["physics", "waiting", "inference", "transport"] {
        println!("  {stage:<12}  {:>8.2} µs per env step", s[stage].as_f64().unwrap_or(f64::NAN));
    }
}
