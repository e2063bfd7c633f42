//! The fused CPU kernels (candle custom ops) of both networks: Molmo's softmax with a backward
//! pass and CLIP's quick_gelu, Contact-GraspNet's MLP epilogue, and the autograd switch that
//! picks differentiable ops for training. Each op runs on contiguous f32 CPU tensors, in
//! parallel with rayon; callers fall back to composed candle ops elsewhere.

use candle_core::{CpuStorage, DType, Layout, Shape, Tensor, D};
use rayon::prelude::*;

use crate::simd::{exp, kernel, max, sum_map};

type OpResult = candle_core::Result<(CpuStorage, Shape)>;

thread_local! {
    static DIFFERENTIABLE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// While alive, Molmo forwards on this thread use ops that have a backward pass: candle's fused
/// softmax, layer norm, RMS norm and rotary kernels have none, so training swaps in the composed
/// versions (same math, slower). Inference never needs it.
pub struct AutogradScope {
    previous: bool,
}

impl AutogradScope {
    pub fn enter() -> Self {
        Self {
            previous: DIFFERENTIABLE.with(|d| d.replace(true)),
        }
    }
}

impl Drop for AutogradScope {
    fn drop(&mut self) {
        DIFFERENTIABLE.with(|d| d.set(self.previous));
    }
}

/// True inside an [`AutogradScope`] on this thread.
pub(crate) fn differentiable() -> bool {
    DIFFERENTIABLE.with(|d| d.get())
}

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

/// Softmax over the last axis: candle's fused kernel, or under [`AutogradScope`] our fused CPU op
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
