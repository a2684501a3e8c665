//! Facts about the machine that measuring commands report next to their numbers.

/// The 1-minute load average, if the OS reports it: on a shared machine other processes move
/// the timings, so every benchmark prints it.
pub fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg").ok()?.split_whitespace().next()?.parse().ok()
}

/// The host's pace on the calling thread: `{peak, l1, l1_of_peak}` — the FMA peak
/// ([`shared::nn::simd_peak`]), the same FMAs fed from L1 ([`shared::nn::simd_l1_rate`]), both
/// GFLOP/s, and their ratio: on the first-generation EPYC ~1.0 when the core's caches serve us
/// alone, 0.6–0.7 when they are shared (most likely another tenant's hyperthread); our rates
/// drop with it, the peak does not. What it reads depends on the CPU: on the one Zen 5 (AVX-512)
/// host measured it read 0.44–0.60 throughout (2026-12-25, idle or not, the model's rates
/// moving by 1.8× meanwhile), so there it did not tell the two paces apart ([`PACE_HINT`]).
/// ~0.4 s.
pub fn pace() -> serde_json::Value {
    let (peak, l1) = (shared::nn::simd_peak(), shared::nn::simd_l1_rate());
    serde_json::json!({ "peak_gflops": peak, "l1_fma_gflops": l1, "l1_fma_of_peak": l1 / peak })
}

/// How to read `l1_fma_of_peak`, for the reports' one-line explanations (see [`pace`]).
pub const PACE_HINT: &str = "first-generation EPYC: ~100% when the core's caches serve us alone, 60–70% when they are shared; the one Zen 5 EPYC (AVX-512) measured read ~50% throughout and told nothing apart";

/// The value of the first `/proc/cpuinfo` line named `field` (`model name`, `cpu MHz`), if any.
pub fn cpuinfo(field: &str) -> Option<String> {
    field_of(&std::fs::read_to_string("/proc/cpuinfo").ok()?, field)
}

/// The value of the first line named `field` in a `/proc/cpuinfo` text.
fn field_of(info: &str, field: &str) -> Option<String> {
    let line = info.lines().find(|l| l.split(':').next().is_some_and(|k| k.trim() == field))?;
    Some(line.split_once(':')?.1.trim().to_string())
}

/// The CPU a figure was taken on, for the reports: `/proc/cpuinfo`'s model name, vendor, family,
/// model and stepping (a VM's model name alone — "AMD EPYC" — does not tell a first-generation
/// EPYC, whose 256-bit FMAs run at half rate, from a Zen 3), and the instruction set the
/// hand-written loops run with.
pub fn cpu() -> serde_json::Value {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let text = |field: &str| field_of(&info, field);
    let num = |field: &str| text(field).and_then(|v| v.parse::<u64>().ok());
    serde_json::json!({
        "model_name": text("model name"),
        "vendor": text("vendor_id"),
        "family": num("cpu family"),
        "model": num("model"),
        "stepping": num("stepping"),
        "simd": shared::nn::simd_level_name(),
    })
}

/// [`cpu`] in one line for the progress output: `AMD EPYC (family 23, model 1), avx2`.
pub fn cpu_line() -> String {
    let c = cpu();
    let name = c["model_name"].as_str().unwrap_or("unknown CPU").to_string();
    match (c["family"].as_u64(), c["model"].as_u64()) {
        (Some(f), Some(m)) => format!("{name} (family {f}, model {m}), {}", c["simd"].as_str().unwrap_or("?")),
        _ => format!("{name}, {}", c["simd"].as_str().unwrap_or("?")),
    }
}
