//! `liftrl augment`: seed 2's generative trajectory augmentation — train a generator of
//! demonstration segments, then sample, filter and write an augmented demonstrations file that
//! `pretrain` and `eval` read unchanged.
//!
//! `train` cuts the demonstrations into H-step segments ([`SegmentSpec`]), fits the data
//! normaliser and trains a DDPM or a RealNVP on them in the offline loop
//! ([`learner::offline::run`]). `sample` draws candidates from the generator (or, as the
//! control, copies of real segments with Gaussian jitter), decodes them into observations and
//! actions, runs the env's validity filters and recomputes their rewards
//! ([`simworker::synthetic::SegmentJudge`]), optionally keeps the top fraction by the ArCHer
//! critic's n-step advantage ([`learner::augment::vg`]), and writes the real demonstrations
//! followed by the kept synthetic ones, with their provenance in the metadata.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use learner::augment::ddpm::{BetaSchedule, Ddpm, DdpmConfig, DdpmTrainer};
use learner::augment::generator::{GenTrainer, GenTrainerKind, Generator, GEN_COLUMNS};
use learner::augment::norm::DataNorm;
use learner::augment::realnvp::{FlowConfig, FlowTrainer, RealNvp};
use learner::augment::segment::SegmentSpec;
use learner::augment::vg;
use learner::offline::{self, LoopConfig};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use serde_json::json;
use shared::dataset::{DemoMeta, DemoRef, DemoWriter, Demos, Ending};
use shared::layout::{ACT_DIM, OBS_DIM};
use shared::nn::{checkpoint, InferWorkspace};
use simworker::robot::RobotModel;
use simworker::synthetic::{RealBounds, Reject, SegmentJudge};

use super::eval::{loadavg, pool};
use crate::progress::StepLine;

/// Train a segment generator, or sample an augmented demonstrations file.
#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// Train a generator (DDPM or RealNVP) on H-step segments of demonstrations.
    Train(TrainArgs),
    /// Sample, filter (validity, optionally value-guided) and write augmented demonstrations.
    Sample(SampleArgs),
}

/// The generator family.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Gen {
    /// DDPM (ε-prediction, ancestral sampling).
    Diffusion,
    /// RealNVP (affine couplings).
    Flow,
}

/// The β schedule of the diffusion model.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Schedule {
    /// Cosine ᾱ (Nichol & Dhariwal).
    Cosine,
    /// Linear β (Ho et al.).
    Linear,
}

/// `liftrl augment train`.
#[derive(clap::Args, Debug)]
#[command(after_help = TRAIN_HELP)]
pub struct TrainArgs {
    /// The demonstrations (`liftrl demos`).
    #[arg(long, value_name = "FILE")]
    pub demos: PathBuf,
    /// The generator.
    #[arg(long, value_enum)]
    pub r#gen: Gen,
    /// Output checkpoint (safetensors, kind `ddpm` or `realnvp`).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Control steps per segment H (4 = one chunk transition s, a₁…a₄, s' at k = 4).
    #[arg(long, default_value_t = 4)]
    pub horizon: usize,
    /// Cut a segment at every this many steps of a demonstration.
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Gradient steps.
    #[arg(long, default_value_t = 20_000)]
    pub steps: u64,
    /// Segments per minibatch.
    #[arg(long, default_value_t = 256)]
    pub batch: usize,
    /// Peak learning rate (cosine decay to a tenth).
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f32,
    /// Hidden width of the MLPs [default: 256, at least the segment's floats for diffusion].
    #[arg(long)]
    pub width: Option<usize>,
    /// Residual blocks per MLP [default: 3 diffusion, 2 flow].
    #[arg(long)]
    pub blocks: Option<usize>,
    /// Diffusion: steps T of the noising process.
    #[arg(long, default_value_t = 100)]
    pub diffusion_steps: usize,
    /// Diffusion: β schedule.
    #[arg(long, value_enum, default_value_t = Schedule::Cosine)]
    pub schedule: Schedule,
    /// Flow: affine couplings (even).
    #[arg(long, default_value_t = 8)]
    pub couplings: usize,
    /// Seed of the initialisation and the minibatches.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Threads [default: the machine's cores].
    #[arg(long)]
    pub threads: Option<usize>,
    /// A CSV row every this many steps.
    #[arg(long, default_value_t = 200)]
    pub log_every: u64,
    /// Metrics CSV [default: the output path with `.csv`].
    #[arg(long, value_name = "FILE")]
    pub metrics: Option<PathBuf>,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
    /// No progress display.
    #[arg(long)]
    pub quiet: bool,
}

const TRAIN_HELP: &str = "\
A segment is H control steps of a demonstration: the goal once, the action before it, the state
(joint positions, velocities, cube position) at each of its H+1 observations and its H actions.
The loss is the ε-MSE (diffusion) or the negative log-likelihood per dimension (flow).

Examples:
  liftrl augment train --demos data/demos.mcap --gen diffusion --out gen/ddpm.safetensors
  liftrl augment train --demos data/demos.mcap --gen flow --steps 10000 --out gen/flow.safetensors";

/// `liftrl augment sample`.
#[derive(clap::Args, Debug)]
#[command(after_help = SAMPLE_HELP)]
pub struct SampleArgs {
    /// The real demonstrations (written first to the output; their statistics bound the
    /// action filter).
    #[arg(long, value_name = "FILE")]
    pub demos: PathBuf,
    /// The generator (`augment train`). Without it, `--jitter` makes the synthetic segments.
    #[arg(long, value_name = "CHECKPOINT", required_unless_present = "jitter")]
    pub model: Option<PathBuf>,
    /// Control: copies of real segments plus Gaussian noise of this many per-dimension
    /// standard deviations, instead of a generator.
    #[arg(long, value_name = "STD", conflicts_with = "model")]
    pub jitter: Option<f32>,
    /// With --jitter: segment length H.
    #[arg(long, default_value_t = 4)]
    pub horizon: usize,
    /// Synthetic control steps per real control step.
    #[arg(long, default_value_t = 9.0)]
    pub ratio: f64,
    /// Value-guided filtering: rank the valid candidates by this ArCHer checkpoint's n-step
    /// advantage and keep the top `--vg-keep` fraction.
    #[arg(long, value_name = "CHECKPOINT")]
    pub vg_critic: Option<PathBuf>,
    /// Fraction of the valid candidates value-guided filtering keeps.
    #[arg(long, default_value_t = 0.5)]
    pub vg_keep: f64,
    /// Discount per control step of the advantage: the critic's own (`ppo.gamma` of the run
    /// config `pretrain` used, 0.98 by default).
    #[arg(long, default_value_t = shared::config::RunConfig::default().ppo.gamma)]
    pub gamma: f32,
    /// Candidates drawn per segment needed, before the validity filters (more if many are
    /// rejected).
    #[arg(long, default_value_t = 1.2)]
    pub oversample: f64,
    /// Filter margin: rad and m for the states, a fraction of the demonstrations' range for
    /// the actions.
    #[arg(long, default_value_t = 0.005)]
    pub margin: f32,
    /// Output demonstrations (MCAP).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Seed of the samples.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Threads [default: the machine's cores].
    #[arg(long)]
    pub threads: Option<usize>,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

const SAMPLE_HELP: &str = "\
The output holds the real demonstrations, then the synthetic ones (metadata `synthetic_from`,
and `augment` with the generator, seed, ratio and every filter's count). Rewards, terminations
and the reward curriculum's weights come from the env's reward code, not from the generator.

Examples:
  liftrl augment sample --model gen/ddpm.safetensors --demos data/demos.mcap --ratio 9 --out data/aug.mcap
  liftrl augment sample --model gen/ddpm.safetensors --demos data/demos.mcap --ratio 9 \\
      --vg-critic pre/archer.safetensors --vg-keep 0.5 --out data/aug-vg.mcap
  liftrl augment sample --jitter 0.05 --demos data/demos.mcap --ratio 9 --out data/jitter.mcap";

/// Runs `liftrl augment …`.
pub fn run(cmd: Command) -> anyhow::Result<()> {
    match cmd {
        Command::Train(a) => train(a),
        Command::Sample(a) => sample(a),
    }
}

fn train(args: TrainArgs) -> anyhow::Result<()> {
    let stop = crate::launch::stop_flag()?;
    super::check_out_file(&args.out, "--out")?;
    if args.batch == 0 || args.steps == 0 || args.stride == 0 {
        bail!("--batch, --steps and --stride must be at least 1");
    }
    if !(args.lr.is_finite() && args.lr > 0.0) {
        bail!("--lr must be a finite number > 0 (got {})", args.lr);
    }
    let spec = SegmentSpec::new(args.horizon);
    spec.validate().map_err(|e| anyhow::anyhow!("--horizon: {e}"))?;
    let demos = Demos::read(&args.demos).context("--demos")?;
    let rows = spec.extract(&demos, args.stride);
    let dim = spec.dim();
    let n = rows.len() / dim;
    if n == 0 {
        bail!(
            "--demos {}: no segment of {} steps fits in its demonstrations (horizon {})",
            args.demos.display(),
            args.horizon,
            demos.meta.horizon
        );
    }
    let norm = DataNorm::fit(&rows, dim);
    let (pool, threads) = pool(args.threads)?;
    let kind = match args.r#gen {
        Gen::Diffusion => {
            let cfg = DdpmConfig {
                width: args.width.unwrap_or(256.max(dim)),
                blocks: args.blocks.unwrap_or(3),
                steps: args.diffusion_steps,
                schedule: match args.schedule {
                    Schedule::Cosine => BetaSchedule::Cosine,
                    Schedule::Linear => BetaSchedule::Linear,
                },
                ..DdpmConfig::new(dim)
            };
            let m = Ddpm::new(cfg, norm, args.seed).map_err(|e| {
                anyhow::anyhow!("--width/--blocks/--diffusion-steps: {e}; segments of --horizon {} have {dim} floats", args.horizon)
            })?;
            GenTrainerKind::Diffusion(Box::new(DdpmTrainer::new(m, args.lr, args.batch, threads, args.seed ^ 0xd1ff)))
        }
        Gen::Flow => {
            let cfg = FlowConfig {
                width: args.width.unwrap_or(256),
                blocks: args.blocks.unwrap_or(2),
                couplings: args.couplings,
                ..FlowConfig::new(dim)
            };
            let m = RealNvp::new(cfg, norm, args.seed).map_err(|e| anyhow::anyhow!("flow config: {e}"))?;
            GenTrainerKind::Flow(Box::new(FlowTrainer::new(m, args.lr, args.batch, threads)))
        }
    };
    let mut trainer = GenTrainer::new(kind, &rows, args.batch, args.lr, args.steps);
    let params = trainer.generator().num_params();
    let name = trainer.generator().kind();
    eprintln!(
        "liftrl: training a {name} generator ({params} parameters) on {n} segments of {} steps ({dim} floats) from {} demonstrations, {} steps of {} (≈ {:.1} epochs), {threads} threads; load {}",
        args.horizon,
        demos.num_demos(),
        args.steps,
        args.batch,
        args.steps as f64 * args.batch as f64 / n as f64,
        loadavg().map_or("?".into(), |l| format!("{l:.2}"))
    );
    let metrics = args.metrics.clone().unwrap_or_else(|| args.out.with_extension("csv"));
    let loop_cfg = LoopConfig { steps: args.steps, log_every: args.log_every, eval_every: None, csv: metrics.clone(), seed: args.seed };
    let mut progress = StepLine::new(args.steps, args.quiet);
    let summary = pool
        .install(|| {
            offline::run(
                &mut trainer,
                &loop_cfg,
                &stop,
                &[],
                |_, _| Ok(Vec::new()),
                |r| progress.update(r.step, &format!("loss {:.4} | grad {:.3} | lr {:.2e}", r.means[0], r.means[1], r.means[2])),
            )
        })
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    progress.finish();
    let g = trainer.generator();
    g.save(&args.out, &spec, Some(&crate::provenance::for_checkpoint(None)))
        .with_context(|| format!("cannot save {}", args.out.display()))?;
    let steps_per_s = summary.steps as f64 / summary.wall_s.max(1e-9);
    eprintln!(
        "liftrl: {} the {name} generator after {} steps in {:.1} s ({steps_per_s:.1} steps/s, {:.0} segments/s); loss {:.4}; checkpoint {}, metrics {}",
        if summary.stopped { "stopped" } else { "trained" },
        summary.steps,
        summary.wall_s,
        steps_per_s * args.batch as f64,
        summary.last[0],
        args.out.display(),
        metrics.display()
    );
    if args.json {
        let last: serde_json::Map<_, _> = GEN_COLUMNS.iter().zip(&summary.last).map(|(k, v)| (k.to_string(), json!(v))).collect();
        let s = json!({
            "generator": name,
            "parameters": params,
            "horizon": args.horizon,
            "dim": dim,
            "segments": n,
            "demos": demos.num_demos(),
            "steps": summary.steps,
            "batch": args.batch,
            "wall_s": summary.wall_s,
            "steps_per_s": steps_per_s,
            "segments_per_s": steps_per_s * args.batch as f64,
            "threads": threads,
            "load": loadavg(),
            "last": last,
            "out": args.out.display().to_string(),
            "metrics": metrics.display().to_string(),
        });
        println!("{}", serde_json::to_string_pretty(&s)?);
    }
    if summary.stopped {
        return Err(super::Interrupted::offline(summary.steps, args.steps, &args.out));
    }
    Ok(())
}

/// Where the candidates come from.
enum Source {
    Model(Box<Generator>),
    Jitter { std: f32, real: Vec<f32> },
}

fn sample(args: SampleArgs) -> anyhow::Result<()> {
    super::check_out_file(&args.out, "--out")?;
    if !(args.ratio.is_finite() && args.ratio > 0.0) {
        bail!("--ratio must be a number > 0 (got {})", args.ratio);
    }
    if !(args.vg_keep > 0.0 && args.vg_keep <= 1.0) {
        bail!("--vg-keep must be in (0, 1] (got {})", args.vg_keep);
    }
    if !(args.oversample >= 1.0 && args.oversample.is_finite()) {
        bail!("--oversample must be at least 1 (got {})", args.oversample);
    }
    if !(args.gamma > 0.0 && args.gamma <= 1.0) {
        bail!("--gamma must be in (0, 1] (got {})", args.gamma);
    }
    let t0 = Instant::now();
    let demos = Demos::read(&args.demos).context("--demos")?;
    if demos.num_synthetic() > 0 {
        bail!("--demos {}: it already holds {} synthetic demonstrations; give the real ones", args.demos.display(), demos.num_synthetic());
    }
    let (pool, threads) = pool(args.threads)?;
    let (source, spec) = match (&args.model, args.jitter) {
        (Some(p), _) => {
            let (g, spec) = Generator::load(p).with_context(|| format!("--model {}", p.display()))?;
            (Source::Model(Box::new(g)), spec)
        }
        (None, Some(std)) => {
            if !(std.is_finite() && std >= 0.0) {
                bail!("--jitter must be a finite number >= 0 (got {std})");
            }
            let spec = SegmentSpec::new(args.horizon);
            spec.validate().map_err(|e| anyhow::anyhow!("--horizon: {e}"))?;
            let real = spec.extract(&demos, 1);
            if real.is_empty() {
                bail!("--demos {}: no segment of {} steps fits in its demonstrations", args.demos.display(), args.horizon);
            }
            (Source::Jitter { std, real }, spec)
        }
        (None, None) => bail!("give --model or --jitter"),
    };
    let critic = match &args.vg_critic {
        None => None,
        Some(p) => {
            let ck = checkpoint::load(p, None).with_context(|| format!("--vg-critic {}", p.display()))?;
            let train = ck.train.unwrap_or_default();
            if train.counters.get(learner::archer::COUNTER_CRITIC) != Some(&1) {
                bail!(
                    "--vg-critic {}: not an ArCHer checkpoint (no trained critic: counter {} missing)",
                    p.display(),
                    learner::archer::COUNTER_CRITIC
                );
            }
            let Some(&scale) = train.extra.get(learner::archer::EXTRA_REWARD_SCALE).and_then(|v| v.first()) else {
                bail!(
                    "--vg-critic {}: the checkpoint does not say its critic's reward scale ({})",
                    p.display(),
                    learner::archer::EXTRA_REWARD_SCALE
                );
            };
            Some((ck.model, scale))
        }
    };

    // How many segments: `ratio` × the real steps, H steps each (a segment cut short by a
    // termination counts its own steps).
    let h = spec.horizon;
    let want_steps = (args.ratio * demos.num_steps() as f64).round() as usize;
    let want = want_steps.div_ceil(h);
    let keep_frac = if critic.is_some() { args.vg_keep } else { 1.0 };
    let n_cand = ((want as f64 / keep_frac) * args.oversample).ceil() as usize;
    let kind = match &source {
        Source::Model(g) => g.kind(),
        Source::Jitter { .. } => "jitter",
    };
    eprintln!(
        "liftrl: drawing {n_cand} candidate segments of {h} steps ({kind}) for {want} segments ({want_steps} steps = {} × {} real steps), {threads} threads; load {}",
        args.ratio,
        demos.num_steps(),
        loadavg().map_or("?".into(), |l| format!("{l:.2}"))
    );
    let t_gen = Instant::now();
    let dim = spec.dim();
    let rows = pool.install(|| match &source {
        Source::Model(g) => g.sample(n_cand, args.seed),
        Source::Jitter { std, real } => jitter(real, dim, n_cand, *std, args.seed),
    });
    let gen_s = t_gen.elapsed().as_secs_f64();

    // Decode, filter, recompute the rewards.
    let model = RobotModel::embedded()?;
    let env = &demos.meta.env;
    let bounds = RealBounds::of(env, &demos.obs, &demos.actions);
    let judge = SegmentJudge::new(env, &model, demos.meta.curriculum_switched, bounds, args.margin);
    let mut obs = vec![0.0f32; n_cand * (h + 1) * OBS_DIM];
    let mut actions = vec![0.0f32; n_cand * h * ACT_DIM];
    let mut rewards = vec![0.0f32; n_cand * h];
    let mut rejected = std::collections::BTreeMap::new();
    let mut valid: Vec<(usize, usize, bool)> = Vec::new(); // (candidate, len, terminated)
    let mut snapped = 0usize;
    for (i, row) in rows.chunks_exact(dim).enumerate() {
        let (o, a, r) = (
            &mut obs[i * (h + 1) * OBS_DIM..(i + 1) * (h + 1) * OBS_DIM],
            &mut actions[i * h * ACT_DIM..(i + 1) * h * ACT_DIM],
            &mut rewards[i * h..(i + 1) * h],
        );
        snapped += spec.decode(row, o, a);
        match judge.judge(o, a, r) {
            Ok(j) => valid.push((i, j.len, j.terminated)),
            Err(e) => *rejected.entry(e).or_insert(0usize) += 1,
        }
    }
    let n_valid = valid.len();

    // Value-guided filtering.
    let mut vg_report = serde_json::Value::Null;
    // Segments value guidance kept (before the cut to `want`); `None` without a critic.
    let mut n_after_vg = None;
    if let Some((critic, critic_scale)) = &critic {
        let units = critic_scale / env.reward.scale;
        let scaled: Vec<Vec<f32>> =
            valid.iter().map(|&(i, len, _)| rewards[i * h..i * h + len].iter().map(|r| r * units).collect()).collect();
        let cands: Vec<vg::Candidate<'_>> = valid
            .iter()
            .zip(&scaled)
            .map(|(&(i, len, term), r)| vg::Candidate {
                first: &obs[i * (h + 1) * OBS_DIM..i * (h + 1) * OBS_DIM + OBS_DIM],
                last: &obs[(i * (h + 1) + len) * OBS_DIM..(i * (h + 1) + len + 1) * OBS_DIM],
                rewards: r,
                terminated: term,
            })
            .collect();
        let batch = 256;
        let mut ws = InferWorkspace::new(critic, batch * 2);
        let mut err = None;
        let adv = pool.install(|| {
            vg::advantages(&cands, args.gamma, batch, |o, v| {
                if let Err(e) = critic.value(&mut ws, o, v) {
                    err.get_or_insert(e);
                }
            })
        });
        if let Some(e) = err {
            return Err(e).context("--vg-critic: evaluating V");
        }
        let keep = vg::top_fraction(&adv, args.vg_keep);
        let mean = |idx: &mut dyn Iterator<Item = f64>| {
            let v: Vec<f64> = idx.collect();
            v.iter().sum::<f64>() / v.len().max(1) as f64
        };
        vg_report = json!({
            "critic": args.vg_critic.as_ref().map(|p| p.display().to_string()),
            "keep": args.vg_keep,
            "gamma": args.gamma,
            "scored": adv.len(),
            "kept": keep.len(),
            "advantage_mean_all": mean(&mut adv.iter().copied()),
            "advantage_mean_kept": mean(&mut keep.iter().map(|&k| adv[k])),
            "advantage_threshold": keep.last().map(|&k| adv[k]),
        });
        valid = vg::select(&adv, args.vg_keep, want).into_iter().map(|k| valid[k]).collect();
        n_after_vg = Some(keep.len());
    } else {
        valid.truncate(want);
    }

    // Write: the real demonstrations, then the synthetic ones.
    let horizon = demos.meta.horizon.max(h as u32);
    let meta = DemoMeta { horizon, synthetic_from: None, augment: None, ..demos.meta.clone() };
    let mut w = DemoWriter::create(&args.out, meta)?;
    for i in 0..demos.num_demos() {
        w.write_demo(&demos.demo(i))?;
    }
    let mut provenance = json!({
        "generator": kind,
        "model": args.model.as_ref().map(|p| p.display().to_string()),
        "jitter_std": args.jitter,
        "horizon": h,
        "seed": args.seed,
        "ratio": args.ratio,
        "margin": args.margin,
        "candidates": n_cand,
        "rejected": Reject::ALL.iter().map(|r| (r.name().to_string(), json!(rejected.get(r).copied().unwrap_or(0)))).collect::<serde_json::Map<_, _>>(),
        "valid": n_valid,
        "gripper_values_snapped": snapped,
        "value_guided": vg_report,
        "after_value_guided": n_after_vg,
        "wanted": want,
    });
    w.begin_synthetic(provenance.to_string());
    let mut synthetic_steps = 0usize;
    for (s, &(i, len, terminated)) in valid.iter().enumerate() {
        let o = &obs[i * (h + 1) * OBS_DIM..(i + 1) * (h + 1) * OBS_DIM];
        w.write_demo(&DemoRef {
            obs: &o[..len * OBS_DIM],
            actions: &actions[i * h * ACT_DIM..(i * h + len) * ACT_DIM],
            rewards: &rewards[i * h..i * h + len],
            next_obs: &o[len * OBS_DIM..(len + 1) * OBS_DIM],
            source_episode: s as u64,
            start_step: 0,
            ending: if terminated { Ending::Terminated } else { Ending::Cut },
            success: false,
            lifted: false,
        })?;
        synthetic_steps += len;
    }
    provenance["kept"] = json!(valid.len());
    provenance["synthetic_steps"] = json!(synthetic_steps);
    provenance["sampling_s"] = json!(gen_s);
    provenance["segments_per_s"] = json!(n_cand as f64 / gen_s.max(1e-9));
    w.set_augment(provenance.to_string());
    w.finish()?;
    let wall = t0.elapsed().as_secs_f64();
    let rej: Vec<String> = Reject::ALL.iter().map(|r| format!("{} {}", r.name(), rejected.get(r).copied().unwrap_or(0))).collect();
    eprintln!(
        "liftrl: {n_cand} candidates in {gen_s:.1} s ({:.0} segments/s); rejected: {}; {n_valid} valid{}; wrote {} real + {} synthetic demonstrations ({} + {synthetic_steps} steps) to {} in {wall:.1} s",
        n_cand as f64 / gen_s.max(1e-9),
        rej.join(", "),
        n_after_vg.map_or(String::new(), |n| format!(", {n} kept by value guidance")),
        demos.num_demos(),
        valid.len(),
        demos.num_steps(),
        args.out.display()
    );
    if valid.len() < want {
        eprintln!("liftrl: warning: {} of the {want} segments wanted survived the filters; raise --oversample", valid.len());
    }
    if args.json {
        provenance["real_demos"] = json!(demos.num_demos());
        provenance["real_steps"] = json!(demos.num_steps());
        provenance["out"] = json!(args.out.display().to_string());
        provenance["wall_s"] = json!(wall);
        provenance["threads"] = json!(threads);
        provenance["load"] = json!(loadavg());
        println!("{}", serde_json::to_string_pretty(&provenance)?);
    }
    Ok(())
}

/// `n` copies of uniformly drawn real segments (`[m, dim]`) plus N(0, (std·σ_d)²) per dimension
/// d, σ_d the dimension's standard deviation over the real segments.
fn jitter(real: &[f32], dim: usize, n: usize, std: f32, seed: u64) -> Vec<f32> {
    let norm = DataNorm::fit(real, dim);
    let m = real.len() / dim;
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let mut out = vec![0.0f32; n * dim];
    for row in out.chunks_exact_mut(dim) {
        let i = rng.random_range(0..m);
        for ((v, &x), &s) in row.iter_mut().zip(&real[i * dim..(i + 1) * dim]).zip(&norm.std) {
            let e: f32 = StandardNormal.sample(&mut rng);
            *v = x + std * s * e;
        }
    }
    out
}
