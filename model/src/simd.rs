//! Scalar building blocks that the compiler vectorises (no calls, no branches): `exp`, and
//! bf16 <-> f32 conversions; plus [`kernel!`], which compiles a function for AVX2 and AVX-512 as
//! well and picks the widest build the CPU has (the default x86-64 target only allows SSE2).

/// `e^x` for f32 within 2 ulp on [-87, 88] (Cephes' polynomial after `x = n ln 2 + r`): 0 below
/// -87.3, +inf above 88.7, NaN for NaN. No libm call, so loops over it vectorise.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5 * 2^23: adding it rounds to an integer held in the low mantissa bits.
    const MAGIC: f32 = 12_582_912.0;
    let xc = x.clamp(-87.3, 88.7);
    let t = xc * LOG2E + MAGIC;
    let n = t - MAGIC;
    let r = xc - n * LN2_HI - n * LN2_LO;
    let p = 1.987_569_1e-4_f32;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let p = p * r * r + r + 1.0;
    let ni = (t.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32);
    let scale = f32::from_bits((ni.wrapping_add(127) << 23) as u32);
    let y = p * scale;
    let y = if x < -87.3 { 0.0 } else { y };
    let y = if x > 88.7 { f32::INFINITY } else { y };
    if x.is_nan() {
        x
    } else {
        y
    }
}

/// A bf16 value (its bits) as f32: exact.
#[inline(always)]
pub(crate) fn bf16_to_f32(b: half::bf16) -> f32 {
    f32::from_bits((b.to_bits() as u32) << 16)
}

/// f32 to bf16, rounding to nearest even (as `half::bf16::from_f32` and candle do); NaN stays NaN.
#[inline(always)]
pub(crate) fn f32_to_bf16(x: f32) -> half::bf16 {
    let u = x.to_bits();
    let rounded = (u.wrapping_add(0x7fff + ((u >> 16) & 1)) >> 16) as u16;
    let nan = ((u >> 16) as u16) | 0x0040;
    half::bf16::from_bits(if x.is_nan() { nan } else { rounded })
}

/// Lanes of the reductions below: float sums are not reassociated by the compiler, so a loop
/// with one accumulator stays scalar; sixteen independent ones vectorise.
pub(crate) const LANES: usize = 16;

/// `sum(f(x))` over `x`, in [`LANES`] partial sums.
#[inline(always)]
pub(crate) fn sum_map(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; LANES];
    let chunks = x.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += f(v);
        }
    }
    acc.iter().sum::<f32>() + rest.iter().map(|&v| f(v)).sum::<f32>()
}

/// The largest value of `x` (-inf when empty; NaN values are skipped, as `f32::max` does).
#[inline(always)]
pub(crate) fn max(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let chunks = x.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = a.max(v);
        }
    }
    rest.iter()
        .chain(&acc)
        .fold(f32::NEG_INFINITY, |a, &b| a.max(b))
}

/// True when this CPU runs the AVX-512 builds of [`kernel!`] functions.
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx512() -> bool {
    use std::sync::OnceLock;
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512dq")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("fma")
    })
}

/// True when this CPU runs the AVX2 builds of [`kernel!`] functions (AVX2 and FMA: Haswell and
/// later, every AMD Zen).
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx2() -> bool {
    use std::sync::OnceLock;
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    })
}

/// Defines a function whose body is compiled three times, portable, with AVX2 and with AVX-512
/// enabled, the widest build the CPU has picked at run time: the loops in the body vectorise 8
/// or 16 wide (the default x86-64 target allows only SSE2's 4). The body is the same code in
/// each, and Rust neither reorders float sums nor contracts `a * b + c` without being asked, so
/// the three builds give the same bits.
macro_rules! kernel {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn portable($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
            fn avx512($($arg: $ty),*) {
                portable($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            fn avx2($($arg: $ty),*) {
                portable($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            if $crate::simd::has_avx512() {
                // SAFETY: the features `avx512` is compiled for were detected at run time.
                return unsafe { avx512($($arg),*) };
            }
            #[cfg(target_arch = "x86_64")]
            if $crate::simd::has_avx2() {
                // SAFETY: as above, for `avx2`'s.
                return unsafe { avx2($($arg),*) };
            }
            portable($($arg),*)
        }
    };
}
pub(crate) use kernel;

/// Seeded values uniform in [-scale, scale) (xorshift), as a bf16 CPU tensor of `shape`: the
/// inputs of the kernels' unit tests.
#[cfg(test)]
pub(crate) fn seeded(shape: &[usize], scale: f32, seed: u64) -> candle_core::Tensor {
    let len = shape.iter().product();
    let mut state = seed | 1;
    let v: Vec<f32> = (0..len)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            scale * (2.0 * ((state >> 11) as f32 / (1u64 << 53) as f32) - 1.0)
        })
        .collect();
    candle_core::Tensor::from_vec(v, shape, &candle_core::Device::Cpu)
        .and_then(|t| t.to_dtype(candle_core::DType::BF16))
        .expect("a CPU tensor of the given shape")
}

/// The largest |a - b| of two tensors of one shape, in f32 (kernels' unit tests).
#[cfg(test)]
pub(crate) fn max_abs_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
    let f = |t: &candle_core::Tensor| {
        t.to_dtype(candle_core::DType::F32)
            .and_then(|t| t.flatten_all())
            .expect("a CPU tensor")
    };
    (f(a) - f(b))
        .and_then(|d| d.abs())
        .and_then(|d| d.max(0))
        .and_then(|d| d.to_scalar::<f32>())
        .expect("tensors of one shape")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_within_two_ulp_of_libm() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let (got, want) = (exp(x) as f64, (x as f64).exp());
            worst = worst.max(((got - want) / want).abs());
            x += 0.001_37;
        }
        assert!(worst < 2.5e-7, "worst relative error {worst}");
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp(-200.0), 0.0);
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(f32::INFINITY), f32::INFINITY);
        assert!(exp(f32::NAN).is_nan());
    }

    #[test]
    fn bf16_conversions_match_half() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        for _ in 0..100_000 {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let x = f32::from_bits((state >> 32) as u32);
            let (ours, theirs) = (f32_to_bf16(x), half::bf16::from_f32(x));
            if x.is_nan() {
                assert!(ours.is_nan());
            } else {
                assert_eq!(ours.to_bits(), theirs.to_bits(), "{x:e}");
            }
            assert_eq!(bf16_to_f32(theirs).to_bits(), theirs.to_f32().to_bits());
        }
    }

    kernel! {
        fn exp_all(out: &mut [f32], x: &[f32]) {
            for (o, &x) in out.iter_mut().zip(x) {
                *o = exp(x);
            }
        }
    }

    /// Every build of a kernel gives the same bits (the widest this CPU has is taken, AVX-512 or
    /// AVX2; `exp` is the same arithmetic in each).
    #[test]
    fn kernels_run_their_body() {
        let x: Vec<f32> = (0..1000).map(|i| i as f32 / 10.0 - 50.0).collect();
        let mut out = vec![0f32; x.len()];
        exp_all(&mut out, &x);
        for (o, &x) in out.iter().zip(&x) {
            assert_eq!(o.to_bits(), exp(x).to_bits(), "exp({x})");
        }
    }
}
