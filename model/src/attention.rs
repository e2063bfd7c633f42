//! Scaled dot-product attention of the ViT, the pooling layer and the decoder. For inference on a
//! CPU the query rows go in blocks, so the f32 scores held at once stay under [`SCORE_BYTES`]
//! whatever the prompt's length (never the whole [heads, T, T]), and the causal mask is applied
//! inside the softmax (no mask tensor). Training and other devices take candle's composed ops,
//! the causal mask a [T, Lk] tensor broadcast over the heads.

use candle_core::{CpuStorage, CustomOp1, DType, Device, Layout, Shape, Tensor};
use half::bf16;
use rayon::prelude::*;

use crate::autograd::differentiable;
use crate::dense::{batched_matmul, bf16_kernels, matmul, Bf16Kernels};
use crate::ops::{contiguous_f32, softmax_last};
use crate::simd::{exp, f32_to_bf16, kernel, max, sum_map};

/// Most bytes of f32 scores one block of query rows computes at once (all heads together).
pub(crate) const SCORE_BYTES: usize = 32 << 20;

/// Fewest query rows in a block (smaller products waste the matmul kernels).
const MIN_BLOCK_ROWS: usize = 64;

/// The causal mask of a query whose rows are runs of `len` consecutive positions from `start`
/// (the decoder stacks the query heads of a GQA group as one longer query): row `r` sees the
/// keys at positions `0..=start + r % len`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Causal {
    pub start: usize,
    pub len: usize,
}

impl Causal {
    /// How many keys (a prefix) row `r` of the query sees.
    fn visible(&self, r: usize) -> usize {
        self.start + r % self.len + 1
    }

    /// 0 / -inf mask [len, lk] for the composed ops (adding 0 or -inf is exact in any dtype).
    fn mask(&self, lk: usize, device: &Device) -> candle_core::Result<Tensor> {
        let mask: Vec<f32> = (0..self.len)
            .flat_map(|i| {
                (0..lk).map(move |j| {
                    if j < self.visible(i) {
                        0.0
                    } else {
                        f32::NEG_INFINITY
                    }
                })
            })
            .collect();
        Tensor::from_vec(mask, (self.len, lk), device)
    }
}

/// `softmax(q k^T * scale + mask) v` of `q` [N, G, R, D] against `k`, `v` [N, G, Lk, D], in
/// `q`'s dtype. The softmax is always f32; `f32_scores` makes the products f32 too (the
/// reference's `float32_attention` of the ViT), else they run in the inputs' dtype (oneDNN's
/// bf16 products accumulate and write f32 scores either way).
pub(crate) fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    causal: Option<Causal>,
    f32_scores: bool,
) -> candle_core::Result<Tensor> {
    attend(q, k, v, scale, causal, f32_scores, SCORE_BYTES)
}

/// [`attention`] with `score_bytes` for the scores' budget.
fn attend(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    causal: Option<Causal>,
    f32_scores: bool,
    score_bytes: usize,
) -> candle_core::Result<Tensor> {
    let dtype = q.dtype();
    let onednn_bf16 = dtype == DType::BF16 && bf16_kernels() == Bf16Kernels::OneDnn;
    let (q, k, v) = if f32_scores && dtype != DType::F32 && !onednn_bf16 {
        (
            q.to_dtype(DType::F32)?,
            k.to_dtype(DType::F32)?,
            v.to_dtype(DType::F32)?,
        )
    } else {
        (q.clone(), k.clone(), v.clone())
    };
    let q = (q * scale)?;
    let (n, g, r, d) = q.dims4()?;
    let lk = k.dim(2)?;
    let (q3, k3, v3) = (
        q.reshape((n * g, r, d))?,
        k.reshape((n * g, lk, d))?,
        v.reshape((n * g, lk, d))?,
    );
    let kt = k3.t()?;
    let out = if q.device().is_cpu() && !differentiable() {
        let block = (score_bytes / (4 * n * g * lk).max(1)).max(MIN_BLOCK_ROWS);
        let mut parts = Vec::with_capacity(r.div_ceil(block));
        for r0 in (0..r).step_by(block) {
            let len = block.min(r - r0);
            let qb = if len == r {
                q3.clone()
            } else {
                q3.narrow(1, r0, len)?.contiguous()?
            };
            let scores = match batched_matmul(&qb, &kt, DType::F32)? {
                Some(s) => s,
                None => qb.matmul(&kt)?.to_dtype(DType::F32)?,
            };
            let probs = scores.apply_op1_no_bwd(&MaskedSoftmax {
                causal,
                row0: r0,
                to_bf16: v3.dtype() == DType::BF16,
            })?;
            // f32 or bf16 already; f16 values take one more cast.
            parts.push(matmul(&probs.to_dtype(v3.dtype())?, &v3)?);
        }
        Tensor::cat(&parts, 1)?
    } else {
        let scores = matmul(&q3, &kt)?;
        let scores_dtype = scores.dtype();
        let scores = match causal {
            Some(c) => scores
                .to_dtype(DType::F32)?
                .reshape((n * g, r / c.len, c.len, lk))?
                .broadcast_add(&c.mask(lk, q.device())?)?
                .reshape((n * g, r, lk))?,
            None => scores,
        };
        let probs = softmax_last(&scores)?.to_dtype(scores_dtype)?;
        matmul(&probs, &v3)?
    };
    out.reshape((n, g, r, d))?.to_dtype(dtype)
}

/// Row softmax of contiguous f32 scores [B, rows, Lk] holding query rows `row0..` of a block,
/// keys beyond each row's causal prefix left out (as adding -inf would), written as f32 or bf16.
struct MaskedSoftmax {
    causal: Option<Causal>,
    row0: usize,
    to_bf16: bool,
}

/// Rows per parallel task.
const ROWS_PER_TASK: usize = 32;

impl CustomOp1 for MaskedSoftmax {
    fn name(&self) -> &'static str {
        "masked-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "attention scores")?;
        let (_, rows, lk) = l.shape().dims3()?;
        let visible = |i: usize| {
            self.causal
                .map_or(lk, |c| c.visible(self.row0 + i % rows).min(lk))
        };
        let tasks = x.par_chunks(lk * ROWS_PER_TASK).enumerate();
        let storage = if self.to_bf16 {
            let mut out = vec![bf16::ZERO; x.len()];
            out.par_chunks_mut(lk * ROWS_PER_TASK)
                .zip(tasks)
                .for_each(|(o, (t, x))| {
                    let mut probs = vec![0f32; lk];
                    for (i, (o, x)) in o.chunks_mut(lk).zip(x.chunks(lk)).enumerate() {
                        softmax_prefix(&mut probs, x, visible(t * ROWS_PER_TASK + i));
                        to_bf16(o, &probs);
                    }
                });
            CpuStorage::BF16(out)
        } else {
            let mut out = vec![0f32; x.len()];
            out.par_chunks_mut(lk * ROWS_PER_TASK)
                .zip(tasks)
                .for_each(|(o, (t, x))| {
                    for (i, (o, x)) in o.chunks_mut(lk).zip(x.chunks(lk)).enumerate() {
                        softmax_prefix(o, x, visible(t * ROWS_PER_TASK + i));
                    }
                });
            CpuStorage::F32(out)
        };
        Ok((storage, l.shape().clone()))
    }
}

kernel! {
    /// `o` = softmax of `x[..n]`, zeros after: the values (bits included) that adding a 0 / -inf
    /// mask and taking the full row's softmax give.
    fn softmax_prefix(o: &mut [f32], x: &[f32], n: usize) {
        let m = max(&x[..n]);
        for (o, &v) in o[..n].iter_mut().zip(&x[..n]) {
            *o = exp(v - m);
        }
        o[n..].fill(0.0);
        let inv = 1.0 / sum_map(o, |v| v);
        for o in o.iter_mut() {
            *o *= inv;
        }
    }
}

kernel! {
    fn to_bf16(o: &mut [bf16], x: &[f32]) {
        for (o, &v) in o.iter_mut().zip(x) {
            *o = f32_to_bf16(v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::simd::{max_abs_diff, seeded};

    /// The composed reference: full scores, the mask as a tensor, candle's softmax.
    fn composed(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64, causal: Option<Causal>) -> Tensor {
        let (n, g, r, d) = q.dims4().unwrap();
        let lk = k.dim(2).unwrap();
        let q3 = (q * scale).unwrap().reshape((n * g, r, d)).unwrap();
        let k3 = k.reshape((n * g, lk, d)).unwrap();
        let mut s = q3.matmul(&k3.t().unwrap()).unwrap();
        if let Some(c) = causal {
            s = s
                .reshape((n * g, r / c.len, c.len, lk))
                .unwrap()
                .broadcast_add(&c.mask(lk, &Device::Cpu).unwrap())
                .unwrap()
                .reshape((n * g, r, lk))
                .unwrap();
        }
        let p = candle_nn::ops::softmax_last_dim(&s).unwrap();
        p.matmul(&v.reshape((n * g, lk, d)).unwrap())
            .unwrap()
            .reshape((n, g, r, d))
            .unwrap()
    }

    fn f32_of(shape: &[usize], seed: u64) -> Tensor {
        seeded(shape, 2.0, seed).to_dtype(DType::F32).unwrap()
    }

    /// Blocks of query rows (4 query heads stacked per group, a small budget so that rows go
    /// 64 at a time) with the mask inside the softmax give the composed ops' attention.
    #[test]
    fn blocked_attention_matches_the_composed_ops() {
        let (start, len, rep, d) = (40, 300, 4, 16);
        let lk = start + len;
        let q = f32_of(&[2, 3, rep * len, d], 1);
        let (k, v) = (f32_of(&[2, 3, lk, d], 2), f32_of(&[2, 3, lk, d], 3));
        let budget = 4 * 2 * 3 * lk * MIN_BLOCK_ROWS;
        for causal in [Some(Causal { start, len }), None] {
            let whole = attend(&q, &k, &v, 0.25, causal, false, usize::MAX).unwrap();
            let blocked = attend(&q, &k, &v, 0.25, causal, false, budget).unwrap();
            let want = composed(&q, &k, &v, 0.25, causal);
            assert!(
                max_abs_diff(&whole, &want) < 1e-5,
                "{}",
                max_abs_diff(&whole, &want)
            );
            assert!(max_abs_diff(&blocked, &want) < 1e-5);
        }
    }

    /// bf16 inputs: the products in bf16 (or f32 with `f32_scores`) and the softmax in f32, as the
    /// composed ops on the f32 copies, within bf16's rounding.
    #[test]
    fn bf16_attention_matches_f32_within_rounding() {
        let (start, len, d) = (5, 150, 32);
        let lk = start + len;
        let q = seeded(&[1, 2, 2 * len, d], 1.0, 8);
        let (k, v) = (
            seeded(&[1, 2, lk, d], 1.0, 9),
            seeded(&[1, 2, lk, d], 1.0, 10),
        );
        let f = |t: &Tensor| t.to_dtype(DType::F32).unwrap();
        let causal = Some(Causal { start, len });
        let want = composed(&f(&q), &f(&k), &f(&v), 0.2, causal);
        for f32_scores in [false, true] {
            let ours = attend(&q, &k, &v, 0.2, causal, f32_scores, 4 * 2 * lk * 64).unwrap();
            assert_eq!(ours.dtype(), DType::BF16);
            assert!(
                max_abs_diff(&f(&ours), &want) < 0.03,
                "{}",
                max_abs_diff(&f(&ours), &want)
            );
        }
    }

    /// The prefix softmax equals the full row's softmax after adding the -inf mask, bit for bit.
    #[test]
    fn prefix_softmax_is_the_masked_softmax_bit_for_bit() {
        let x: Vec<f32> = f32_of(&[300], 7).to_vec1().unwrap();
        for n in [1, 15, 16, 17, 100, 300] {
            let mut masked = x.clone();
            masked[n..].fill(f32::NEG_INFINITY);
            let want: Vec<f32> = softmax_last(&Tensor::new(masked, &Device::Cpu).unwrap())
                .unwrap()
                .to_vec1()
                .unwrap();
            let mut ours = vec![0f32; x.len()];
            softmax_prefix(&mut ours, &x, n);
            assert_eq!(
                ours.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                want.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "prefix {n}"
            );
        }
    }
}
