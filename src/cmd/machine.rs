//! Facts about the machine that measuring commands report next to their numbers.

/// The 1-minute load average, if the OS reports it: on a shared machine other processes move
/// the timings, so every benchmark prints it.
pub fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg").ok()?.split_whitespace().next()?.parse().ok()
}

/// The value of the first `/proc/cpuinfo` line named `field` (`model name`, `cpu MHz`), if any.
pub fn cpuinfo(field: &str) -> Option<String> {
    let info = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let line = info.lines().find(|l| l.split(':').next().is_some_and(|k| k.trim() == field))?;
    Some(line.split_once(':')?.1.trim().to_string())
}
