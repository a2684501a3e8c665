//! `liftrl bench policy` end to end: the real binary, a short run per preset, the JSON report's
//! keys, and argument errors. No test asserts a speed.

mod util;

use std::time::Duration;

use util::*;

const DEADLINE: Duration = Duration::from_secs(120);

fn bench_json(args: &[&str]) -> serde_json::Value {
    let mut a = vec!["bench", "policy", "--json", "--seconds", "0.05", "--repeat", "1"];
    a.extend_from_slice(args);
    let out = run(&a, DEADLINE);
    assert!(out.status.success(), "liftrl {a:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert_eq!(stdout.lines().count(), 1, "stdout must hold exactly the JSON object:\n{stdout}");
    serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("not JSON ({e}):\n{stdout}"))
}

/// The report has every documented key, with positive rates.
#[test]
fn json_report_has_the_documented_keys() {
    for (preset, params) in [("small", 180_626u64), ("base", 705_298)] {
        let r = bench_json(&["--preset", preset, "--batch", "20", "--minibatch", "40", "--threads", "2"]);
        assert_eq!(r["preset"], preset);
        assert_eq!(r["params"], params);
        assert_eq!((r["batch"].as_u64(), r["minibatch"].as_u64(), r["threads"].as_u64()), (Some(20), Some(40), Some(2)));
        for key in ["infer_chunks_per_s", "train_samples_per_s", "infer_gflops", "train_gflops", "peak_gflops_per_thread"] {
            let v = r[key].as_f64().unwrap_or_else(|| panic!("{key} missing in {r}"));
            assert!(v > 0.0, "{key} = {v}");
        }
        // The peak is measured at the instruction set the report names, on the CPU it names.
        assert_eq!(r["cpu"]["simd"], r["simd"], "{r}");
        // Each pass's share of the peak is its GFLOP/s against the peak measured before its run
        // (one run each here), on both threads; a share is a fraction, not a percentage.
        for pass in ["infer", "train"] {
            let f = |key: &str| r[format!("{pass}_{key}")].as_f64().unwrap_or_else(|| panic!("{pass}_{key} missing in {r}"));
            let want = f("gflops") / (f("peak_gflops_per_thread") * 2.0);
            assert!((f("of_peak") - want).abs() <= 1e-9 * want, "{pass}: {} against {want}", f("of_peak"));
            assert!(f("of_peak_min") == f("of_peak") && f("of_peak_max") == f("of_peak"), "{r}");
            assert!(f("of_peak") > 0.0 && f("of_peak") < 2.0, "{pass}: share of the peak {}", f("of_peak"));
        }
    }
}

/// `--infer-only` leaves the training keys out; progress goes to stderr only.
#[test]
fn infer_only_and_progress_on_stderr() {
    let out = run(&["bench", "policy", "--infer-only", "--seconds", "0.05", "--repeat", "1", "--chunk-len", "8"], DEADLINE);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("chunks/s") && !stdout.contains("samples/s"), "{stdout}");
    assert!(stderr.contains("inference run 1/1"), "{stderr}");
    let r = bench_json(&["--infer-only"]);
    assert!(r.get("train_samples_per_s").is_none() && r["infer_chunks_per_s"].as_f64().is_some(), "{r}");
    // One run, so the pace is that run's L1-fed FMA rate over the peak measured before it.
    let f = |key: &str| r[key].as_f64().unwrap_or_else(|| panic!("{key} missing in {r}"));
    assert!(f("l1_fma_gflops_per_thread") > 0.0, "{r}");
    let want = f("l1_fma_gflops_per_thread") / f("peak_gflops_per_thread");
    assert!((f("l1_fma_of_peak") - want).abs() <= 1e-12, "l1_fma_of_peak {} against {want}", f("l1_fma_of_peak"));
    assert!(f("l1_fma_of_peak_min") == f("l1_fma_of_peak") && f("l1_fma_of_peak_max") == f("l1_fma_of_peak"), "{r}");
}

/// Bad arguments fail with a message that names them.
#[test]
fn bad_arguments_are_refused() {
    for (args, needle) in
        [(vec!["--threads", "0"], "--threads"), (vec!["--chunk-len", "0"], "chunk_len"), (vec!["--preset", "huge"], "huge")]
    {
        let mut a = vec!["bench", "policy", "--seconds", "0.05", "--repeat", "1"];
        a.extend_from_slice(&args);
        let out = run(&a, DEADLINE);
        assert!(!out.status.success(), "{a:?} should fail");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{a:?}: {err}");
    }
}

/// `bench pace`: the FMA peak, the FMAs fed from L1 and their ratio, as JSON and as one line.
#[test]
fn pace_reports_the_peak_and_the_l1_fed_rate() {
    let out = run(&["bench", "pace", "--json"], DEADLINE);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    let f = |key: &str| r[key].as_f64().unwrap_or_else(|| panic!("{key} missing in {r}"));
    assert!(f("peak_gflops") > 0.0 && f("l1_fma_gflops") > 0.0, "{r}");
    assert!((f("l1_fma_of_peak") - f("l1_fma_gflops") / f("peak_gflops")).abs() <= 1e-12, "{r}");
    assert_eq!(r["cpu"]["simd"].as_str().map(|s| ["avx512", "avx2", "baseline"].contains(&s)), Some(true), "{r}");
    let out = run(&["bench", "pace"], DEADLINE);
    let line = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && line.contains("FMA peak") && line.contains("fed from L1"), "{line}");
    let help = String::from_utf8_lossy(&run(&["bench", "pace", "--help"], DEADLINE).stdout).into_owned();
    assert!(help.contains("l1_fma_of_peak") && help.contains("hyperthread"), "the help says what the figures mean:\n{help}");
}
