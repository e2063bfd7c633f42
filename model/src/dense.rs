//! Dense products: linear layers (`x W^T + b`, candle's `Linear`) and batched matmuls, which on
//! a CPU with AVX512-BF16/AMX go through oneDNN when the build has it (feature `onednn`, or
//! libdnnl-dev found by `build.rs`); and linears whose matrix is stored in bf16 under f32
//! activations (`WeightFormat::BF16_F32`, docs/models.md, "`--dtype auto`"), computed in f32.

use candle_core::{DType, Device, Module, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, Linear, VarBuilder};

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
    #[cfg(graspmolmo_onednn)]
    if crate::onednn::enabled() {
        return Bf16Kernels::OneDnn;
    }
    Bf16Kernels::Candle
}

/// Whether this CPU computes bf16 products natively (AVX512-BF16; AMX CPUs have it): where
/// oneDNN's bf16 kernels run, and `--dtype auto` takes bf16.
pub(crate) fn native_bf16_cpu() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx512bf16");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Whether this build has oneDNN compiled in (feature `onednn`, or libdnnl-dev found at build
/// time: `model/build.rs`); whether it is used also depends on the CPU ([`bf16_kernels`]).
pub fn onednn_built() -> bool {
    cfg!(graspmolmo_onednn)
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
        let w = self.0.weight();
        if w.dtype() == DType::BF16 && x.dtype() == DType::F32 {
            return bf16_weight_linear(x, w, self.0.bias());
        }
        #[cfg(graspmolmo_onednn)]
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
    #[cfg(graspmolmo_onednn)]
    return crate::onednn::batched_matmul(a, b, out);
    #[cfg(not(graspmolmo_onednn))]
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

/// An f32 var builder over `vb` (of any dtype) whose linear layers' matrices (the 2-D
/// `*.weight` tensors) load in bf16: one matrix at a time, so the model never holds its f32
/// matrices.
pub(crate) fn bf16_linears(vb: VarBuilder<'static>) -> VarBuilder<'static> {
    let device = vb.device().clone();
    VarBuilder::from_backend(Box::new(Bf16Linears(vb)), DType::F32, device)
}

struct Bf16Linears(VarBuilder<'static>);

impl SimpleBackend for Bf16Linears {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let dtype = match s.rank() == 2 && name.ends_with(".weight") {
            true => DType::BF16,
            false => dtype,
        };
        self.0.get_with_hints_dtype(s, name, h, dtype)
    }

    fn get_unchecked(
        &self,
        name: &str,
        dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.0.get_unchecked_dtype(name, dtype)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.0.contains_tensor(name)
    }
}

/// `x W^T (+ b)` of f32 `x` `[..., k]` and a bf16 `W` `[n, k]`, in f32 (the matrix's values
/// are exact in f32, so this is the f32 product of the stored matrix).
pub(crate) fn bf16_weight_linear(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
) -> candle_core::Result<Tensor> {
    let (n, k) = w.dims2()?;
    let mut out_dims = x.dims().to_vec();
    let Some(last) = out_dims.last_mut() else {
        candle_core::bail!("a linear's input must have at least one dimension");
    };
    *last = n;
    let x2 = x.reshape(((), k))?.contiguous()?;
    let m = x2.dim(0)?;
    // Our kernels on the CPU (the slab product for many rows on x86-64 only); elsewhere the
    // matrix converted whole for candle's product.
    let ours = m < crate::ops::BF16_DOT_ROWS || cfg!(target_arch = "x86_64");
    let y = if x.device().is_cpu() && ours {
        x2.apply_op2_no_bwd(&w.contiguous()?, &crate::ops::Bf16Product)?
    } else {
        x2.matmul(&w.to_dtype(DType::F32)?.t()?)?
    };
    let y = match b {
        Some(b) => y.broadcast_add(b)?,
        None => y,
    };
    y.reshape(out_dims)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::simd::{max_abs_diff, seeded};

    /// Every path of the bf16-matrix product (one row, a few, many, a 3-D input, no rows) gives
    /// the f32 product of the stored matrix, to f32 rounding (several slabs: `ops.rs`).
    #[test]
    fn bf16_matrix_products_are_the_f32_products_of_the_stored_matrix() {
        for (dims, n) in [
            (vec![1, 37], 70),
            (vec![5, 37], 70),
            (vec![2, 8, 37], 70),
            (vec![16, 37], 70),
            (vec![40, 70], 3_000),
        ] {
            let k = *dims.last().unwrap();
            let x = seeded(&dims, 1.0, 1).to_dtype(DType::F32).unwrap();
            let w = seeded(&[n, k], 1.0, 2);
            let b = seeded(&[n], 1.0, 3).to_dtype(DType::F32).unwrap();
            let ours = bf16_weight_linear(&x, &w, Some(&b)).unwrap();
            let want = x
                .broadcast_matmul(&w.to_dtype(DType::F32).unwrap().t().unwrap())
                .unwrap()
                .broadcast_add(&b)
                .unwrap();
            assert_eq!(ours.dims(), want.dims(), "{dims:?} x {n}");
            let scale = want
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            let worst = max_abs_diff(&ours, &want);
            assert!(
                worst <= 1e-5 * scale,
                "{dims:?} x {n}: off by {worst} of {scale}"
            );
        }
        let none = Tensor::zeros((0, 37), DType::F32, &Device::Cpu).unwrap();
        let w = seeded(&[70, 37], 1.0, 2);
        assert_eq!(bf16_weight_linear(&none, &w, None).unwrap().dims(), [0, 70]);
    }

    /// A linear built under [`bf16_linears`] holds its matrix in bf16 and its bias in f32.
    #[test]
    fn bf16_linears_load_matrices_in_bf16_and_the_rest_as_asked() {
        let tensors = std::collections::HashMap::from([
            (
                "l.weight".to_string(),
                seeded(&[4, 3], 1.0, 1).to_dtype(DType::F32).unwrap(),
            ),
            (
                "l.bias".to_string(),
                seeded(&[4], 1.0, 2).to_dtype(DType::F32).unwrap(),
            ),
        ]);
        let vb = bf16_linears(VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu));
        let d = dense(3, 4, vb.pp("l")).unwrap();
        assert_eq!(d.weight().dtype(), DType::BF16);
        assert_eq!(d.0.bias().map(|b| b.dtype()), Some(DType::F32));
        let x = seeded(&[2, 3], 1.0, 3).to_dtype(DType::F32).unwrap();
        assert_eq!(d.forward(&x).unwrap().dtype(), DType::F32);
    }
}
