//! The f32 math of the kernels' cell loops, written without libm calls (opaque calls keep
//! a loop scalar; x86-64's baseline has no rounding instruction, so even `floor` is one):
//! the crater profile, `floor`/`ceil`, and the fixed-width windows the row loops work on.
//!
//! The super-Gaussian crater profile `exp(-q^P)` (SPEC §2, `q = r² / 2σ²`) in a form the
//! compiler can vectorise: `2^(-log2(e) · 2^(P · log2 q))`, with `log2` and `2^x` written
//! as short f32 polynomials on the float's bits instead of calls into libm (`powf` and
//! `expf` are opaque calls that keep the kernels' cell loops scalar). WGSL twins:
//! `profile`, `exp2_poly` and `log2_poly` in `shaders/common.wgsl`, the same operations in
//! the same order (a device compiler may still fuse multiply–adds).
//!
//! Why not a lookup table: robust evaluation draws P and σ per perturbation sample
//! ([`crate::model::kernels::perturb`]), so a table over `q` for one P would serve only the
//! nominal sample; the polynomials serve every sample with no memory traffic.
//!
//! Accuracy: `log2_poly` is `2 atanh((m−1)/(m+1))` on the mantissa `m` in `[√½, √2)`,
//! series to `t⁹/9` (truncation below 3e-9); `exp2_poly` is `e^g`'s Taylor series to
//! degree 7 on `g = (t − round t) ln 2` in `[−0.35, 0.35]` (truncation below 6e-9). Over
//! `q` in `[0, 4]` and P in `[1, 50]` the profile is within **5e-7 absolute** of the f64
//! formula (`profile_is_within_its_stated_tolerance_of_the_f64_formula`), about four f32
//! ulps of 1: a crater depth moves by at most `A · E · 5e-7` ≈ 2e-6 mm.

/// ln 2.
pub const LN2: f32 = std::f32::consts::LN_2;
/// log2(e).
pub const LOG2E: f32 = std::f32::consts::LOG2_E;
/// 1.5 · 2^23: adding and subtracting it rounds an f32 of magnitude below 2^22 to the
/// nearest integer (ties to even, as WGSL's `round`), and the sum's low mantissa bits hold
/// that integer.
const ROUND_MAGIC: f32 = 12_582_912.0;
/// Bits of √½: mantissas are reduced to `[√½, √2)`.
pub const SQRT_HALF_BITS: i32 = 0x3f35_04f3;
/// `|t|` limit of [`exp2_poly`]: `2^±125` stays a normal f32 whatever the mantissa.
pub const EXP2_LIMIT: f32 = 125.0;

/// `2^t` for `t` clamped to `[-125, 125]`. WGSL twin: `exp2_poly`.
#[inline(always)]
pub fn exp2_poly(t: f32) -> f32 {
    let t = t.clamp(-EXP2_LIMIT, EXP2_LIMIT);
    let big = t + ROUND_MAGIC;
    let n = big - ROUND_MAGIC;
    let g = (t - n) * LN2;
    let e = 1.0
        + g * (1.0
            + g * (1.0 / 2.0
                + g * (1.0 / 6.0 + g * (1.0 / 24.0 + g * (1.0 / 120.0 + g * (1.0 / 720.0 + g * (1.0 / 5040.0)))))));
    let ni = big.to_bits().wrapping_sub(ROUND_MAGIC.to_bits());
    f32::from_bits(e.to_bits().wrapping_add(ni << 23))
}

/// `log2 x` for a positive normal `x` (`0` gives −127, denormals something finite below
/// −126: callers clamp or select). WGSL twin: `log2_poly`.
#[inline(always)]
pub fn log2_poly(x: f32) -> f32 {
    let bits = x.to_bits() as i32;
    let e = bits.wrapping_sub(SQRT_HALF_BITS) >> 23;
    let m = f32::from_bits(bits.wrapping_sub(e << 23) as u32);
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    let ln_m = 2.0 * t * (1.0 + t2 * (1.0 / 3.0 + t2 * (1.0 / 5.0 + t2 * (1.0 / 7.0 + t2 * (1.0 / 9.0)))));
    e as f32 + ln_m * LOG2E
}

/// The profile `exp(-q^p)`: exactly 1 below `q_flat` (where `q^p < 2^-26` and the f32
/// formula rounds to 1), else the polynomial form. WGSL twin: `profile`.
#[inline(always)]
pub fn profile(q: f32, p: f32, q_flat: f32) -> f32 {
    let s = exp2_poly(-LOG2E * exp2_poly(p * log2_poly(q)));
    if q < q_flat {
        1.0
    } else {
        s
    }
}

/// `x.floor()` without a libm call (the x86-64 baseline has no rounding instruction, and
/// `floorf` showed in the kernels' profiles). Floats of magnitude ≥ 2^23 are integers.
#[inline(always)]
pub fn floor_f32(x: f32) -> f32 {
    let t = x as i32 as f32;
    let f = if t > x { t - 1.0 } else { t };
    if x.abs() < 8_388_608.0 {
        f
    } else {
        x
    }
}

/// `x.ceil()` without a libm call (see [`floor_f32`]).
#[inline(always)]
pub fn ceil_f32(x: f32) -> f32 {
    -floor_f32(-x)
}

/// Cells of a footprint row handled together on a CPU without AVX2 (one SSE register):
/// the crater math runs over a fixed-width window of cells (a loop the compiler vectorises
/// without a scalar remainder), then the window's cost changes are added lane by lane into
/// the [`SLOTS`] partial sums. The width changes no result: a cell outside the crater adds
/// exactly `+0` to its sum however the row is cut into windows.
pub(crate) const LANES: usize = 4;
/// The window's width where the kernels run their AVX2 copies: two 256-bit registers, so
/// two independent chains run through the profile's polynomials at once (1.24× the batch
/// rate of 8-cell windows, one thread; 8 and 4 cells run alike on SSE).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) const LANES_AVX2: usize = 16;

/// The window's width where the kernels run their AVX-512 copies: one 512-bit register.
/// 32 cells (two registers, as on AVX2) was slower here: the footprint rows are ~12–18
/// cells wide, so a second register is mostly masked lanes.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) const LANES_AVX512: usize = 16;

/// Partial sums of a footprint's cost change: the cell in column `ix0 + c` of a row whose
/// footprint starts at `ix0` adds into sum `c mod SLOTS`, row after row, then
/// [`reduce_slots`] adds the sums in a fixed tree. So a window of `L` cells (`L` divides
/// `SLOTS`) adds lane by lane instead of through one serial chain, and every width gives
/// the same bits. WGSL twin: the `acc` array of `shaders/evaluate_shot.wgsl`.
pub const SLOTS: usize = 16;

/// The partial sums' total, in a fixed tree. WGSL twin: `reduce_slots` in
/// `shaders/evaluate_shot.wgsl`.
#[inline(always)]
pub fn reduce_slots(a: &[f32; SLOTS]) -> f32 {
    let h: [f32; 8] = std::array::from_fn(|j| a[j] + a[j + 8]);
    let q: [f32; 4] = std::array::from_fn(|j| h[j] + h[j + 4]);
    (q[0] + q[2]) + (q[1] + q[3])
}

/// Runs `f` compiled for AVX2 + FMA. Each kernel's call passes a closure around its
/// `_in` body (`#[inline(always)]`); the closure is called once and inlined here, so the
/// body is generated with the wider instructions and [`LANES_AVX2`]-cell windows (checked:
/// `objdump -d` shows ymm registers in both instances). The same bits as the baseline
/// (`kernels::exactness::the_vector_copies_compute_the_same_bits_as_the_baseline`).
///
/// # Safety
/// The CPU must have AVX2 and FMA ([`avx2`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// [`with_avx2`] for AVX-512 (F, BW, DQ, VL) with [`LANES_AVX512`]-cell windows: zmm
/// registers and mask registers for the lanes past a row's end. 1.19× the batch rate of
/// the AVX2 copy on this project's 2-core AMD EPYC machine (README, Benchmarks). Runs
/// `apply_shot`; `evaluate_shot` has its own AVX-512 copy, which evaluates the profile on
/// the crater wall's cells only (`kernels/avx512.rs`).
///
/// # Safety
/// The CPU must have AVX-512 F, BW, DQ, VL, AVX2 and FMA ([`avx512`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
pub(crate) unsafe fn with_avx512<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// Whether this CPU runs the kernels' AVX-512 copies. Like [`avx2`], the same bits as the
/// baseline; std caches the CPU's answers.
#[inline(always)]
pub(crate) fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512bw")
            && std::is_x86_feature_detected!("avx512dq")
            && std::is_x86_feature_detected!("avx512vl")
            && avx2()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether this CPU runs the kernels' AVX2 + FMA copies ([`crate::model::kernels::evaluate_shot`],
/// [`crate::model::kernels::apply_shot`]). Both copies compute the same bits: Rust never fuses a
/// multiply and an add unless told (`mul_add`), so enabling FMA only lets the compiler use
/// wider registers (`kernels::exactness::the_vector_copies_compute_the_same_bits_as_the_baseline`).
/// std caches the CPU's answer; the check is one atomic load.
#[inline(always)]
pub(crate) fn avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// A copy of the CPU kernels ([`crate::model::kernels::evaluate_shot`], [`crate::model::kernels::apply_shot`]).
/// Every copy computes the same bits (`kernels::exactness`), so which one runs changes
/// speed, never a plan; [`crate::model::kernels::copy`] chooses one by measuring them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum KernelCopy {
    /// Portable code, 4-cell windows.
    Baseline,
    /// AVX2 + FMA, 16-cell windows.
    Avx2,
    /// AVX-512 (F, BW, DQ, VL), 16-cell windows, `evaluate_shot` with a packed profile.
    Avx512,
}

impl KernelCopy {
    /// Every copy, narrowest first.
    pub const ALL: [KernelCopy; 3] = [KernelCopy::Baseline, KernelCopy::Avx2, KernelCopy::Avx512];

    /// Its short name (`RATS_KERNEL_COPY`, `rats bench --json`'s `kernel_copy`).
    pub fn name(self) -> &'static str {
        match self {
            KernelCopy::Baseline => "baseline",
            KernelCopy::Avx2 => "avx2",
            KernelCopy::Avx512 => "avx512",
        }
    }

    /// What it is, for reports.
    pub fn describe(self) -> &'static str {
        match self {
            KernelCopy::Baseline => "baseline, 4-cell windows",
            KernelCopy::Avx2 => "avx2+fma, 16-cell windows",
            KernelCopy::Avx512 => "avx512, 16-cell windows, packed profile",
        }
    }

    /// The copy of short name `s`.
    pub fn parse(s: &str) -> Option<KernelCopy> {
        KernelCopy::ALL.into_iter().find(|c| c.name() == s.trim())
    }

    /// Whether this CPU can run it.
    pub fn runs_here(self) -> bool {
        match self {
            KernelCopy::Baseline => true,
            KernelCopy::Avx2 => avx2(),
            KernelCopy::Avx512 => avx512(),
        }
    }
}

/// `f[i0..i0 + L]`, or where that runs past the end of `f`, the cells that exist and
/// `fill` after them (the lanes past a row's end are masked by the caller).
#[inline(always)]
pub(crate) fn window<const L: usize>(f: &[f32], i0: usize, fill: f32) -> [f32; L] {
    match f.get(i0..i0 + L) {
        Some(w) => w.try_into().unwrap_or([fill; L]),
        None => std::array::from_fn(|j| f.get(i0 + j).copied().unwrap_or(fill)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn profile_is_within_its_stated_tolerance_of_the_f64_formula() {
        let mut worst = 0.0f64;
        for pi in 0..=98 {
            let p = 1.0 + 0.5 * pi as f32;
            let q_flat = (-26.0 / p).exp2();
            for qi in 0..=40_000 {
                let q = qi as f32 * 1e-4;
                let want = if q < q_flat {
                    1.0
                } else {
                    (-(q as f64).powf(p as f64)).exp()
                };
                let got = profile(q, p, q_flat) as f64;
                worst = worst.max((got - want).abs());
            }
        }
        assert!(worst <= 5e-7, "worst {worst:e}");
        // Not trivially exact either: the f32 form differs from the f64 one somewhere.
        assert!(worst > 0.0);
    }

    #[test]
    fn exp2_and_log2_polynomials_match_libm_closely() {
        for k in -2000..=2000 {
            let t = k as f32 * 0.0617;
            let rel = (exp2_poly(t) as f64 / (t as f64).exp2() - 1.0).abs();
            assert!(rel <= 4e-7, "exp2({t}): {rel:e}");
        }
        // Integers are exact powers of two.
        assert_eq!(exp2_poly(-3.0), 0.125);
        assert_eq!(exp2_poly(10.0), 1024.0);
        // Clamped, never inf or denormal.
        assert_eq!(exp2_poly(400.0), exp2_poly(125.0));
        assert!(exp2_poly(-400.0).is_normal());
        for k in 1..=5000 {
            let x = k as f32 * 0.0013 + 1e-6;
            let err = (log2_poly(x) as f64 - (x as f64).log2()).abs();
            assert!(err <= 3e-7 * (x as f64).log2().abs().max(1.0), "log2({x}): {err:e}");
        }
        assert_eq!(log2_poly(1.0), 0.0);
        assert_eq!(log2_poly(0.25), -2.0);
        assert_eq!(log2_poly(0.0), -127.0);
    }
}
