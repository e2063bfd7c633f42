//! Fused CPU kernels for bf16 activations (inference only). candle's bf16 elementwise ops
//! convert and round one element at a time and came to most of a bf16 forward's time; these
//! read bf16, compute in f32 and round once per output, rows in parallel. Each entry point
//! falls back to candle's composed ops where it does not apply (other dtypes, devices,
//! shapes, or while gradients are recorded).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Shape, Tensor, D};
use half::bf16;
use rayon::prelude::*;

use crate::simd::{bf16_to_f32 as f32_of, exp, f32_to_bf16 as bf16_of, kernel};

type OpResult = candle_core::Result<(CpuStorage, Shape)>;

/// Elements per parallel task.
const CHUNK: usize = 1 << 14;

fn applies(x: &Tensor) -> bool {
    x.dtype() == DType::BF16 && x.device().is_cpu() && !crate::autograd::differentiable()
}

pub(crate) fn data<'a>(
    s: &'a CpuStorage,
    l: &Layout,
    what: &str,
) -> candle_core::Result<&'a [bf16]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::BF16(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("{what} must be a contiguous bf16 tensor"),
    }
}

/// `a + b` for two tensors of one shape (a residual connection).
pub(crate) fn add(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    if applies(a) && b.dtype() == DType::BF16 && a.dims() == b.dims() {
        return a.contiguous()?.apply_op2_no_bwd(&b.contiguous()?, &Add);
    }
    a + b
}

struct Add;

impl CustomOp2 for Add {
    fn name(&self) -> &'static str {
        "bf16-add"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> OpResult {
        let (a, b) = (data(s1, l1, "add lhs")?, data(s2, l2, "add rhs")?);
        if a.len() != b.len() {
            candle_core::bail!("bf16 add of {} and {} elements", a.len(), b.len());
        }
        let mut out = vec![bf16::ZERO; a.len()];
        out.par_chunks_mut(CHUNK)
            .zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK)))
            .for_each(|(o, (a, b))| add_rows(o, a, b));
        Ok((CpuStorage::BF16(out), l1.shape().clone()))
    }
}

/// `x * sigmoid(1.702 x)` (CLIP's quick_gelu) in one pass, or `None` where it does not apply.
pub(crate) fn quick_gelu(x: &Tensor) -> candle_core::Result<Option<Tensor>> {
    if !applies(x) {
        return Ok(None);
    }
    x.contiguous()?.apply_op1_no_bwd(&QuickGelu).map(Some)
}

struct QuickGelu;

impl CustomOp1 for QuickGelu {
    fn name(&self) -> &'static str {
        "bf16-quick-gelu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> OpResult {
        let x = data(s, l, "quick_gelu input")?;
        let mut out = vec![bf16::ZERO; x.len()];
        out.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK))
            .for_each(|(o, x)| quick_gelu_rows(o, x));
        Ok((CpuStorage::BF16(out), l.shape().clone()))
    }
}

/// RMS norm of bf16 rows with a bf16 weight, rounded as the reference does: the normalised row
/// in f32, cast to bf16, then multiplied by the weight in bf16. `None` where it does not apply.
pub(crate) fn rms_norm(x: &Tensor, w: &Tensor, eps: f64) -> candle_core::Result<Option<Tensor>> {
    if !applies(x) || w.dtype() != DType::BF16 || w.dims1()? != x.dim(D::Minus1)? {
        return Ok(None);
    }
    x.contiguous()?
        .apply_op2_no_bwd(&w.contiguous()?, &RmsNorm { eps: eps as f32 })
        .map(Some)
}

struct RmsNorm {
    eps: f32,
}

impl CustomOp2 for RmsNorm {
    fn name(&self) -> &'static str {
        "bf16-rms-norm"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> OpResult {
        let (x, w) = (
            data(s1, l1, "rms_norm input")?,
            data(s2, l2, "rms_norm weight")?,
        );
        let d = w.len().max(1);
        let mut out = vec![bf16::ZERO; x.len()];
        let eps = self.eps;
        out.par_chunks_mut(d)
            .zip(x.par_chunks(d))
            .for_each(|(o, x)| rms_row(o, x, w, eps));
        Ok((CpuStorage::BF16(out), l1.shape().clone()))
    }
}

kernel! {
    fn add_rows(o: &mut [bf16], a: &[bf16], b: &[bf16]) {
        for ((o, &a), &b) in o.iter_mut().zip(a).zip(b) {
            *o = bf16_of(f32_of(a) + f32_of(b));
        }
    }
}

kernel! {
    fn quick_gelu_rows(o: &mut [bf16], x: &[bf16]) {
        // Rounded after each step as candle's composed bf16 ops round (`x * 1.702` with the
        // constant in bf16, then `1 / (exp(-t) + 1)`, then the product), so that the fused
        // kernel gives the composed ops' results up to `exp`'s last bits.
        let c = f32_of(bf16_of(1.702));
        for (o, &x) in o.iter_mut().zip(x) {
            let x = f32_of(x);
            let t = f32_of(bf16_of(x * c));
            let e = f32_of(bf16_of(exp(-t)));
            let d = f32_of(bf16_of(e + 1.0));
            let s = f32_of(bf16_of(1.0 / d));
            *o = bf16_of(x * s);
        }
    }
}

kernel! {
    /// As candle's composed bf16 ops round: `g / (1 + exp(-g))` step by step, then the product.
    pub(crate) fn swiglu_row(o: &mut [bf16], up: &[bf16], gate: &[bf16]) {
        for ((o, &up), &g) in o.iter_mut().zip(up).zip(gate) {
            let g = f32_of(g);
            let e = f32_of(bf16_of(exp(-g)));
            let silu = f32_of(bf16_of(g / f32_of(bf16_of(1.0 + e))));
            *o = bf16_of(silu * f32_of(up));
        }
    }
}

kernel! {
    fn rms_row(o: &mut [bf16], x: &[bf16], w: &[bf16], eps: f32) {
        let ms = x.iter().map(|&v| f32_of(v) * f32_of(v)).sum::<f32>() / x.len().max(1) as f32;
        let denom = (ms + eps).sqrt();
        for ((o, &x), &w) in o.iter_mut().zip(x).zip(w) {
            let normed = f32_of(bf16_of(f32_of(x) / denom));
            *o = bf16_of(normed * f32_of(w));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(len: usize, scale: f32, seed: u64) -> Tensor {
        crate::simd::seeded(&[len], scale, seed)
    }

    use crate::simd::max_abs_diff;

    /// The residual add rounds as candle's bf16 add does: bit-identical.
    #[test]
    fn add_equals_candles_bf16_add() {
        let (a, b) = (values(3 * 1000, 4.0, 1), values(3 * 1000, 4.0, 2));
        let (a, b) = (a.reshape((3, 1000)).unwrap(), b.reshape((3, 1000)).unwrap());
        assert_eq!(
            max_abs_diff(&add(&a, &b).unwrap(), &(&a + &b).unwrap()),
            0.0
        );
    }

    /// The fused activations and norm against the composed candle ops in bf16: within one or
    /// two bf16 roundings (the composed ops round after each step; the fused ones once).
    #[test]
    fn fused_kernels_match_the_composed_ops() {
        let h = 96;
        let u = values(4 * 2 * h, 3.0, 3).reshape((4, 2 * h)).unwrap();
        let composed = (candle_nn::ops::silu(&u.narrow(1, h, h).unwrap()).unwrap()
            * u.narrow(1, 0, h).unwrap())
        .unwrap();
        let fused = crate::ops::swiglu(&u, h).unwrap();
        assert_eq!(fused.dims(), &[4, h]);
        // Outputs up to |3 * 3|: two bf16 roundings at that size are below 0.08.
        assert!(max_abs_diff(&fused, &composed) < 0.08);

        let x = values(4 * 256, 3.0, 4).reshape((4, 256)).unwrap();
        let composed = (&x * candle_nn::ops::sigmoid(&(&x * 1.702).unwrap()).unwrap()).unwrap();
        let fused = quick_gelu(&x).unwrap().expect("bf16 on the CPU");
        assert!(max_abs_diff(&fused, &composed) < 0.05);

        let w = values(256, 2.0, 5);
        let xf = x.to_dtype(DType::F32).unwrap();
        let ms = xf.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
        let composed = xf
            .broadcast_div(&(ms + 1e-6).unwrap().sqrt().unwrap())
            .unwrap()
            .to_dtype(DType::BF16)
            .unwrap()
            .broadcast_mul(&w)
            .unwrap();
        let fused = rms_norm(&x, &w, 1e-6).unwrap().expect("bf16 on the CPU");
        // Normalised values are ~1 and weights up to 2: one rounding there is below 0.016.
        assert!(max_abs_diff(&fused, &composed) < 0.02);
    }

    /// Off the bf16 CPU path every entry point defers to candle.
    #[test]
    fn other_dtypes_fall_back() {
        let x = values(8, 1.0, 6).to_dtype(DType::F32).unwrap();
        assert!(quick_gelu(&x).unwrap().is_none());
        let _scope = crate::AutogradScope::enter();
        let b = values(8, 1.0, 7);
        assert!(quick_gelu(&b).unwrap().is_none());
    }
}
