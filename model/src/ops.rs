//! The fused CPU kernels (candle custom ops) of both networks: Molmo's softmax with a backward
//! pass and CLIP's quick_gelu, Contact-GraspNet's MLP epilogue. Each op runs on contiguous f32
//! CPU tensors, in parallel with rayon; callers fall back to composed candle ops elsewhere, and
//! inside an [`AutogradScope`](crate::autograd::AutogradScope) (training) to the differentiable
//! ones.

use candle_core::{CpuStorage, DType, Layout, Shape, Tensor, D};
use rayon::prelude::*;

use crate::autograd::differentiable;
use crate::simd::{exp, kernel, max, sum_map};

type OpResult = candle_core::Result<(CpuStorage, Shape)>;

/// The data of a contiguous f32 CPU tensor, or an error naming `what`.
pub(crate) fn contiguous_f32<'a>(
    s: &'a CpuStorage,
    l: &Layout,
    what: &str,
) -> candle_core::Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("{what} must be a contiguous f32 tensor"),
    }
}

/// A contiguous f32 tensor's data and its last dimension (the row length).
fn f32_rows<'a>(
    s: &'a CpuStorage,
    l: &Layout,
    what: &str,
) -> candle_core::Result<(&'a [f32], usize)> {
    let d = l.dims().last().copied().unwrap_or(1).max(1);
    Ok((contiguous_f32(s, l, what)?, d))
}

/// True when `x` can take the fused CPU kernels.
fn fused(x: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == DType::F32
}

// ------------------------------------------------------------------------------------------------
// Softmax over the last axis, with a backward pass
// ------------------------------------------------------------------------------------------------

/// Softmax over the last axis: candle's fused kernel, or under [`AutogradScope`](crate::autograd::AutogradScope) our fused CPU op
/// with a backward pass (the composed ops elsewhere).
pub(crate) fn softmax_last(x: &Tensor) -> candle_core::Result<Tensor> {
    // Half-precision inputs: exponentials and the row sum in f32 (a bf16 sum over hundreds of
    // keys loses most of its 8 mantissa bits), the result back in the input's dtype.
    let dtype = x.dtype();
    if matches!(dtype, DType::BF16 | DType::F16) {
        return softmax_last(&x.to_dtype(DType::F32)?)?.to_dtype(dtype);
    }
    if fused(x) {
        let x = x.contiguous()?;
        if !differentiable() {
            return x.apply_op1_no_bwd(&SoftmaxLast);
        }
        x.apply_op1(SoftmaxLast)
    } else if !differentiable() {
        candle_nn::ops::softmax_last_dim(x)
    } else {
        candle_nn::ops::softmax(x, D::Minus1)
    }
}

/// Row softmax of a contiguous f32 tensor (max-subtracted), rows in parallel.
struct SoftmaxLast;

impl candle_core::CustomOp1 for SoftmaxLast {
    fn name(&self) -> &'static str {
        "softmax-last-autograd"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> OpResult {
        let (src, d) = f32_rows(storage, layout, "softmax input")?;
        let mut dst = vec![0f32; src.len()];
        dst.par_chunks_mut(d)
            .zip(src.par_chunks(d))
            .for_each(|(o, x)| softmax_row(o, x));
        Ok((CpuStorage::F32(dst), layout.shape().clone()))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        // dx = y * (g - sum(g * y)) per row.
        Ok(Some(res.contiguous()?.apply_op2_no_bwd(
            &grad_res.contiguous()?,
            &SoftmaxLastBwd,
        )?))
    }
}

kernel! {
    fn softmax_row(o: &mut [f32], x: &[f32]) {
        let m = max(x);
        for (o, &v) in o.iter_mut().zip(x) {
            *o = exp(v - m);
        }
        let inv = 1.0 / sum_map(o, |v| v);
        for o in o.iter_mut() {
            *o *= inv;
        }
    }
}

struct SoftmaxLastBwd;

impl candle_core::CustomOp2 for SoftmaxLastBwd {
    fn name(&self) -> &'static str {
        "softmax-last-bwd"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> OpResult {
        let (y, d) = f32_rows(s1, l1, "softmax output")?;
        let (g, _) = f32_rows(s2, l2, "softmax gradient")?;
        let mut dst = vec![0f32; y.len()];
        dst.par_chunks_mut(d)
            .zip(y.par_chunks(d).zip(g.par_chunks(d)))
            .for_each(|(o, (y, g))| {
                let dot: f32 = y.iter().zip(g).map(|(a, b)| a * b).sum();
                for ((o, &y), &g) in o.iter_mut().zip(y).zip(g) {
                    *o = y * (g - dot);
                }
            });
        Ok((CpuStorage::F32(dst), l1.shape().clone()))
    }
}

// ------------------------------------------------------------------------------------------------
// quick_gelu
// ------------------------------------------------------------------------------------------------

/// `x * sigmoid(1.702 x)`, CLIP's activation. On CPU f32 one fused, parallel pass (the composed
/// ops would make three passes, one of them single-threaded); elsewhere the composed ops.
pub(crate) fn quick_gelu(x: &Tensor) -> candle_core::Result<Tensor> {
    if let Some(y) = crate::bf16_ops::quick_gelu(x)? {
        return Ok(y);
    }
    if fused(x) {
        x.contiguous()?.apply_op1(QuickGelu)
    } else {
        x * candle_nn::ops::sigmoid(&(x * 1.702)?)?
    }
}

struct QuickGelu;

kernel! {
    fn quick_gelu_rows(d: &mut [f32], s: &[f32]) {
        for (d, &x) in d.iter_mut().zip(s) {
            *d = x / (1.0 + exp(-1.702 * x));
        }
    }
}

impl candle_core::CustomOp1 for QuickGelu {
    fn name(&self) -> &'static str {
        "quick-gelu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> OpResult {
        let src = contiguous_f32(storage, layout, "quick-gelu input")?;
        let mut dst = vec![0f32; src.len()];
        dst.par_chunks_mut(1 << 14)
            .zip(src.par_chunks(1 << 14))
            .for_each(|(d, s)| quick_gelu_rows(d, s));
        Ok((CpuStorage::F32(dst), layout.shape().clone()))
    }

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        // d/dx x s(ax) = s + a x s (1 - s), with s = sigmoid(ax).
        let s = candle_nn::ops::sigmoid(&(arg * 1.702)?)?;
        let ds = (&s + ((arg * 1.702)? * &s)?.mul(&(1.0 - &s)?)?)?;
        Ok(Some(grad_res.mul(&ds)?))
    }
}

// ------------------------------------------------------------------------------------------------
// Residual add
// ------------------------------------------------------------------------------------------------

/// `a + b` of two tensors of one shape (a residual connection): for bf16 and f32 on the CPU one
/// parallel pass (candle's add of contiguous tensors is single-threaded), bit-identical to
/// candle's; the composed op elsewhere and while gradients are recorded.
pub(crate) fn residual_add(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    if a.dtype() == DType::BF16 {
        return crate::bf16_ops::add(a, b);
    }
    if fused(a) && b.dtype() == DType::F32 && a.dims() == b.dims() && !differentiable() {
        let add = Zip2 {
            name: "f32-add",
            row: add_row,
        };
        return a.contiguous()?.apply_op2_no_bwd(&b.contiguous()?, &add);
    }
    a + b
}

/// An element-wise op of two contiguous f32 tensors of one length: `row(out, a, b)` over
/// parallel chunks.
struct Zip2 {
    name: &'static str,
    row: fn(&mut [f32], &[f32], &[f32]),
}

impl candle_core::CustomOp2 for Zip2 {
    fn name(&self) -> &'static str {
        self.name
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> OpResult {
        let (a, b) = (
            contiguous_f32(s1, l1, "first input")?,
            contiguous_f32(s2, l2, "second input")?,
        );
        if a.len() != b.len() {
            candle_core::bail!("{} of {} and {} elements", self.name, a.len(), b.len());
        }
        let mut out = vec![0f32; a.len()];
        out.par_chunks_mut(1 << 14)
            .zip(a.par_chunks(1 << 14).zip(b.par_chunks(1 << 14)))
            .for_each(|(o, (a, b))| (self.row)(o, a, b));
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

kernel! {
    fn add_row(o: &mut [f32], a: &[f32], b: &[f32]) {
        for ((o, &a), &b) in o.iter_mut().zip(a).zip(b) {
            *o = a + b;
        }
    }
}

// ------------------------------------------------------------------------------------------------
// SwiGLU
// ------------------------------------------------------------------------------------------------

/// `silu(gate) * up` of a SwiGLU whose last axis holds `up` in its first `hidden` columns and
/// `gate` in the next `hidden` (the decoder's fused `ff_proj`): one fused, parallel pass for bf16
/// or f32 on the CPU (candle's silu of the strided half is one single-threaded pass, the product
/// another), the composed ops elsewhere and while gradients are recorded.
pub(crate) fn swiglu(u: &Tensor, hidden: usize) -> candle_core::Result<Tensor> {
    let cpu = u.device().is_cpu() && matches!(u.dtype(), DType::F32 | DType::BF16);
    if cpu && !differentiable() && u.dim(D::Minus1)? == 2 * hidden {
        return u.contiguous()?.apply_op1_no_bwd(&SwiGlu { hidden });
    }
    let up = u.narrow(D::Minus1, 0, hidden)?;
    let gate = u.narrow(D::Minus1, hidden, hidden)?;
    candle_nn::ops::silu(&gate)? * up
}

/// `silu(gate) * up` of two tensors of one shape (the projector's `w1 x` and `w3 x`): fused on
/// the CPU in f32 as [`swiglu`], composed elsewhere.
pub(crate) fn silu_mul(gate: &Tensor, up: &Tensor) -> candle_core::Result<Tensor> {
    if fused(gate) && up.dtype() == DType::F32 && gate.dims() == up.dims() && !differentiable() {
        let op = Zip2 {
            name: "silu-mul",
            row: silu_mul_row,
        };
        return gate.contiguous()?.apply_op2_no_bwd(&up.contiguous()?, &op);
    }
    candle_nn::ops::silu(gate)? * up
}

struct SwiGlu {
    hidden: usize,
}

impl candle_core::CustomOp1 for SwiGlu {
    fn name(&self) -> &'static str {
        "swiglu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> OpResult {
        let h = self.hidden;
        let storage = match storage {
            CpuStorage::F32(_) => CpuStorage::F32(halves(
                contiguous_f32(storage, layout, "swiglu input")?,
                h,
                |o, up, gate| silu_mul_row(o, gate, up),
            )),
            CpuStorage::BF16(_) => CpuStorage::BF16(halves(
                crate::bf16_ops::data(storage, layout, "swiglu input")?,
                h,
                crate::bf16_ops::swiglu_row,
            )),
            _ => candle_core::bail!("swiglu input must be f32 or bf16"),
        };
        let mut dims = layout.dims().to_vec();
        if let Some(last) = dims.last_mut() {
            *last = h;
        }
        Ok((storage, Shape::from(dims)))
    }
}

/// `row(out, up, gate)` over rows of `2 h` values whose halves are `up` and `gate`, in parallel.
fn halves<T: Copy + Default + Send + Sync>(
    u: &[T],
    h: usize,
    row: impl Fn(&mut [T], &[T], &[T]) + Sync,
) -> Vec<T> {
    let mut out = vec![T::default(); u.len() / 2];
    out.par_chunks_mut(h.max(1))
        .zip(u.par_chunks((2 * h).max(1)))
        .for_each(|(o, u)| {
            let (up, gate) = u.split_at(h);
            row(o, up, gate)
        });
    out
}

kernel! {
    /// `gate / (1 + exp(-gate)) * up`, candle's silu times the factor.
    fn silu_mul_row(o: &mut [f32], gate: &[f32], up: &[f32]) {
        for ((o, &g), &u) in o.iter_mut().zip(gate).zip(up) {
            *o = g / (1.0 + exp(-g)) * u;
        }
    }
}

// ------------------------------------------------------------------------------------------------
// Contact-GraspNet's MLP epilogue
// ------------------------------------------------------------------------------------------------

/// `bn(relu(x + offset))` of one Contact-GraspNet MLP layer, optionally max-pooling groups of
/// `pool` consecutive rows, with BatchNorm folded into `scale`/`shift`. As a 2-input op the rows
/// are the input's; as a 3-input op they are gathered from the first input by a u32 row index
/// (the edge gather). Row r adds offset row `r / per`.
pub(crate) struct MlpEpilogue<'a> {
    pub per: usize,
    pub pool: usize,
    pub scale: &'a [f32],
    pub shift: &'a [f32],
}

impl MlpEpilogue<'_> {
    /// `src_row(r)` gives input row r; the result has `n_rows / pool` rows of `h`.
    fn run<'s>(
        &self,
        n_rows: usize,
        h: usize,
        offset: &[f32],
        src_row: impl Fn(usize) -> Option<&'s [f32]> + Sync,
    ) -> candle_core::Result<Vec<f32>> {
        let out_rows = n_rows / self.pool;
        let mut out: Vec<f32> = Vec::with_capacity(out_rows * h);
        let (scale, shift) = (self.scale, self.shift);
        let failed = std::sync::atomic::AtomicBool::new(false);
        out.spare_capacity_mut()
            .par_chunks_mut(h * 16)
            .enumerate()
            .for_each(|(chunk, o)| {
                for (oi, orow) in o.chunks_exact_mut(h).enumerate() {
                    let row = chunk * 16 + oi;
                    for c in orow.iter_mut() {
                        c.write(f32::NEG_INFINITY);
                    }
                    for k in 0..self.pool {
                        let r = row * self.pool + k;
                        let Some(x) = src_row(r) else {
                            failed.store(true, std::sync::atomic::Ordering::Relaxed);
                            return;
                        };
                        let off = &offset[(r / self.per) * h..(r / self.per + 1) * h];
                        for c in 0..h {
                            let v = (x[c] + off[c]).max(0.0) * scale[c] + shift[c];
                            // SAFETY: written with -inf just above.
                            let cur = unsafe { orow[c].assume_init_mut() };
                            if v > *cur || k == 0 {
                                *cur = v;
                            }
                        }
                    }
                }
            });
        if failed.into_inner() {
            candle_core::bail!("epilogue: a gathered row index is out of range");
        }
        // SAFETY: every element of the spare capacity was written above (each output row is
        // initialised to -inf before its pooled values).
        unsafe { out.set_len(out_rows * h) };
        Ok(out)
    }
}

impl candle_core::CustomOp2 for MlpEpilogue<'_> {
    fn name(&self) -> &'static str {
        "cgn-epilogue"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> OpResult {
        let x = contiguous_f32(s1, l1, "epilogue input")?;
        let off = contiguous_f32(s2, l2, "epilogue offset")?;
        let (r, h) = l1.shape().dims2()?;
        let out = self.run(r, h, off, |i| x.get(i * h..(i + 1) * h))?;
        Ok((CpuStorage::F32(out), (r / self.pool, h).into()))
    }
}

impl candle_core::CustomOp3 for MlpEpilogue<'_> {
    fn name(&self) -> &'static str {
        "cgn-gather-epilogue"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> OpResult {
        let src = contiguous_f32(s1, l1, "epilogue source")?;
        let rows = match (s2, l2.contiguous_offsets()) {
            (CpuStorage::U32(v), Some((a, b))) => &v[a..b],
            _ => candle_core::bail!("epilogue: rows must be a contiguous u32 tensor"),
        };
        let off = contiguous_f32(s3, l3, "epilogue offset")?;
        let h = l1.shape().dims2()?.1;
        let out = self.run(rows.len(), h, off, |i| {
            let j = *rows.get(i)? as usize;
            src.get(j * h..(j + 1) * h)
        })?;
        Ok((CpuStorage::F32(out), (rows.len() / self.pool, h).into()))
    }
}

#[cfg(test)]
mod swiglu_tests {
    use super::*;

    /// The fused f32 SwiGLU and silu-product against candle's composed ops: within a few ulp
    /// (our `exp` is within 2 ulp of libm's).
    #[test]
    fn fused_swiglu_matches_the_composed_ops() {
        let u = crate::simd::seeded(&[3, 5, 2 * 100], 8.0, 11)
            .to_dtype(DType::F32)
            .unwrap();
        let up = u.narrow(2, 0, 100).unwrap();
        let gate = u.narrow(2, 100, 100).unwrap();
        let want = (candle_nn::ops::silu(&gate).unwrap() * &up).unwrap();
        let rel = |a: &Tensor| {
            let d = (a - &want).unwrap().abs().unwrap().max_all().unwrap();
            d.to_scalar::<f32>().unwrap() / 64.0
        };
        assert_eq!(swiglu(&u, 100).unwrap().dims(), &[3, 5, 100]);
        assert!(rel(&swiglu(&u, 100).unwrap()) < 1e-6);
        let (g, p) = (gate.contiguous().unwrap(), up.contiguous().unwrap());
        assert!(rel(&silu_mul(&g, &p).unwrap()) < 1e-6);
    }

    /// The parallel f32 residual add is candle's add, bit for bit.
    #[test]
    fn residual_add_is_candles_add() {
        let a = crate::simd::seeded(&[7, 3000], 5.0, 12)
            .to_dtype(DType::F32)
            .unwrap();
        let b = crate::simd::seeded(&[7, 3000], 5.0, 13)
            .to_dtype(DType::F32)
            .unwrap();
        let d = (residual_add(&a, &b).unwrap() - (&a + &b).unwrap()).unwrap();
        assert_eq!(
            d.abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap(),
            0.0
        );
    }
}
