//! `liftrl plot`: a run's learning curves as PNG, drawn from its `metrics.csv`.

use std::path::PathBuf;

use anyhow::{bail, Context};
use plotters::style::RGBColor;

use crate::viz::chart::{line_chart, Csv};
use crate::viz::output;

const HELP: &str = "\
Writes three charts: the success and lift rate (rolling over the last 100 finished episodes,
sampled actions, as the progress display shows them; a lift is a cube held up for
`env.lift_hold_steps` control steps), the mean episode return, and the critic (explained
variance of the returns by V, 1 = perfect, ≤ 0 = no better than their mean), against env steps
(all envs, control steps) or PPO iterations. Works on a run that is still going: the metrics
file is rewritten whole after every iteration.

Examples:
  liftrl plot --run runs/lift      # runs/lift/curves.png, curves_return.png, curves_critic.png
  liftrl plot --run runs/lift --x iteration --out lift.png";

/// Draw a training run's learning curves (success, lift rate, return) as PNG.
#[derive(clap::Args, Debug)]
#[command(after_long_help = HELP)]
pub struct Args {
    /// The run directory (`runs/<name>`) or a `metrics.csv`.
    #[arg(long)]
    run: PathBuf,
    /// Output PNG of the rates [default: <run>/curves.png]; the return chart is written beside
    /// it as `<name>_return.png`. Its folder must exist.
    #[arg(long)]
    out: Option<PathBuf>,
    /// X axis.
    #[arg(long, value_enum, default_value_t = XAxis::EnvSteps)]
    x: XAxis,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
enum XAxis {
    /// Env steps, all envs (the `env_steps` column).
    EnvSteps,
    /// PPO iterations.
    Iteration,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let (metrics, dir) = if args.run.is_dir() {
        (args.run.join("metrics.csv"), args.run.clone())
    } else {
        (args.run.clone(), output::folder(&args.run).to_path_buf())
    };
    if !metrics.is_file() {
        bail!("--run: no metrics file `{}`: give a run directory made by `liftrl train` or its metrics.csv", metrics.display());
    }
    let csv = Csv::read(&metrics)?;
    let (x, x_label) = match args.x {
        XAxis::EnvSteps => ("env_steps", "env steps (all envs)"),
        XAxis::Iteration => ("iteration", "PPO iteration"),
    };
    for col in [x, "train/success_rate", "train/lift_rate", "train/mean_return"] {
        if csv.col(col).is_empty() {
            bail!("--run: `{}` has no `{col}` column with data (a liftrl metrics file has it from its first iteration)", metrics.display());
        }
    }
    let rates_out = args.out.unwrap_or_else(|| dir.join("curves.png"));
    output::check(&rates_out)?;
    let stem = rates_out.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "curves".into());
    let return_out = rates_out.with_file_name(format!("{stem}_return.png"));
    let critic_out = rates_out.with_file_name(format!("{stem}_critic.png"));
    let name = dir.canonicalize().ok().and_then(|d| d.file_name().map(|n| n.to_string_lossy().into_owned())).unwrap_or_default();
    let (blue, red) = (RGBColor(40, 90, 200), RGBColor(200, 60, 40));
    line_chart(
        &rates_out,
        &format!("{name}: success (solid) and lift rate (dashed), last 100 episodes"),
        x_label,
        "rate",
        &[
            ("success".into(), csv.series(x, "train/success_rate"), blue, false),
            ("lift".into(), csv.series(x, "train/lift_rate"), red, true),
        ],
        None,
        Some((0.0, 1.0)),
    )
    .with_context(|| format!("drawing {}", rates_out.display()))?;
    line_chart(
        &return_out,
        &format!("{name}: mean episode return, last 100 episodes"),
        x_label,
        "return",
        &[("return".into(), csv.series(x, "train/mean_return"), blue, false)],
        None,
        None,
    )
    .with_context(|| format!("drawing {}", return_out.display()))?;
    line_chart(
        &critic_out,
        &format!("{name}: critic explained variance"),
        x_label,
        "explained variance",
        &[("explained variance".into(), csv.series(x, "loss/explained_variance"), blue, false)],
        Some(0.0),
        Some((-1.0, 1.0)),
    )
    .with_context(|| format!("drawing {}", critic_out.display()))?;
    let rows = csv.col(x).len();
    println!("wrote {}, {} and {} ({rows} iterations)", rates_out.display(), return_out.display(), critic_out.display());
    Ok(())
}
