//! Dense products: linear layers (`x W^T + b`, candle's `Linear`) and batched matmuls, which on
//! a CPU with AVX512-BF16/AMX go through oneDNN when the crate is built with the `onednn` feature.

use candle_core::{DType, Module, Tensor};
use candle_nn::{Linear, VarBuilder};

/// The kernels that bf16 matrix products take in this build on this CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Bf16Kernels {
    /// candle's (the `gemm` crate's) products.
    Candle,
    /// oneDNN's AMX / AVX512-BF16 products (feature `onednn`, a CPU with AVX512-BF16).
    OneDnn,
}

/// Which kernels bf16 products use here (for logs, benchmarks and tests).
pub fn bf16_kernels() -> Bf16Kernels {
    #[cfg(feature = "onednn")]
    if crate::onednn::enabled() {
        return Bf16Kernels::OneDnn;
    }
    Bf16Kernels::Candle
}

/// A linear layer whose forward picks the fastest kernel for its dtype and device.
#[derive(Debug, Clone)]
pub(crate) struct Dense(Linear);

/// `in_dim -> out_dim` with a bias, from `weight` and `bias` under `vb`.
pub(crate) fn dense(in_dim: usize, out_dim: usize, vb: VarBuilder) -> candle_core::Result<Dense> {
    let w = vb.get((out_dim, in_dim), "weight")?;
    let b = vb.get(out_dim, "bias")?;
    Ok(Dense::new(w, Some(b)))
}

/// `in_dim -> out_dim` without a bias.
pub(crate) fn dense_no_bias(
    in_dim: usize,
    out_dim: usize,
    vb: VarBuilder,
) -> candle_core::Result<Dense> {
    Ok(Dense::new(vb.get((out_dim, in_dim), "weight")?, None))
}

impl Dense {
    pub(crate) fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Dense(Linear::new(weight, bias))
    }

    /// The `[out, in]` weight.
    pub(crate) fn weight(&self) -> &Tensor {
        self.0.weight()
    }

    /// Bytes of the weight and bias.
    pub(crate) fn bytes(&self) -> usize {
        crate::tensor_bytes(self.0.weight()) + self.0.bias().map_or(0, crate::tensor_bytes)
    }
}

impl Module for Dense {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        #[cfg(feature = "onednn")]
        if let Some(y) = crate::onednn::linear(x, self.0.weight(), self.0.bias())? {
            return Ok(y);
        }
        self.0.forward(x)
    }
}

/// `a b` of `[B, M, K]` and `[B, K, N]` tensors (bf16 with the product in `out`, or f32) through
/// oneDNN where the crate has it and the CPU suits; `None` means: use candle's matmul.
pub(crate) fn batched_matmul(
    a: &Tensor,
    b: &Tensor,
    out: DType,
) -> candle_core::Result<Option<Tensor>> {
    #[cfg(feature = "onednn")]
    return crate::onednn::batched_matmul(a, b, out);
    #[cfg(not(feature = "onednn"))]
    {
        let _ = (a, b, out);
        Ok(None)
    }
}

/// `a b` of two rank-3 `[B, M, K]`, `[B, K, N]` tensors of one dtype, the product in that dtype:
/// oneDNN's where [`batched_matmul`] applies, else candle's.
pub(crate) fn matmul(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    match batched_matmul(a, b, a.dtype())? {
        Some(c) => Ok(c),
        None => a.matmul(b),
    }
}
