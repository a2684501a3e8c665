//! Run-time SIMD dispatch for the hand-written loops.
//!
//! The workspace builds for the baseline x86-64 target (SSE2), so LLVM would vectorise our loops
//! 4 lanes wide. [`simd_fn!`] compiles a function body three times — AVX-512, AVX2+FMA and
//! baseline — and picks the best the CPU offers at run time (faer does the same for its matmul
//! kernels). Bodies are written as plain loops over slices with independent lanes (see
//! [`dot`]), so every variant computes bit-identical results: Rust never contracts `a * b + c`
//! into a fused multiply-add, and reductions use a fixed 16-lane order. Where a body asks for
//! one (`f32::mul_add`: GELU's polynomials, the Gaussian log-probability) the AVX-512 and AVX2
//! variants issue `vfmadd` and the baseline calls the runtime's `fmaf`, correctly rounded like it
//! (the same bits, slowly: a CPU without FMA is not one liftrl is tuned for).

/// Instruction-set level picked at run time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Level {
    /// AVX-512 F + VL, AVX2, FMA.
    V4,
    /// AVX2 + FMA.
    V3,
    /// Whatever the build target has (SSE2 on x86-64).
    Base,
}

/// The best level this CPU supports (std caches the CPUID probe).
#[inline]
pub(crate) fn level() -> Level {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
        {
            return Level::V4;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            return Level::V3;
        }
    }
    Level::Base
}

/// The instruction set the hand-written loops run with on this CPU: `avx512`, `avx2` or
/// `baseline`.
pub fn simd_level_name() -> &'static str {
    match level() {
        Level::V4 => "avx512",
        Level::V3 => "avx2",
        Level::Base => "baseline",
    }
}

/// The f32 GFLOP/s of fused multiply-adds at the vector width of [`simd_level_name`] on the
/// calling thread, **measured**: independent
/// FMA chains (more than latency × units, so the units never wait) for ~40 ms, the best of 5
/// runs after a warm-up. Measured rather than computed from the clock and the lanes, because
/// neither is known here: a VM's `/proc/cpuinfo` gives the base clock, not the boost, and the
/// width of the FMA units differs within one instruction set (Zen 1 runs a 256-bit FMA as two
/// 128-bit halves, half the rate of Zen 3 or a Xeon at the same clock).
pub fn simd_peak() -> f64 {
    best_gflops(|| fma_chains(PEAK_ITERS))
}

/// GFLOP/s of `run` (which returns the FLOPs it did): the best of 5 timed runs after one
/// untimed warm-up, in which clocks and (on Xeons) the wide-vector frequency licence settle.
fn best_gflops(run: impl Fn() -> u64) -> f64 {
    let rate = || {
        let t = std::time::Instant::now();
        let flops = run();
        flops as f64 / t.elapsed().as_secs_f64() / 1e9
    };
    rate();
    (0..5).map(|_| rate()).fold(0.0, f64::max)
}

/// Iterations of [`fma_chains`] per timed run (~40 ms at 32 GFLOP/s with AVX2).
const PEAK_ITERS: u64 = 6_000_000;

/// Runs `iters` rounds of independent multiply-adds at the best level; returns the FLOPs done.
fn fma_chains(iters: u64) -> u64 {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::*;
        /// 16 chains of 16 lanes (32 zmm registers hold them and the two constants).
        #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
        fn v4(iters: u64) -> u64 {
            #[allow(unused_unsafe)]
            // SAFETY: the intrinsics need the features this function is compiled with.
            unsafe {
                let (m, c) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
                let mut a = [_mm512_set1_ps(1.0); 16];
                for _ in 0..std::hint::black_box(iters) {
                    for x in a.iter_mut() {
                        *x = _mm512_fmadd_ps(*x, m, c);
                    }
                }
                std::hint::black_box(a);
            }
            iters * 16 * 16 * 2
        }
        /// 12 chains of 8 lanes (14 of the 16 ymm registers).
        #[target_feature(enable = "avx2,fma")]
        fn v3(iters: u64) -> u64 {
            #[allow(unused_unsafe)]
            // SAFETY: as above.
            unsafe {
                let (m, c) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
                let mut a = [_mm256_set1_ps(1.0); 12];
                for _ in 0..std::hint::black_box(iters) {
                    for x in a.iter_mut() {
                        *x = _mm256_fmadd_ps(*x, m, c);
                    }
                }
                std::hint::black_box(a);
            }
            iters * 12 * 8 * 2
        }
        match level() {
            // SAFETY: `level()` checked that the CPU has these features.
            Level::V4 => return unsafe { v4(iters) },
            // SAFETY: as above.
            Level::V3 => return unsafe { v3(iters) },
            Level::Base => {}
        }
    }
    // Baseline: 8 chains of a separate multiply and add, 4 lanes (what SSE2 loops can do).
    let mut a = [[1.0f32; 4]; 8];
    for _ in 0..std::hint::black_box(iters) {
        for x in a.iter_mut() {
            for l in x.iter_mut() {
                *l = *l * 0.999_999 + 1e-7;
            }
        }
    }
    std::hint::black_box(a);
    iters * 8 * 4 * 2
}

/// The f32 GFLOP/s of the same multiply-adds as [`simd_peak`] with one operand of each loaded
/// from a 16 KB buffer (inside any L1 data cache), **measured** on the calling thread the same
/// way: ~20 ms runs, the best of 5 after a warm-up. It is how fast the core feeds its FMA units
/// from its own cache right now, which a matmul kernel needs and a register-only chain does not:
/// 0.95–1.00 of the peak on a first-generation EPYC VM at its fast pace, 0.6–0.7 at its slow one
/// (most likely another tenant's hyperthread busy on the same physical core), while
/// [`simd_peak`] holds; the model's rates follow this figure, not the peak.
pub fn simd_l1_rate() -> f64 {
    let buf = vec![1e-7f32; L1_FLOATS];
    best_gflops(|| fma_from(&buf, L1_PASSES))
}

/// Floats of [`simd_l1_rate`]'s buffer: 16 KB, half the smallest L1 data cache of an x86-64
/// core with AVX2.
const L1_FLOATS: usize = 4096;

/// Passes over that buffer per timed run (~20 ms at 30 GFLOP/s).
const L1_PASSES: u64 = 75_000;

/// `passes` times over `buf` (a multiple of 128 floats): 8 independent accumulators, each
/// multiply-add taking one operand from `buf` (the multiplier behind `black_box`, so that LLVM
/// cannot fold a product by 1 into an add); returns the FLOPs done.
fn fma_from(buf: &[f32], passes: u64) -> u64 {
    assert!(buf.len().is_multiple_of(128), "whole rounds of 8 × 16 lanes");
    /// 8 chains of 4 lanes, a separate multiply and add (what SSE2 loops can do).
    fn base(buf: &[f32], passes: u64) {
        let m = std::hint::black_box(0.999_999f32);
        let mut a = [[0.0f32; 4]; 8];
        for _ in 0..std::hint::black_box(passes) {
            for round in buf.chunks_exact(32) {
                for (j, x) in a.iter_mut().enumerate() {
                    for (l, v) in x.iter_mut().enumerate() {
                        *v += round[4 * j + l] * m;
                    }
                }
            }
        }
        std::hint::black_box(a);
    }
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::*;
        /// 8 chains of 16 lanes, each round one 512-byte stretch of `buf`.
        #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
        fn v4(buf: &[f32], passes: u64) {
            #[allow(unused_unsafe)]
            // SAFETY: the intrinsics need the features this function is compiled with; every
            // load reads 16 floats inside `buf` (its length is a multiple of 128).
            unsafe {
                let m = _mm512_set1_ps(std::hint::black_box(0.999_999));
                let mut a = [_mm512_setzero_ps(); 8];
                for _ in 0..std::hint::black_box(passes) {
                    for round in buf.chunks_exact(128) {
                        for (j, x) in a.iter_mut().enumerate() {
                            *x = _mm512_fmadd_ps(_mm512_loadu_ps(round.as_ptr().add(16 * j)), m, *x);
                        }
                    }
                }
                std::hint::black_box(a);
            }
        }
        /// 8 chains of 8 lanes, two rounds of 256 bytes per 128 floats.
        #[target_feature(enable = "avx2,fma")]
        fn v3(buf: &[f32], passes: u64) {
            #[allow(unused_unsafe)]
            // SAFETY: as above, 8 floats per load.
            unsafe {
                let m = _mm256_set1_ps(std::hint::black_box(0.999_999));
                let mut a = [_mm256_setzero_ps(); 8];
                for _ in 0..std::hint::black_box(passes) {
                    for round in buf.chunks_exact(64) {
                        for (j, x) in a.iter_mut().enumerate() {
                            *x = _mm256_fmadd_ps(_mm256_loadu_ps(round.as_ptr().add(8 * j)), m, *x);
                        }
                    }
                }
                std::hint::black_box(a);
            }
        }
        match level() {
            // SAFETY: `level()` checked that the CPU has these features.
            Level::V4 => unsafe { v4(buf, passes) },
            // SAFETY: as above.
            Level::V3 => unsafe { v3(buf, passes) },
            Level::Base => base(buf, passes),
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    base(buf, passes);
    passes * buf.len() as u64 * 2
}

/// Defines `fn name(args) -> ret { body }` compiled for each [`Level`] and dispatched at run
/// time. The body must not be generic; helpers it calls must be `#[inline(always)]` so they are
/// compiled with the caller's target features.
macro_rules! simd_fn {
    ($(#[$attr:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$attr])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn imp($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                fn v4($($arg: $ty),*) $(-> $ret)? { imp($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                fn v3($($arg: $ty),*) $(-> $ret)? { imp($($arg),*) }
                match $crate::nn::simd::level() {
                    // SAFETY: `level()` checked that the CPU has these features.
                    $crate::nn::simd::Level::V4 => return unsafe { v4($($arg),*) },
                    // SAFETY: as above.
                    $crate::nn::simd::Level::V3 => return unsafe { v3($($arg),*) },
                    $crate::nn::simd::Level::Base => {}
                }
            }
            imp($($arg),*)
        }
    };
}
pub(crate) use simd_fn;

/// Floats per SIMD block: the lanes of the fixed-order reductions, and the blocks of the
/// hand-written kernels (samples in attention, rows in LayerNorm).
pub(crate) const LANES: usize = 16;

/// The block of [`LANES`] floats of `s` at `at`.
#[inline(always)]
pub(crate) fn load(s: &[f32], at: usize) -> &[f32; LANES] {
    s[at..at + LANES].try_into().expect("LANES floats")
}

/// The block of [`LANES`] floats of `s` at `at`, writable.
#[inline(always)]
pub(crate) fn load_mut(s: &mut [f32], at: usize) -> &mut [f32; LANES] {
    (&mut s[at..at + LANES]).try_into().expect("LANES floats")
}

/// `Σ a[i]·b[i]` in a fixed order: 16 independent partial sums (one AVX-512 register, two AVX2
/// registers), then a pairwise tree. Vectorises at every level and gives the same bits at every
/// level.
#[inline(always)]
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = [0.0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..LANES {
            acc[l] += x[l] * y[l];
        }
    }
    if !ra.is_empty() {
        let (x, y) = (padded(ra), padded(rb));
        for l in 0..LANES {
            acc[l] += x[l] * y[l];
        }
    }
    reduce(acc)
}

/// `Σ a[i]` in the same fixed order as [`dot`].
#[inline(always)]
pub(crate) fn sum(a: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let ca = a.chunks_exact(LANES);
    let ra = ca.remainder();
    for x in ca {
        for l in 0..LANES {
            acc[l] += x[l];
        }
    }
    if !ra.is_empty() {
        let x = padded(ra);
        for l in 0..LANES {
            acc[l] += x[l];
        }
    }
    reduce(acc)
}

/// [`sum`] of four slices of one length at once: four independent chains of adds, each in
/// [`sum`]'s order (same bits). Four named accumulators, not a `[[f32; LANES]; 4]`: with the
/// array and the reductions after it, LLVM split the sums into 2-lane pieces (`bias_grad` ran
/// at a third of this version's rate).
#[inline(always)]
pub(crate) fn sum4(a: [&[f32]; 4]) -> [f32; 4] {
    let len = a[0].len();
    debug_assert!(a.iter().all(|s| s.len() == len));
    let [r0, r1, r2, r3] = a;
    let (mut a0, mut a1, mut a2, mut a3) = ([0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES]);
    let full = len - len % LANES;
    let mut add = |x0: &[f32; LANES], x1: &[f32; LANES], x2: &[f32; LANES], x3: &[f32; LANES]| {
        for l in 0..LANES {
            a0[l] += x0[l];
            a1[l] += x1[l];
            a2[l] += x2[l];
            a3[l] += x3[l];
        }
    };
    for i in (0..full).step_by(LANES) {
        add(load(r0, i), load(r1, i), load(r2, i), load(r3, i));
    }
    if full < len {
        add(&padded(&r0[full..]), &padded(&r1[full..]), &padded(&r2[full..]), &padded(&r3[full..]));
    }
    [reduce(a0), reduce(a1), reduce(a2), reduce(a3)]
}

/// The tail of a slice (fewer than [`LANES`] floats) as a zero-padded block, which the sums
/// add whole: `+0.0` leaves every partial sum as it was (but a `-0.0` one, which becomes
/// `+0.0`), and a tail added lane by lane with a run-time count could take the accumulators
/// out of registers for the whole loop before it.
#[inline(always)]
pub(crate) fn padded(tail: &[f32]) -> [f32; LANES] {
    let mut t = [0.0f32; LANES];
    t[..tail.len()].copy_from_slice(tail);
    t
}

/// The sum of a block of partial sums, pairwise (the fixed order of [`dot`] and [`sum`]).
#[inline(always)]
pub(crate) fn reduce(mut acc: [f32; LANES]) -> f32 {
    let mut w = LANES / 2;
    while w > 0 {
        for l in 0..w {
            acc[l] += acc[l + w];
        }
        w /= 2;
    }
    acc[0]
}

/// `e^x` for f32, Cephes' `expf` scheme: `x = n·ln 2 + r` with |r| ≤ ln2/2 (Cody–Waite split of
/// ln 2), a degree-7 polynomial for `e^r`, and `2^n` built from the exponent bits. Inputs are
/// clamped to [−87, 88] (results stay normal; `e^−∞` gives 1.6e−38, callers that need exact
/// zeros mask). Max relative error ~2e−7 (see the test). Unlike libm's `expf` it inlines and
/// vectorises.
#[inline(always)]
pub(crate) fn exp_fast(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 · 2²³: adding it rounds to an integer
    let x = x.clamp(-87.0, 88.0);
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = ((((1.987_569_1e-4f32 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 1.666_666_5e-1) * r + 0.5;
    let e = r * r * p + r + 1.0;
    // 2^n from the exponent bits. `t` lies in [2^23, 2^24), where the ulp is 1, so its low
    // mantissa bits hold `n` exactly: integer arithmetic on the bits gives `n + 127` without a
    // float-to-int conversion (Rust's saturating `as i32` does not vectorise).
    let biased = t.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127);
    e * f32::from_bits(biased << 23)
}

simd_fn! {
    /// `y[i] += x[i]`, dispatched (the gradient slabs' sum; a plain loop in a closure would
    /// compile for the baseline).
    pub(crate) fn add_assign(y: &mut [f32], x: &[f32]) {
        for (y, &x) in y.iter_mut().zip(x) {
            *y += x;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    simd_fn! {
        fn dispatched_dot(a: &[f32], b: &[f32]) -> f32 { dot(a, b) }
    }

    simd_fn! {
        fn dispatched_sum4(a: [&[f32]; 4]) -> [f32; 4] { sum4(a) }
    }

    simd_fn! {
        fn dispatched_sum(a: &[f32]) -> f32 { sum(a) }
    }

    /// `sum4` is four `sum`s to the bit, for lengths with and without a tail (the bias
    /// gradient relies on it: its features go four at a time, the rest one at a time).
    #[test]
    fn sum4_gives_the_bits_of_four_sums() {
        for len in 0..70 {
            let rows: Vec<Vec<f32>> = (0..4).map(|u| (0..len).map(|i| ((i * 7 + u * 13) % 23) as f32 * 0.37 - 3.1).collect()).collect();
            let got = dispatched_sum4(std::array::from_fn(|u| &rows[u][..]));
            for u in 0..4 {
                let want = dispatched_sum(&rows[u]);
                assert_eq!(got[u].to_bits(), want.to_bits(), "len {len}, row {u}: {} vs {want}", got[u]);
                let plain: f64 = rows[u].iter().map(|&x| x as f64).sum();
                assert!((got[u] as f64 - plain).abs() < 1e-4 * plain.abs().max(1.0), "len {len}: {} vs {plain}", got[u]);
            }
        }
    }

    #[test]
    fn exp_fast_matches_f64() {
        let mut worst = 0.0f64;
        for i in -870_000..=880_000 {
            let x = i as f32 * 1e-4;
            let e = exp_fast(x) as f64;
            let r = (x as f64).exp();
            worst = worst.max((e - r).abs() / r);
        }
        assert!(worst < 3e-7, "max relative error {worst:e}");
        assert_eq!(exp_fast(0.0), 1.0);
        assert!(exp_fast(f32::NEG_INFINITY) < 1e-37);
    }

    #[test]
    fn reductions_match_f64_and_every_level_agrees() {
        for n in [0usize, 1, 7, 16, 17, 64, 100] {
            let a: Vec<f32> = (0..n).map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.3).collect();
            let b: Vec<f32> = (0..n).map(|i| ((i * 13 % 7) as f32 - 3.0) * 0.7).collect();
            let exact: f64 = a.iter().zip(&b).map(|(&x, &y)| x as f64 * y as f64).sum();
            let d = dot(&a, &b);
            assert!((d as f64 - exact).abs() <= 1e-5 * (1.0 + exact.abs()), "n={n}: {d} vs {exact}");
            assert_eq!(dispatched_dot(&a, &b).to_bits(), d.to_bits(), "levels disagree at n={n}");
            let s: f64 = a.iter().map(|&x| x as f64).sum();
            assert!((sum(&a) as f64 - s).abs() <= 1e-5 * (1.0 + s.abs()));
            let rev: Vec<f32> = a.iter().rev().copied().collect();
            let four = sum4([&a, &b, &rev, &a]);
            let one = [sum(&a), sum(&b), sum(&rev), sum(&a)];
            assert_eq!(four.map(f32::to_bits), one.map(f32::to_bits), "sum4 is not sum at n={n}");
        }
    }
}
