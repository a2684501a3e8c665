//! `liftrl bench policy`: throughput of the transformer actor-critic on this machine.
//!
//! Two measurements, each repeated and reported as the median (with the spread):
//! - **inference**: [`ActorCritic::act`] on a batch of observations — sample a whole chunk
//!   autoregressively, its log-probability and V(s) — in chunks/s (one chunk per observation);
//! - **training**: one PPO minibatch step, the learner's own (`Ppo::train_minibatch`, with the
//!   default config's loss settings) — teacher-forced forward, Gaussian log π(chunk), clipped
//!   surrogate, entropy bonus, clipped value loss, backward, gradient clipping, AdamW — in
//!   samples/s.
//!
//! GFLOP/s are the model's counted matmul + attention FLOPs ([`ActorCritic::flops`]) times the
//! rate, next to the machine's peak: the f32 GFLOP/s of fused multiply-adds at the vector width
//! the loops run with, measured on the pool just before each timed run ([`shared::nn::simd_peak`];
//! the clock and the FMA units' width are not known in a VM, so the peak is not computed from
//! them), times the threads. The share of the peak is taken run by run, each run against the
//! peak measured right before it, so that a neighbour slowing the machine for a while slows both
//! sides of the ratio; its median and spread are reported. Beside the peak, before each run, the
//! same FMAs with one operand loaded from L1 ([`shared::nn::simd_l1_rate`]): its share of the
//! peak (`l1_fma_of_peak`) is the host's pace — on the first-generation EPYC ~1.0 when the core's
//! caches serve us alone, 0.6–0.7 when something else shares them (most likely another tenant's
//! hyperthread) — and the model's rates follow it there while the peak does not (other CPUs:
//! [`super::machine::pace`]).
//! Progress goes to stderr, the result to stdout.

use std::time::{Duration, Instant};

use anyhow::Context;
use rand::{Rng, SeedableRng};
use shared::nn::{ActMode, ActorCritic, InferWorkspace, ModelConfig};

/// Time transformer inference (chunks/s) and a PPO training step (samples/s).
///
/// Runs on a rayon pool of `--threads` threads; the batch is split between them. Timings are
/// noisy when other processes use the cores: each figure is the median of `--repeat` runs, the
/// report includes the load average, and every rate is also given per CPU-second of this
/// process (what an idle machine would show, roughly). Before each run it measures the FMA peak
/// and the same FMAs fed from the L1 cache: their ratio (`l1_fma_of_peak`, ~1.0 on a
/// first-generation EPYC core whose caches serve us alone) falls to 0.6–0.7 when something else
/// shares the core (most likely another tenant's hyperthread), and the model's rates fall with
/// it: compare runs taken at the same pace (the one Zen 5 host measured read ~0.5 throughout).
///
/// Example: `liftrl bench policy --preset small --batch 64 --threads 1 --json`
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Model preset: `small` (d 64, ff 128) or `base` (d 128, ff 256); both 4 heads, 2+2 layers.
    #[arg(long, default_value = "small", value_parser = ["small", "base"])]
    preset: String,
    /// Actions per chunk (k), 1..=16.
    #[arg(long, default_value_t = 4)]
    chunk_len: usize,
    /// Inference batch: observations per `act` call.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Training minibatch (samples per PPO step).
    #[arg(long, default_value_t = 512)]
    minibatch: usize,
    /// Threads of the rayon pool (= shards the batch is split into).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Seconds per timed run.
    #[arg(long, default_value_t = 1.0)]
    seconds: f64,
    /// Timed runs per measurement; the median is reported.
    #[arg(long, default_value_t = 5)]
    repeat: usize,
    /// Only measure inference.
    #[arg(long, conflicts_with = "train_only")]
    infer_only: bool,
    /// Only measure training.
    #[arg(long)]
    train_only: bool,
    /// Also write the timed model (its initial weights and observation statistics) as a
    /// checkpoint, for a peer to time the same model (`bench/peers/torch_policy.py`).
    #[arg(long, value_name = "PATH")]
    save_model: Option<std::path::PathBuf>,
    /// Training: which part of the model the PPO step trains (`ppo.trainable`): the backward
    /// pass of `last-block` and `heads` stops at the frozen blocks.
    #[arg(long, value_enum, default_value_t = TrainablePart::All)]
    trainable: TrainablePart,
    /// Training: add the KL-to-prior term with this β (`ppo.kl_prior_coef`; the prior is the
    /// timed model itself, its μ and σ evaluated once beforehand, as the learner does per update).
    #[arg(long, default_value_t = 0.0)]
    kl_prior_coef: f32,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

/// `ppo.trainable` on the command line.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum TrainablePart {
    /// Every tensor.
    All,
    /// The last decoder block and the heads.
    LastBlock,
    /// The heads.
    Heads,
}

impl TrainablePart {
    fn config(self) -> shared::config::Trainable {
        match self {
            Self::All => shared::config::Trainable::All,
            Self::LastBlock => shared::config::Trainable::LastBlock,
            Self::Heads => shared::config::Trainable::Heads,
        }
    }
}

/// Median and spread of one measurement, per wall-clock second and per CPU second.
struct Rate {
    median: f64,
    min: f64,
    max: f64,
    /// Median items per CPU-second of this process (all threads), if measurable.
    cpu_median: Option<f64>,
    /// Each run's items per second, in run order.
    runs: Vec<f64>,
    /// The FMA peak (GFLOP/s per thread) measured just before each run, in run order.
    peaks: Vec<f64>,
    /// The L1-fed FMA rate ([`shared::nn::simd_l1_rate`], GFLOP/s per thread) measured just
    /// before each run, after its peak, in run order.
    l1: Vec<f64>,
}

impl Rate {
    /// The median peak measured before the runs (GFLOP/s per thread).
    fn peak(&self) -> f64 {
        median(self.peaks.clone()).0
    }

    /// Each run's share of the peak measured just before it (`flops` per item, on `threads`
    /// threads): median, min, max.
    fn of_peak(&self, flops: u64, threads: usize) -> (f64, f64, f64) {
        median(self.runs.iter().zip(&self.peaks).map(|(r, p)| r * flops as f64 / 1e9 / (p * threads as f64)).collect())
    }
}

fn median(mut v: Vec<f64>) -> (f64, f64, f64) {
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2], v[0], v[v.len() - 1])
}

/// CPU time of every thread of this process, in seconds (`/proc/self/task/*/schedstat`:
/// nanoseconds on a CPU), where available.
fn cpu_seconds() -> Option<f64> {
    let mut ns = 0u64;
    for task in std::fs::read_dir("/proc/self/task").ok()? {
        let stat = std::fs::read_to_string(task.ok()?.path().join("schedstat")).ok()?;
        ns += stat.split_whitespace().next()?.parse::<u64>().ok()?;
    }
    Some(ns as f64 * 1e-9)
}

/// Runs `step` (which handles `units` items) repeatedly for `seconds`, `repeat` times, after a
/// warm-up, each run after a measurement of the FMA peak on this thread; returns the rates of
/// the runs and the peaks.
fn measure(what: &str, units: usize, seconds: f64, repeat: usize, mut step: impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<Rate> {
    let warm = Instant::now();
    while warm.elapsed() < Duration::from_secs_f64((seconds / 4.0).min(0.5)) {
        step()?;
    }
    let (mut wall, mut cpu) = (Vec::with_capacity(repeat), Vec::with_capacity(repeat));
    let (mut peaks, mut l1) = (Vec::with_capacity(repeat), Vec::with_capacity(repeat));
    for r in 0..repeat {
        peaks.push(shared::nn::simd_peak());
        l1.push(shared::nn::simd_l1_rate());
        let (t0, c0, mut n) = (Instant::now(), cpu_seconds(), 0usize);
        while t0.elapsed().as_secs_f64() < seconds {
            step()?;
            n += 1;
        }
        let rate = (n * units) as f64 / t0.elapsed().as_secs_f64();
        let cpu_rate = c0.zip(cpu_seconds()).map(|(a, b)| (n * units) as f64 / (b - a).max(1e-9));
        eprintln!(
            "  {what} run {}/{repeat}: {rate:.0}/s wall, {}/s CPU ({n} calls; just before: FMA peak {:.1}, fed from L1 {:.1} GFLOP/s per thread)",
            r + 1,
            cpu_rate.map_or("?".into(), |c| format!("{c:.0}")),
            peaks[r],
            l1[r]
        );
        wall.push(rate);
        cpu.extend(cpu_rate);
    }
    let (median_w, min, max) = median(wall.clone());
    let cpu_median = (cpu.len() == repeat).then(|| median(cpu).0);
    Ok(Rate { median: median_w, min, max, cpu_median, runs: wall, peaks, l1 })
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.batch > 0 && args.minibatch > 0, "--batch and --minibatch must be positive");
    anyhow::ensure!(args.threads > 0, "--threads must be positive");
    anyhow::ensure!(args.repeat > 0 && args.seconds > 0.0, "--repeat and --seconds must be positive");
    let cfg = ModelConfig::preset(&args.preset, args.chunk_len).context("invalid model options")?;
    let mut model = ActorCritic::new(cfg, 0)?;
    let pool = rayon::ThreadPoolBuilder::new().num_threads(args.threads).build().context("building the thread pool")?;
    let (k, a) = (args.chunk_len, shared::layout::ACT_DIM);
    let obs_dim = shared::layout::OBS_DIM;
    let flops = model.flops();
    let load = super::machine::load_average();
    eprintln!(
        "bench policy: preset {} (k = {k}, {} params), batch {}, minibatch {}, {} thread(s), load average {}, {}",
        args.preset,
        model.num_params(),
        args.batch,
        args.minibatch,
        args.threads,
        load.map_or("unknown".into(), |l| format!("{l:.2}")),
        super::machine::cpu_line()
    );

    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    // Synthetic inputs (unit variance): only the shapes matter for timing.
    let mut uniform = |n: usize, scale: f32| -> Vec<f32> { (0..n).map(|_| scale * rng.random_range(-1.7f32..1.7)).collect() };
    // Observations of the right scale for a normaliser that has seen them.
    let warm_obs = uniform(1024 * obs_dim, 1.0);
    model.obs_norm_mut().update(&warm_obs);
    if let Some(path) = &args.save_model {
        shared::nn::checkpoint::save(path, &model, None).with_context(|| format!("--save-model {}", path.display()))?;
        eprintln!("wrote the timed model to {}", path.display());
    }

    let infer = if args.train_only {
        None
    } else {
        let b = args.batch;
        let obs = uniform(b * obs_dim, 1.0);
        let mut ws = InferWorkspace::with_threads(&model, b, args.threads);
        let (mut act, mut logp, mut value) = (vec![0.0; b * k * a], vec![0.0; b], vec![0.0; b]);
        let mut sample_rng = rand::rngs::StdRng::seed_from_u64(2);
        eprintln!("inference (sample + log π + V), batch {b}:");
        let rate = pool.install(|| {
            measure("inference", b, args.seconds, args.repeat, || {
                model.act(&mut ws, &obs, ActMode::Sample(&mut sample_rng), &mut act, &mut logp, &mut value)?;
                Ok(())
            })
        })?;
        Some(rate)
    };

    let train = if args.infer_only {
        None
    } else {
        let b = args.minibatch;
        let obs = uniform(b * obs_dim, 1.0);
        let adv = uniform(b, 1.0);
        let returns = uniform(b, 1.0);
        // Old log-probabilities and values from the model itself, as in a rollout.
        let (mut actions, mut logp_old, mut v_old) = (vec![0.0; b * k * a], vec![0.0; b], vec![0.0; b]);
        let mut iws = InferWorkspace::with_threads(&model, b, args.threads);
        let mut sample_rng = rand::rngs::StdRng::seed_from_u64(3);
        pool.install(|| model.act(&mut iws, &obs, ActMode::Sample(&mut sample_rng), &mut actions, &mut logp_old, &mut v_old))?;
        // The learner's own minibatch step (`learner::ppo::Ppo::train_minibatch`): a PPO whose
        // capacity is one minibatch of `b` samples, the run config's loss settings.
        let mut rc = shared::config::RunConfig { model: model.config().clone(), ..Default::default() };
        (rc.pipeline.workers, rc.pipeline.envs_per_worker, rc.pipeline.learner_threads) = (1, b, args.threads);
        (rc.ppo.steps_per_env, rc.ppo.minibatches) = (k, 1);
        (rc.ppo.trainable, rc.ppo.kl_prior_coef) = (args.trainable.config(), args.kl_prior_coef);
        rc.validate().context("the benchmark's PPO config")?;
        let prior = (args.kl_prior_coef > 0.0).then(|| model.clone());
        let (mut prior_mu, mut prior_log_std) = (Vec::new(), Vec::new());
        if let Some(p) = &prior {
            let mut ws = shared::nn::TrainWorkspace::with_threads(p, b, args.threads);
            let h = pool.install(|| p.forward_train(&mut ws, &obs, &actions, false))?;
            (prior_mu, prior_log_std) = (h.mu.to_vec(), h.log_std.to_vec());
        }
        let mut ppo = learner::ppo::Ppo::from_models(&rc, model.clone(), prior)?;
        let mb = learner::ppo::Minibatch {
            obs: &obs,
            actions: &actions,
            logp_old: &logp_old,
            v_old: &v_old,
            advantages: &adv,
            returns: &returns,
            prior_mu: &prior_mu,
            prior_log_std: &prior_log_std,
        };
        eprintln!("training (PPO minibatch step), minibatch {b}:");
        let rate = pool.install(|| {
            measure("training", b, args.seconds, args.repeat, || {
                ppo.train_minibatch(&mb)?;
                Ok(())
            })
        })?;
        Some(rate)
    };

    let simd = shared::nn::simd_level_name();
    let peak = median(infer.iter().chain(&train).flat_map(|r| r.peaks.iter().copied()).collect()).0;
    // The host's pace: each run's L1-fed FMA rate against the peak measured just before it.
    let runs = || infer.iter().chain(&train).flat_map(|r| r.peaks.iter().zip(&r.l1));
    let l1_rate = median(runs().map(|(_, l)| *l).collect()).0;
    let (l1_share, l1_share_min, l1_share_max) = median(runs().map(|(p, l)| l / p).collect());
    let gflops = |rate: &Rate, per: u64| rate.median * per as f64 / 1e9;
    if args.json {
        let mut o = serde_json::json!({
            "preset": args.preset,
            "chunk_len": k,
            "params": model.num_params(),
            "batch": args.batch,
            "minibatch": args.minibatch,
            "threads": args.threads,
            "repeat": args.repeat,
            "seconds": args.seconds,
            "load_avg_1m": load,
            "cpu": super::machine::cpu(),
            "simd": simd,
            "peak_gflops_per_thread": peak,
            "l1_fma_gflops_per_thread": l1_rate,
            "l1_fma_of_peak": l1_share,
            "l1_fma_of_peak_min": l1_share_min,
            "l1_fma_of_peak_max": l1_share_max,
            "flops_per_chunk": flops.infer_per_chunk,
            "flops_per_train_sample": flops.train_step_per_sample,
            "trainable": serde_json::to_value(args.trainable.config())?,
            "kl_prior_coef": args.kl_prior_coef,
        });
        if let Some(r) = &infer {
            o["infer_chunks_per_s"] = r.median.into();
            o["infer_chunks_per_cpu_s"] = r.cpu_median.into();
            o["infer_chunks_per_s_min"] = r.min.into();
            o["infer_chunks_per_s_max"] = r.max.into();
            o["infer_gflops"] = gflops(r, flops.infer_per_chunk).into();
            let (share, lo, hi) = r.of_peak(flops.infer_per_chunk, args.threads);
            o["infer_peak_gflops_per_thread"] = r.peak().into();
            (o["infer_of_peak"], o["infer_of_peak_min"], o["infer_of_peak_max"]) = (share.into(), lo.into(), hi.into());
        }
        if let Some(r) = &train {
            o["train_samples_per_s"] = r.median.into();
            o["train_samples_per_cpu_s"] = r.cpu_median.into();
            o["train_samples_per_s_min"] = r.min.into();
            o["train_samples_per_s_max"] = r.max.into();
            // The FLOP count is the full step's: a partial backward does less, so no GFLOP/s.
            if args.trainable == TrainablePart::All {
                o["train_gflops"] = gflops(r, flops.train_step_per_sample).into();
                let (share, lo, hi) = r.of_peak(flops.train_step_per_sample, args.threads);
                o["train_peak_gflops_per_thread"] = r.peak().into();
                (o["train_of_peak"], o["train_of_peak_min"], o["train_of_peak_max"]) = (share.into(), lo.into(), hi.into());
            }
        }
        println!("{o}");
    } else {
        let pct = |r: &Rate, per: u64| {
            let (share, lo, hi) = r.of_peak(per, args.threads);
            let peak_all = r.peak() * args.threads as f64;
            format!(
                " ({:.0}% [{:.0} – {:.0}] of {peak_all:.0} GFLOP/s, the {simd} FMA peak measured before each run)",
                100.0 * share,
                100.0 * lo,
                100.0 * hi
            )
        };
        println!("preset {} k={k} ({} params), {} thread(s)", args.preset, model.num_params(), args.threads);
        if let Some(r) = &infer {
            let g = gflops(r, flops.infer_per_chunk);
            println!(
                "inference  batch {:>5}: {:>9.0} chunks/s  [{:.0} – {:.0}]  {g:.1} GFLOP/s{}; {} chunks per CPU-second",
                args.batch,
                r.median,
                r.min,
                r.max,
                pct(r, flops.infer_per_chunk),
                r.cpu_median.map_or("?".into(), |c| format!("{c:.0}"))
            );
        }
        if let Some(r) = &train {
            let g = gflops(r, flops.train_step_per_sample);
            let gf = if args.trainable == TrainablePart::All {
                format!("  {g:.1} GFLOP/s{}", pct(r, flops.train_step_per_sample))
            } else {
                format!(" (trainable: {:?})", args.trainable)
            };
            println!(
                "training   batch {:>5}: {:>9.0} samples/s [{:.0} – {:.0}]{gf}; {} samples per CPU-second",
                args.minibatch,
                r.median,
                r.min,
                r.max,
                r.cpu_median.map_or("?".into(), |c| format!("{c:.0}"))
            );
        }
        println!(
            "the core fed its FMA units from L1 at {l1_rate:.1} GFLOP/s per thread, {:.0}% [{:.0} – {:.0}] of the peak ({})",
            100.0 * l1_share,
            100.0 * l1_share_min,
            100.0 * l1_share_max,
            super::machine::PACE_HINT
        );
    }
    Ok(())
}
