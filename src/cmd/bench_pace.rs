//! `liftrl bench pace`: how fast this core runs our kind of work right now, in under a second.
//!
//! Two probes on the calling thread ([`super::machine::pace`]): the FMA peak (register-only
//! chains) and the same FMAs with one operand of each loaded from the L1 cache. Their ratio is
//! the host's pace: on the first-generation EPYC ~1.0 when the core's caches serve us alone,
//! 0.6–0.7 when something else shares them (most likely another tenant's hyperthread on the same
//! physical core), when the model and the simulator run at ~0.5–0.6 of their rates while the
//! peak does not move. Other CPUs read otherwise (see [`super::machine::pace`]). A peer
//! benchmark (`bench/compare.py`) runs it beside its own runs, which report no pace themselves.

/// What the figures mean, shown after the options.
const AFTER_HELP: &str = "\
peak_gflops is register-only FMA chains on this thread (the figure `bench policy` takes its
share of the peak against); l1_fma_gflops the same FMAs with one operand of each loaded from a
16 KB buffer, inside the L1 cache; l1_fma_of_peak their ratio. On the first-generation EPYC it
was measured at ~1.0 when the core's caches serve this process alone and 0.6-0.7 when something
else shares them (most likely another tenant's hyperthread on the same physical core); the model
and the simulator then run at ~0.5-0.6 of their rates while the peak does not move, so compare
figures taken at the same pace. What it reads depends on the CPU: on the one Zen 5 (AVX-512)
host measured it read ~0.5 throughout, whatever the model's rate, and told nothing apart there.

Example:
  liftrl bench pace --json";

/// Measure the host's pace: the FMA peak and the FMAs fed from L1 (GFLOP/s per thread).
#[derive(clap::Args, Debug)]
#[command(after_help = AFTER_HELP)]
pub struct Args {
    /// Print one JSON object on stdout instead of a line.
    #[arg(long)]
    json: bool,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let load = super::machine::load_average();
    let mut p = super::machine::pace();
    if args.json {
        p["loadavg_1min"] = load.into();
        p["cpu"] = super::machine::cpu();
        println!("{p}");
    } else {
        let f = |k: &str| p[k].as_f64().unwrap_or(f64::NAN);
        println!(
            "FMA peak {:.1} GFLOP/s per thread; fed from L1 {:.1} ({:.0}% of the peak; {}); load {}; {}",
            f("peak_gflops"),
            f("l1_fma_gflops"),
            100.0 * f("l1_fma_of_peak"),
            super::machine::PACE_HINT,
            load.map_or("?".into(), |l| format!("{l:.2}")),
            super::machine::cpu_line()
        );
    }
    Ok(())
}
