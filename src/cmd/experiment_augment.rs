//! `liftrl experiment augment`: seed 2's Table 1 on the lift task — does generative
//! augmentation of a small, noisy demonstration set help offline pretraining, and does a
//! pretrained start fine-tune better with PET and KL-to-prior?
//!
//! For each seed: a small real set (`--aug-demos` demonstrations of the expert with
//! `--aug-noise`), an ArCHer on it (the value-guidance critic), then one augmented dataset per
//! condition — No-Gen (the real set), Gaussian-jitter copies (control), RealNVP, Diffusion,
//! Diffusion + VG, and a large real set as the ceiling — each pretrained with BC (NLL) and
//! ArCHer and evaluated (sampled and mean action). The table pools the seeds' episodes per
//! cell (95 % Wilson interval) and lists each seed's rate. With `--online-iterations > 0`,
//! ArCHer → PPO from No-Gen and from Diffusion + VG, each plain, with PET (last block) and with
//! KL-to-prior: the first iteration (and env steps) at which the training success reaches the
//! threshold, and the learner's seconds per update.
//!
//! Every step is an ordinary `liftrl` command run by the experiment runner of
//! [`super::experiment`] (reused when its output exists).

use std::fmt::Write as _;
use std::path::PathBuf;

use plotters::style::RGBColor;
use serde_json::Value;

use super::eval::wilson;
use super::experiment::{commands, first_reaching, mean_of_last, pct, sets, train, train_args, with_ci, Args, Eval, Runner, StepRecord};
use crate::viz::chart::line_chart;

/// The augmentation conditions, in table order: (row label, tag).
const CONDITIONS: [(&str, &str); 6] = [
    ("No-Gen (real only)", "nogen"),
    ("Gaussian jitter (control)", "jitter"),
    ("RealNVP", "flow"),
    ("Diffusion, no VG", "diffusion"),
    ("Diffusion + VG", "diffusion_vg"),
    ("Real ×10 (ceiling)", "ceiling"),
];

fn s(p: &std::path::Path) -> String {
    p.display().to_string()
}

/// `demos` of `n` demonstrations with the experiment's noise and this seed.
fn real_demos(r: &mut Runner, a: &Args, name: &str, n: u64, seed: u64) -> anyhow::Result<PathBuf> {
    let path = r.path(&format!("data/{name}.mcap"));
    std::fs::create_dir_all(r.path("data"))?;
    let args: Vec<String> = [
        "demos",
        "--episodes",
        &n.to_string(),
        "--horizon",
        &a.horizon.to_string(),
        "--noise",
        &a.aug_noise.to_string(),
        "--seed",
        &seed.to_string(),
        "--out",
        &s(&path),
        "--json",
        "--quiet",
    ]
    .map(String::from)
    .to_vec();
    r.step(name, &args, &path)?;
    Ok(path)
}

/// `pretrain --algo {bc --bc-loss nll | archer}` on `demos`.
fn pretrain(r: &mut Runner, a: &Args, algo: &str, demos: &std::path::Path, tag: &str, seed: u64) -> anyhow::Result<PathBuf> {
    let ck = r.path(&format!("pre/{tag}_{algo}.safetensors"));
    std::fs::create_dir_all(r.path("pre"))?;
    let mut args: Vec<String> =
        ["pretrain", "--algo", algo, "--demos", &s(demos), "--steps", &a.pretrain_steps.to_string(), "--lr", &a.lr.to_string()]
            .map(String::from)
            .to_vec();
    if algo == "bc" {
        args.extend(["--bc-loss".into(), "nll".into()]);
    }
    args.extend(["--batch", &a.batch.to_string(), "--seed", &seed.to_string(), "--out", &s(&ck), "--json", "--quiet"].map(String::from));
    args.extend(sets(a));
    r.step(&format!("pretrain_{tag}_{algo}"), &args, &ck)?;
    Ok(ck)
}

/// The augmented dataset of condition `cond` for one seed (the real set for No-Gen).
fn dataset(
    r: &mut Runner,
    a: &Args,
    cond: &str,
    real: &std::path::Path,
    critic: &std::path::Path,
    seed: u64,
) -> anyhow::Result<(PathBuf, Vec<StepRecord>)> {
    let mut recs = Vec::new();
    let gen = |r: &mut Runner, kind: &str, recs: &mut Vec<StepRecord>| -> anyhow::Result<PathBuf> {
        let out = r.path(&format!("gen/s{seed}_{kind}.safetensors"));
        std::fs::create_dir_all(r.path("gen"))?;
        let steps = if kind == "flow" { a.flow_steps.unwrap_or(a.gen_steps) } else { a.gen_steps };
        let args: Vec<String> = [
            "augment",
            "train",
            "--demos",
            &s(real),
            "--gen",
            kind,
            "--steps",
            &steps.to_string(),
            "--seed",
            &seed.to_string(),
            "--out",
            &s(&out),
            "--json",
            "--quiet",
        ]
        .map(String::from)
        .to_vec();
        recs.push(r.step(&format!("gen_s{seed}_{kind}"), &args, &out)?);
        Ok(out)
    };
    let sample = |r: &mut Runner, source: Vec<String>, name: &str, recs: &mut Vec<StepRecord>| -> anyhow::Result<PathBuf> {
        let out = r.path(&format!("data/s{seed}_{name}.mcap"));
        let mut args: Vec<String> =
            ["augment", "sample", "--demos", &s(real), "--ratio", &a.aug_ratio.to_string(), "--seed", &seed.to_string()]
                .map(String::from)
                .to_vec();
        args.extend(source);
        args.extend(["--out".into(), s(&out), "--json".into()]);
        recs.push(r.step(&format!("sample_s{seed}_{name}"), &args, &out)?);
        Ok(out)
    };
    let path = match cond {
        "nogen" => real.to_path_buf(),
        "jitter" => sample(r, vec!["--jitter".into(), a.aug_jitter.to_string()], "jitter", &mut recs)?,
        "flow" => {
            let g = gen(r, "flow", &mut recs)?;
            sample(r, vec!["--model".into(), s(&g)], "flow", &mut recs)?
        }
        "diffusion" | "diffusion_vg" => {
            let g = gen(r, "diffusion", &mut recs)?;
            let mut src = vec!["--model".into(), s(&g)];
            if cond == "diffusion_vg" {
                src.extend(["--vg-critic".into(), s(critic), "--vg-keep".into(), a.aug_vg_keep.to_string()]);
            }
            sample(r, src, cond, &mut recs)?
        }
        "ceiling" => real_demos(r, a, &format!("s{seed}_ceiling"), a.aug_demos * 10, seed)?,
        other => unreachable!("condition {other}"),
    };
    Ok((path, recs))
}

/// The conditions `--aug-conditions` names, with their index in [`CONDITIONS`], in table order.
fn selected(a: &Args) -> impl Iterator<Item = (usize, &'static (&'static str, &'static str))> + '_ {
    CONDITIONS.iter().enumerate().filter(|(_, (_, tag))| a.aug_conditions.iter().any(|c| c == tag))
}

/// Pooled successes of several evaluations: rate, Wilson interval, per-seed rates.
fn pooled(evals: &[Eval]) -> String {
    let (succ, n): (u64, u64) =
        evals.iter().fold((0, 0), |(s, n), e| (s + (e.success_rate * e.episodes as f64).round() as u64, n + e.episodes));
    let ci = wilson(succ, n.max(1), 1.96);
    let per: Vec<String> = evals.iter().map(|e| format!("{:.0}", 100.0 * e.success_rate)).collect();
    format!("{} [{:.1}, {:.1}] ({})", pct(succ as f64 / n.max(1) as f64), 100.0 * ci[0], 100.0 * ci[1], per.join("/"))
}

/// A figure of a step's JSON stdout.
fn json_f64(rec: &StepRecord, key: &str) -> Option<f64> {
    serde_json::from_str::<Value>(&rec.stdout).ok()?.get(key)?.as_f64()
}

/// The final evaluations' env seed: every fine-tuning run's policy meets the same starts.
const FINAL_EVAL_SEED: u64 = 7001;

/// One fine-tuning run of the online part, as the tables and the chart use it.
struct OnlineRun {
    success: Vec<(f64, f64)>,
    sampled: Eval,
    mean: Eval,
    learner_cpu_s: f64,
}

/// The mean of curves point by point (runs of one budget log the same iterations), as long as
/// the shortest (a shorter one cuts the mean short rather than biasing its tail).
fn mean_curve<'a>(curves: impl Iterator<Item = &'a [(f64, f64)]>) -> Vec<(f64, f64)> {
    let curves: Vec<&[(f64, f64)]> = curves.collect();
    let len = curves.iter().map(|c| c.len()).min().unwrap_or(0);
    (0..len).map(|i| (curves[0][i].0, curves.iter().map(|c| c[i].1).sum::<f64>() / curves.len() as f64)).collect()
}

/// The section's markdown.
pub fn augment(r: &mut Runner, a: &Args) -> anyhow::Result<String> {
    let first = r.done.len();
    let (ee, ep) = (a.small_eval_envs, 1);
    // (condition, algo, mean) → evaluations over seeds.
    let mut cells: std::collections::BTreeMap<(usize, &str, bool), Vec<Eval>> = Default::default();
    let mut gen_time: std::collections::BTreeMap<&str, Vec<(f64, f64, f64)>> = Default::default(); // (train s, steps/s, segments/s sampled)
    let mut kept: std::collections::BTreeMap<&str, Vec<String>> = Default::default();
    let mut starts = Vec::new();
    for &seed in &a.aug_seeds {
        let real = real_demos(r, a, &format!("s{seed}_real"), a.aug_demos, seed)?;
        let critic = pretrain(r, a, "archer", &real, &format!("s{seed}_nogen"), seed)?;
        for (ci, (_, cond)) in selected(a) {
            let (data, recs) = dataset(r, a, cond, &real, &critic, seed)?;
            for rec in &recs {
                if rec.name.starts_with("gen_") {
                    let e = gen_time.entry(cond).or_default();
                    e.push((rec.wall_s, json_f64(rec, "steps_per_s").unwrap_or(f64::NAN), f64::NAN));
                } else if rec.name.starts_with("sample_") {
                    if let Some(e) = gen_time.entry(cond).or_default().last_mut() {
                        e.2 = json_f64(rec, "segments_per_s").unwrap_or(f64::NAN);
                    }
                    let v: Value = serde_json::from_str(&rec.stdout).unwrap_or_default();
                    kept.entry(cond).or_default().push(format!("{}/{} kept", v["kept"], v["candidates"]));
                }
            }
            for algo in ["bc", "archer"] {
                let tag = format!("s{seed}_{cond}");
                let ck = if algo == "archer" && *cond == "nogen" { critic.clone() } else { pretrain(r, a, algo, &data, &tag, seed)? };
                if algo == "archer" && (*cond == "nogen" || *cond == "diffusion_vg") {
                    starts.push((seed, *cond, ck.clone()));
                }
                for mean in [false, true] {
                    let name = format!("eval_{tag}_{algo}_{}", if mean { "mean" } else { "sampled" });
                    let (e, _) = r.eval(&name, &["--checkpoint".into(), s(&ck)], ee, ep, mean, 5000 + seed)?;
                    cells.entry((ci, algo, mean)).or_default().push(e);
                }
            }
        }
    }

    let mut md = String::new();
    let seeds: Vec<String> = a.aug_seeds.iter().map(|s| s.to_string()).collect();
    let _ = writeln!(
        md,
        "## Augmentation (seed 2's Table 1 on the lift task)\n\n{} real demonstrations (expert noise {}), ratio {} synthetic steps per real step, seeds {}; \
         {} offline steps per pretraining; each cell pools {} envs × {} episode per seed (95 % Wilson interval; per-seed rates in parentheses).\n",
        a.aug_demos,
        a.aug_noise,
        a.aug_ratio,
        seeds.join(", "),
        a.pretrain_steps,
        ee,
        ep
    );
    md.push_str(
        "| condition | BC-NLL sampled | BC-NLL mean | ArCHer sampled | ArCHer mean | kept / candidates |\n|---|---|---|---|---|---|\n",
    );
    for (ci, (label, cond)) in selected(a) {
        let cell = |algo: &str, mean: bool| cells.get(&(ci, algo, mean)).map_or("—".into(), |v| pooled(v));
        let k = kept.get(cond).map_or("—".into(), |v| v.join(", "));
        let _ = writeln!(
            md,
            "| {label} | {} | {} | {} | {} | {k} |",
            cell("bc", false),
            cell("bc", true),
            cell("archer", false),
            cell("archer", true)
        );
    }
    md.push_str("\nGenerators (per seed: training wall-clock, training steps/s, generated segments/s):\n\n");
    for (cond, v) in &gen_time {
        if v.is_empty() {
            continue;
        }
        let per: Vec<String> = v.iter().map(|(w, sps, gps)| format!("{w:.0} s, {sps:.1} steps/s, {gps:.0} segments/s")).collect();
        let _ = writeln!(md, "- {cond}: {}", per.join("; "));
    }

    if a.online_iterations > 0 {
        md.push_str("\n### ArCHer → PPO from No-Gen and from Diffusion + VG\n\n");
        let _ = writeln!(
            md,
            "{} iterations each, `--preset seed1` ({} workers × {} envs); first iteration with training success ≥ {:.0} % (env steps), learner seconds per update (mean of `perf/update_s`).\n",
            a.online_iterations,
            a.workers,
            a.envs,
            100.0 * a.threshold
        );
        let final_episodes = a.small_eval_envs * a.eval_episodes;
        md.push_str(
            "| start | variant | seed | first ≥ threshold | env steps then | training success, last 20 iterations | final success | s / update | final policy, sampled | final policy, mean action |\n|---|---|---|---|---|---|---|---|---|---|\n",
        );
        // Colour by variant; the Diffusion + VG start dashed.
        let variants: [(&str, &str, Vec<String>, RGBColor); 3] = [
            ("plain", "plain", vec![], RGBColor(90, 90, 90)),
            ("PET (last block)", "pet", vec!["--set".into(), "ppo.trainable=last_block".into()], RGBColor(200, 60, 40)),
            ("KL-to-prior", "kl", vec!["--set".into(), format!("ppo.kl_prior_coef={}", a.kl_prior_coef)], RGBColor(40, 90, 200)),
        ];
        // (start, variant) → per seed: the training-success curve, the two final evaluations,
        // the learner's CPU seconds per update.
        let mut runs: Vec<((&str, usize), Vec<OnlineRun>)> = Vec::new();
        for (seed, cond, ck) in &starts {
            for (vi, (label, tag, extra, _)) in variants.iter().enumerate() {
                let name = format!("ft_s{seed}_{cond}_{tag}");
                let ramp = ["--freeze-actor-iters".to_string(), a.freeze.to_string(), "--lr-ramp-iters".into(), a.ramp.to_string()];
                let extra = [vec!["--init".into(), s(ck)], ramp.to_vec(), extra.clone()].concat();
                let args = train_args(r, a, &name, a.online_iterations, &extra);
                let (csv, _) = train(r, &name, &args)?;
                let hit = first_reaching(&csv, a.threshold);
                let steps_at = hit.and_then(|it| csv.series("iteration", "env_steps").into_iter().find(|&(i, _)| i == it).map(|(_, v)| v));
                let success = csv.series("iteration", "train/success_rate");
                let final_success = success.last().map_or(f64::NAN, |&(_, v)| v);
                let tail_mean = mean_of_last(&csv, "train/success_rate", 20);
                let upd_mean = mean_of_last(&csv, "perf/update_s", usize::MAX);
                // The final policy on the same starts for every run.
                let policy = ["--checkpoint".to_string(), s(&r.path(&format!("runs/{name}/checkpoints/final.safetensors")))];
                let mut final_eval = |mean: bool, which: &str| {
                    r.eval(&format!("eval_{name}_{which}"), &policy, a.small_eval_envs, a.eval_episodes, mean, FINAL_EVAL_SEED)
                        .map(|(e, _)| e)
                };
                let (sampled, mean) = (final_eval(false, "sampled")?, final_eval(true, "mean")?);
                let _ = writeln!(
                    md,
                    "| {cond} | {label} | {seed} | {} | {} | {} | {} | {upd_mean:.3} | {} | {} |",
                    hit.map_or("not reached".into(), |i| format!("{i:.0}")),
                    steps_at.map_or("—".into(), |v| format!("{:.2} M", v / 1e6)),
                    pct(tail_mean),
                    pct(final_success),
                    with_ci(&sampled),
                    with_ci(&mean),
                );
                let learner_cpu_s = mean_of_last(&csv, "perf/learner_cpu_s", usize::MAX);
                let run = OnlineRun { success, sampled, mean, learner_cpu_s };
                match runs.iter_mut().find(|(k, _)| *k == (*cond, vi)) {
                    Some((_, v)) => v.push(run),
                    None => runs.push(((*cond, vi), vec![run])),
                }
            }
        }
        let _ = writeln!(
            md,
            "\nPooled over the seeds: the final policies ({final_episodes} episodes per seed, the same starts for every run; 95 % Wilson interval, per-seed rates in parentheses) and the learner's CPU seconds per update (`perf/learner_cpu_s`, mean over runs and iterations).\n"
        );
        md.push_str(
            "| start | variant | final policy, sampled | final policy, mean action | learner CPU s / update |\n|---|---|---|---|---|\n",
        );
        let mut curves = Vec::new();
        for ((cond, vi), v) in &runs {
            let (label, _, _, color) = &variants[*vi];
            let sampled: Vec<Eval> = v.iter().map(|o| o.sampled.clone()).collect();
            let mean: Vec<Eval> = v.iter().map(|o| o.mean.clone()).collect();
            let cpu = v.iter().map(|o| o.learner_cpu_s).sum::<f64>() / v.len() as f64;
            let _ = writeln!(md, "| {cond} | {label} | {} | {} | {cpu:.2} |", pooled(&sampled), pooled(&mean));
            let n = v.len();
            let label = if n > 1 { format!("{cond}, {label} (mean of {n} seeds)") } else { format!("{cond}, {label}") };
            curves.push((label, mean_curve(v.iter().map(|o| o.success.as_slice())), *color, *cond != "nogen"));
        }
        line_chart(
            &r.path("augment_online.png"),
            "ArCHer → PPO: training success, rolling 100 episodes (No-Gen start solid, Diffusion + VG dashed)",
            "PPO iteration",
            "success",
            &curves,
            Some(a.threshold),
            Some((0.0, 1.0)),
        )?;
        md.push_str("\n![ArCHer → PPO from No-Gen and from Diffusion + VG](augment_online.png)\n");
    }
    md.push('\n');
    md.push_str(&commands(&r.done[first..]));
    Ok(md)
}

/// `--aug-seeds` etc. are checked here.
pub fn check(a: &Args) -> anyhow::Result<()> {
    anyhow::ensure!(!a.aug_seeds.is_empty(), "--aug-seeds must list at least one seed");
    for c in &a.aug_conditions {
        anyhow::ensure!(
            CONDITIONS.iter().any(|(_, t)| t == c),
            "--aug-conditions: unknown condition {c:?} (expected a comma-separated subset of {})",
            CONDITIONS.map(|(_, t)| t).join(", ")
        );
    }
    anyhow::ensure!(!a.aug_conditions.is_empty(), "--aug-conditions must list at least one condition");
    anyhow::ensure!(a.aug_demos > 0, "--aug-demos must be at least 1");
    anyhow::ensure!(a.aug_ratio > 0.0, "--aug-ratio must be > 0");
    anyhow::ensure!(a.aug_vg_keep > 0.0 && a.aug_vg_keep <= 1.0, "--aug-vg-keep must be in (0, 1]");
    Ok(())
}
