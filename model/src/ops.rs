//! The fused CPU kernels (candle custom ops) of both networks, one op type per operation with
//! its dtype dispatch inside `cpu_fwd` (as candle-nn's `ops.rs`): Molmo's softmax (f32, with a
//! backward pass), CLIP's quick_gelu (f32 with a backward pass, bf16), the residual add (f32,
//! bf16), SwiGLU and the projector's silu product, the decoder's RMS norm (bf16),
//! Contact-GraspNet's MLP epilogue (f32), and the product of f32 activations with a bf16
//! matrix (`dense::bf16_weight_linear`). Each runs on contiguous CPU tensors, rows in parallel
//! with rayon; the entry functions fall back to candle's composed ops elsewhere (other dtypes and
//! devices), and inside an [`AutogradScope`](crate::autograd::AutogradScope) (training) to the
//! differentiable ones. The bf16 kernels read bf16, compute in f32 and round as candle's composed
//! bf16 ops round (docs/models.md, "bf16").

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Shape, Tensor, D};
use half::bf16;
use rayon::prelude::*;

use crate::autograd::differentiable;
use crate::simd::{
    bf16_to_f32 as f32_of, exp, f32_to_bf16 as bf16_of, kernel, max, sum_map, LANES,
};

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

/// The data of a contiguous bf16 CPU tensor, or an error naming `what`.
fn contiguous_bf16<'a>(
    s: &'a CpuStorage,
    l: &Layout,
    what: &str,
) -> candle_core::Result<&'a [bf16]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::BF16(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("{what} must be a contiguous bf16 tensor"),
    }
}

/// Elements per parallel task of the element-wise kernels.
const CHUNK: usize = 1 << 14;

/// `f(out, x)` over parallel chunks of one input.
fn map1<T: Copy + Default + Send + Sync>(x: &[T], f: impl Fn(&mut [T], &[T]) + Sync) -> Vec<T> {
    let mut out = vec![T::default(); x.len()];
    out.par_chunks_mut(CHUNK)
        .zip(x.par_chunks(CHUNK))
        .for_each(|(o, x)| f(o, x));
    out
}

/// `f(out, a, b)` over parallel chunks of two inputs of one length.
fn map2<T: Copy + Default + Send + Sync>(
    a: &[T],
    b: &[T],
    what: &str,
    f: impl Fn(&mut [T], &[T], &[T]) + Sync,
) -> candle_core::Result<Vec<T>> {
    if a.len() != b.len() {
        candle_core::bail!("{what} of {} and {} elements", a.len(), b.len());
    }
    let mut out = vec![T::default(); a.len()];
    out.par_chunks_mut(CHUNK)
        .zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK)))
        .for_each(|(o, (a, b))| f(o, a, b));
    Ok(out)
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

/// `x * sigmoid(1.702 x)`, CLIP's activation. On the CPU one fused, parallel pass (the composed
/// ops would make three passes, one of them single-threaded): f32 with a backward pass, bf16
/// outside training; the composed ops elsewhere.
pub(crate) fn quick_gelu(x: &Tensor) -> candle_core::Result<Tensor> {
    let cpu = x.device().is_cpu();
    match x.dtype() {
        DType::F32 if cpu => x.contiguous()?.apply_op1(QuickGelu),
        DType::BF16 if cpu && !differentiable() => x.contiguous()?.apply_op1_no_bwd(&QuickGelu),
        _ => x * candle_nn::ops::sigmoid(&(x * 1.702)?)?,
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

kernel! {
    fn quick_gelu_rows_bf16(o: &mut [bf16], x: &[bf16]) {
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

impl CustomOp1 for QuickGelu {
    fn name(&self) -> &'static str {
        "quick-gelu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> OpResult {
        let out = match storage {
            CpuStorage::F32(_) => CpuStorage::F32(map1(
                contiguous_f32(storage, layout, "quick-gelu input")?,
                quick_gelu_rows,
            )),
            CpuStorage::BF16(_) => CpuStorage::BF16(map1(
                contiguous_bf16(storage, layout, "quick-gelu input")?,
                quick_gelu_rows_bf16,
            )),
            _ => candle_core::bail!("quick-gelu input must be f32 or bf16"),
        };
        Ok((out, layout.shape().clone()))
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

/// `a + b` of two tensors of one shape (a residual connection): for f32 and bf16 on the CPU one
/// parallel pass (candle's add of contiguous tensors is single-threaded), bit-identical to
/// candle's; the composed op elsewhere and while gradients are recorded.
pub(crate) fn residual_add(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    let fused = a.device().is_cpu()
        && matches!(a.dtype(), DType::F32 | DType::BF16)
        && b.dtype() == a.dtype()
        && a.dims() == b.dims()
        && !differentiable();
    if fused {
        return a.contiguous()?.apply_op2_no_bwd(&b.contiguous()?, &Add);
    }
    a + b
}

struct Add;

kernel! {
    fn add_row(o: &mut [f32], a: &[f32], b: &[f32]) {
        for ((o, &a), &b) in o.iter_mut().zip(a).zip(b) {
            *o = a + b;
        }
    }
}

kernel! {
    fn add_row_bf16(o: &mut [bf16], a: &[bf16], b: &[bf16]) {
        for ((o, &a), &b) in o.iter_mut().zip(a).zip(b) {
            *o = bf16_of(f32_of(a) + f32_of(b));
        }
    }
}

impl CustomOp2 for Add {
    fn name(&self) -> &'static str {
        "residual-add"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> OpResult {
        let out = match (s1, s2) {
            (CpuStorage::F32(_), CpuStorage::F32(_)) => CpuStorage::F32(map2(
                contiguous_f32(s1, l1, "add lhs")?,
                contiguous_f32(s2, l2, "add rhs")?,
                "add",
                add_row,
            )?),
            (CpuStorage::BF16(_), CpuStorage::BF16(_)) => CpuStorage::BF16(map2(
                contiguous_bf16(s1, l1, "add lhs")?,
                contiguous_bf16(s2, l2, "add rhs")?,
                "add",
                add_row_bf16,
            )?),
            _ => candle_core::bail!("add inputs must both be f32 or both bf16"),
        };
        Ok((out, l1.shape().clone()))
    }
}

// ------------------------------------------------------------------------------------------------
// RMS norm
// ------------------------------------------------------------------------------------------------

/// RMS norm of bf16 rows with a bf16 weight on the CPU, rounded as the reference does: the
/// normalised row in f32, cast to bf16, then multiplied by the weight in bf16. `None` where it
/// does not apply (other dtypes and devices, training): the caller's composed ops.
pub(crate) fn rms_norm(x: &Tensor, w: &Tensor, eps: f64) -> candle_core::Result<Option<Tensor>> {
    let fused = x.device().is_cpu()
        && x.dtype() == DType::BF16
        && w.dtype() == DType::BF16
        && !differentiable()
        && w.dims1()? == x.dim(D::Minus1)?;
    if !fused {
        return Ok(None);
    }
    x.contiguous()?
        .apply_op2_no_bwd(&w.contiguous()?, &RmsNorm { eps: eps as f32 })
        .map(Some)
}

struct RmsNorm {
    eps: f32,
}

kernel! {
    fn rms_row_bf16(o: &mut [bf16], x: &[bf16], w: &[bf16], eps: f32) {
        let ms = x.iter().map(|&v| f32_of(v) * f32_of(v)).sum::<f32>() / x.len().max(1) as f32;
        let denom = (ms + eps).sqrt();
        for ((o, &x), &w) in o.iter_mut().zip(x).zip(w) {
            let normed = f32_of(bf16_of(f32_of(x) / denom));
            *o = bf16_of(normed * f32_of(w));
        }
    }
}

impl CustomOp2 for RmsNorm {
    fn name(&self) -> &'static str {
        "rms-norm"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> OpResult {
        let out = match (s1, s2) {
            (CpuStorage::BF16(_), CpuStorage::BF16(_)) => {
                let x = contiguous_bf16(s1, l1, "rms_norm input")?;
                let w = contiguous_bf16(s2, l2, "rms_norm weight")?;
                let d = w.len().max(1);
                let mut out = vec![bf16::ZERO; x.len()];
                let eps = self.eps;
                out.par_chunks_mut(d)
                    .zip(x.par_chunks(d))
                    .for_each(|(o, x)| rms_row_bf16(o, x, w, eps));
                CpuStorage::BF16(out)
            }
            _ => candle_core::bail!("rms-norm runs on bf16 (f32 takes candle's composed ops)"),
        };
        Ok((out, l1.shape().clone()))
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
        return gate
            .contiguous()?
            .apply_op2_no_bwd(&up.contiguous()?, &SiluMul);
    }
    candle_nn::ops::silu(gate)? * up
}

struct SiluMul;

impl CustomOp2 for SiluMul {
    fn name(&self) -> &'static str {
        "silu-mul"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> OpResult {
        let out = match (s1, s2) {
            (CpuStorage::F32(_), CpuStorage::F32(_)) => CpuStorage::F32(map2(
                contiguous_f32(s1, l1, "silu-mul gate")?,
                contiguous_f32(s2, l2, "silu-mul factor")?,
                "silu-mul",
                silu_mul_row,
            )?),
            _ => candle_core::bail!("silu-mul inputs must be f32"),
        };
        Ok((out, l1.shape().clone()))
    }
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
                contiguous_bf16(storage, layout, "swiglu input")?,
                h,
                swiglu_row_bf16,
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
    /// As candle's composed bf16 ops round: `g / (1 + exp(-g))` step by step, then the product.
    fn swiglu_row_bf16(o: &mut [bf16], up: &[bf16], gate: &[bf16]) {
        for ((o, &up), &g) in o.iter_mut().zip(up).zip(gate) {
            let g = f32_of(g);
            let e = f32_of(bf16_of(exp(-g)));
            let silu = f32_of(bf16_of(g / f32_of(bf16_of(1.0 + e))));
            *o = bf16_of(silu * f32_of(up));
        }
    }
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

#[cfg(test)]
mod bf16_tests {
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
            max_abs_diff(&residual_add(&a, &b).unwrap(), &(&a + &b).unwrap()),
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
        let fused = quick_gelu(&x).unwrap();
        assert_eq!(fused.dtype(), DType::BF16);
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

    /// Off the bf16 CPU path the norm defers to the caller's composed ops, and in training the
    /// bf16 activation is candle's composed one (exactly).
    #[test]
    fn other_dtypes_fall_back() {
        let x = values(8, 1.0, 6).to_dtype(DType::F32).unwrap();
        let w = values(8, 1.0, 8).to_dtype(DType::F32).unwrap();
        assert!(rms_norm(&x, &w, 1e-6).unwrap().is_none());
        let _scope = crate::autograd::AutogradScope::enter();
        let b = values(8, 1.0, 7);
        let composed = (&b * candle_nn::ops::sigmoid(&(&b * 1.702).unwrap()).unwrap()).unwrap();
        assert_eq!(max_abs_diff(&quick_gelu(&b).unwrap(), &composed), 0.0);
        let bw = values(8, 1.0, 9);
        assert!(rms_norm(&b, &bw, 1e-6).unwrap().is_none());
    }
}

// ------------------------------------------------------------------------------------------------
// Products with a bf16 matrix under f32 activations
// ------------------------------------------------------------------------------------------------

/// `x W^T` of a contiguous f32 `x` `[m, k]` and a contiguous bf16 `W` `[n, k]`, as f32
/// `[m, n]`. Below [`BF16_DOT_ROWS`] rows (decode) each output is a dot product over `k` in
/// [`LANES`] partial sums, `W`'s rows in parallel, each read once for all `m` rows and widened
/// in registers; from it on (x86-64) `W` is converted to f32 a slab of rows at a time (in
/// parallel) and each slab's product written by gemm straight into its columns of the output.
pub(crate) struct Bf16Product;

/// From this many input rows on, [`Bf16Product`] converts slabs of the matrix for gemm.
pub(crate) const BF16_DOT_ROWS: usize = 16;

/// Rows of `W` per parallel task of [`Bf16Product`]'s dot products.
const BF16_ROWS_PER_TASK: usize = 32;

kernel! {
    /// `out[j * m + i] = x_i . w_j` for the rows `w_j` of one task (`x` holds `m` rows of `k`).
    fn bf16_dots(out: &mut [f32], x: &[f32], w: &[bf16], k: usize) {
        let m = x.len() / k;
        for (j, wr) in w.chunks_exact(k).enumerate() {
            for (i, xr) in x.chunks_exact(k).enumerate() {
                let mut acc = [0f32; LANES];
                let (wc, xc) = (wr.chunks_exact(LANES), xr.chunks_exact(LANES));
                let mut s = 0f32;
                for (&a, &b) in wc.remainder().iter().zip(xc.remainder()) {
                    s += b * f32_of(a);
                }
                for (wv, xv) in wc.zip(xc) {
                    for l in 0..LANES {
                        acc[l] += xv[l] * f32_of(wv[l]);
                    }
                }
                out[j * m + i] = acc.iter().sum::<f32>() + s;
            }
        }
    }
}

impl CustomOp2 for Bf16Product {
    fn name(&self) -> &'static str {
        "bf16-matrix-product"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> OpResult {
        let x = contiguous_f32(s1, l1, "the input of a bf16-matrix product")?;
        let w = contiguous_bf16(s2, l2, "the matrix of a bf16-matrix product")?;
        let (m, k) = l1.shape().dims2()?;
        let (n, k2) = l2.shape().dims2()?;
        if k != k2 || k == 0 {
            candle_core::bail!("bf16-matrix product of [{m}, {k}] and [{n}, {k2}]^T");
        }
        if m == 0 || n == 0 {
            return Ok((CpuStorage::F32(Vec::new()), Shape::from((m, n))));
        }
        if m >= BF16_DOT_ROWS {
            return slab_products(x, w, m, n, k, BF16_SLAB);
        }
        let out = by_outputs(n, m, BF16_ROWS_PER_TASK, |first, o| {
            bf16_dots(o, x, &w[first * k..(first + o.len() / m) * k], k)
        });
        Ok((CpuStorage::F32(out), Shape::from((m, n))))
    }
}

/// The `[m, n]` (row-major) outputs of a product of `m >= 1` rows computed output by output:
/// `f(first, chunk)` fills the outputs `first..first + chunk.len() / m` for every row (`chunk`
/// is `[outputs, m]`), in parallel runs of `per_task` outputs; transposed at the end when there
/// are several rows. Decode's products on stored matrices: [`Bf16Product`], and
/// `quantized::q4k_rows` on Q4_K blocks.
pub(crate) fn by_outputs(
    n: usize,
    m: usize,
    per_task: usize,
    f: impl Fn(usize, &mut [f32]) + Sync,
) -> Vec<f32> {
    let mut by_output = vec![0f32; n * m];
    by_output
        .par_chunks_mut(per_task * m)
        .enumerate()
        .for_each(|(t, chunk)| f(t * per_task, chunk));
    if m == 1 {
        return by_output;
    }
    let mut out = vec![0f32; n * m];
    for (j, ys) in by_output.chunks_exact(m).enumerate() {
        for (i, &y) in ys.iter().enumerate() {
            out[i * n + j] = y;
        }
    }
    out
}

kernel! {
    fn bf16_to_f32_chunk(o: &mut [f32], x: &[bf16]) {
        for (o, &x) in o.iter_mut().zip(x) {
            *o = f32_of(x);
        }
    }
}

/// f32 values per converted slab of a bf16 matrix in [`Bf16Product`] (64 MiB).
const BF16_SLAB: usize = 1 << 24;

#[cfg(target_arch = "x86_64")]
thread_local! {
    /// The converted slab, kept between products on the thread that runs them (a fresh buffer's
    /// page faults cost more than its conversion): at most [`BF16_SLAB`] values, 64 MiB.
    static SLAB: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// [`Bf16Product`]'s many-rows product in slabs of at most `slab_values` converted values.
#[cfg(target_arch = "x86_64")]
fn slab_products(
    x: &[f32],
    w: &[bf16],
    m: usize,
    n: usize,
    k: usize,
    slab_values: usize,
) -> OpResult {
    SLAB.with_borrow_mut(|slab| slab_products_in(slab, x, w, (m, n, k), slab_values))
}

#[cfg(target_arch = "x86_64")]
fn slab_products_in(
    slab: &mut Vec<f32>,
    x: &[f32],
    w: &[bf16],
    (m, n, k): (usize, usize, usize),
    slab_values: usize,
) -> OpResult {
    let rows = (slab_values / k).clamp(1, n);
    if slab.len() < rows * k {
        slab.resize(rows * k, 0.0);
    }
    let mut out: Vec<f32> = Vec::with_capacity(m * n);
    let threads = rayon::current_num_threads();
    for j in (0..n).step_by(rows) {
        let nc = rows.min(n - j);
        let part = &mut slab[..nc * k];
        part.par_chunks_mut(CHUNK)
            .zip(w[j * k..(j + nc) * k].par_chunks(CHUNK))
            .for_each(|(o, x)| bf16_to_f32_chunk(o, x));
        // SAFETY: dst is the `m x nc` block at column `j` of the `m x n` row-major output
        // (row stride n), inside its capacity; lhs is `x` (`m x k`, row stride k) and rhs the
        // slab read as its transpose (`k x nc`: element (t, c) at c * k + t), both in bounds.
        // With `read_dst` false gemm writes every element of the block without reading it.
        unsafe {
            gemm::gemm(
                m,
                nc,
                k,
                out.as_mut_ptr().add(j),
                1,
                n as isize,
                false,
                x.as_ptr(),
                1,
                k as isize,
                part.as_ptr(),
                k as isize,
                1,
                0.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::Rayon(threads),
            );
        }
    }
    // SAFETY: the slabs' blocks cover every column of every row, so all m * n values are written.
    unsafe { out.set_len(m * n) };
    Ok((CpuStorage::F32(out), Shape::from((m, n))))
}

#[cfg(not(target_arch = "x86_64"))]
fn slab_products(_: &[f32], _: &[bf16], _: usize, _: usize, _: usize, _: usize) -> OpResult {
    candle_core::bail!(
        "the bf16 slab product is built for x86-64 only (elsewhere: candle's matmul)"
    )
}

#[cfg(all(test, target_arch = "x86_64"))]
mod slab_tests {
    use super::*;
    use crate::simd::seeded;

    /// The slab product gives the f32 product of the stored matrix however the matrix is cut
    /// (one slab, several of one size with a shorter last one, one row each).
    #[test]
    fn slab_products_are_the_f32_product_in_any_cut() {
        let (m, n, k) = (20, 70, 37);
        let x = seeded(&[m, k], 1.0, 1).to_dtype(DType::F32).unwrap();
        let w = seeded(&[n, k], 1.0, 2);
        let want = x
            .matmul(&w.to_dtype(DType::F32).unwrap().t().unwrap())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let xs = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let ws = w.flatten_all().unwrap().to_vec1::<bf16>().unwrap();
        for slab in [n * k, 16 * k, k] {
            let (out, shape) = slab_products(&xs, &ws, m, n, k, slab).unwrap();
            assert_eq!(shape.dims(), [m, n]);
            let CpuStorage::F32(out) = out else {
                panic!("f32 out")
            };
            for (a, b) in out.iter().zip(&want) {
                assert!(
                    (a - b).abs() <= 1e-5 * b.abs().max(1.0),
                    "slab {slab}: {a} vs {b}"
                );
            }
        }
    }
}
