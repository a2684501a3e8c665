//! Facts about the machine that measuring commands report next to their numbers.

/// The 1-minute load average, if the OS reports it: on a shared machine other processes move
/// the timings, so every benchmark prints it.
pub fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg").ok()?.split_whitespace().next()?.parse().ok()
}
