//! Weight-only quantization of the decoder: the four projections of every block and the LM head
//! as candle `QMatMul`s over GGUF block formats (Q8_0, Q4_K, Q4_0), quantized while loading or
//! read back from a GGUF file. The vision tower, embeddings and norms stay dense: the tower is
//! compute-bound, and decode, which reads every decoder weight per token, is where bytes count.

use std::collections::HashMap;
use std::sync::Arc;

use candle_core::quantized::{GgmlDType, QMatMul, QTensor};
use candle_core::{DType, Module, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

use crate::dense::{bf16_kernels, Bf16Kernels, Dense};

/// A weight-only quantization of the decoder's matrices.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Quantization {
    /// 8-bit blocks of 32 values with one f16 scale (GGUF Q8_0), 8.5 bits per weight.
    Q8,
    /// 4-bit super-blocks of 256 values (GGUF Q4_K, 4.5 bits per weight) where a row allows,
    /// else 4-bit blocks of 32 (Q4_0); the LM head stays at Q8_0, as in llama.cpp's Q4_K_M.
    Q4,
}

impl Quantization {
    pub fn name(self) -> &'static str {
        match self {
            Quantization::Q8 => "q8",
            Quantization::Q4 => "q4",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "q8" => Some(Self::Q8),
            "q4" => Some(Self::Q4),
            _ => None,
        }
    }

    /// The block format of a matrix whose rows hold `k` values (`head`: the LM head); `None`
    /// where `k` is not a multiple of 32, and the matrix stays dense.
    pub fn block_type(self, k: usize, head: bool) -> Option<GgmlDType> {
        let fits = |t: GgmlDType| k.is_multiple_of(t.block_size());
        let choice = match self {
            Quantization::Q8 => GgmlDType::Q8_0,
            Quantization::Q4 if head => GgmlDType::Q8_0,
            Quantization::Q4 if fits(GgmlDType::Q4K) => GgmlDType::Q4K,
            Quantization::Q4 => GgmlDType::Q4_0,
        };
        fits(choice).then_some(choice)
    }
}

impl std::fmt::Display for Quantization {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How a model's weights are held: the float dtype of every dense tensor, optionally a
/// weight-only quantization of the decoder, or (`bf16_weights`, with `dtype` f32 and no
/// quantization) every linear layer's matrix stored in bf16 and computed in f32 (`bf16-f32`:
/// half of f32's memory, without bf16 arithmetic, for CPUs with no native bf16).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WeightFormat {
    pub dtype: DType,
    pub quantization: Option<Quantization>,
    pub bf16_weights: bool,
}

impl From<DType> for WeightFormat {
    fn from(dtype: DType) -> Self {
        Self {
            dtype,
            quantization: None,
            bf16_weights: false,
        }
    }
}

impl WeightFormat {
    /// The format [`WeightFormat::name`] calls `s`; `None` for another name.
    pub fn parse(s: &str) -> Option<Self> {
        let dtype = match s {
            "f32" => DType::F32,
            "bf16" => DType::BF16,
            "f16" => DType::F16,
            "bf16-f32" => return Some(Self::BF16_F32),
            _ => {
                return Quantization::parse(s).map(|q| Self {
                    dtype: DType::F32,
                    quantization: Some(q),
                    bf16_weights: false,
                })
            }
        };
        Some(dtype.into())
    }

    /// The float format that runs fastest on this CPU in this build, with why: bf16 where its
    /// products take oneDNN's native kernels (an AVX512-BF16 or AMX CPU, a build with oneDNN,
    /// `GRASPMOLMO_ONEDNN` not `0`); elsewhere `bf16-f32`, the matrices stored in bf16 and
    /// computed in f32 (candle's bf16 arithmetic converts to f32 and runs slower than f32, but
    /// bf16 matrices read half the bytes: the same time to the first token as f32, decode 2.3x
    /// faster; docs/models.md, "`--dtype auto`").
    pub fn auto() -> (Self, &'static str) {
        match crate::dense::bf16_kernels() {
            crate::dense::Bf16Kernels::OneDnn => (
                DType::BF16.into(),
                "bf16: this CPU computes bf16 natively (AVX512-BF16/AMX) and oneDNN is built in",
            ),
            crate::dense::Bf16Kernels::Candle => (Self::BF16_F32, auto_elsewhere_reason()),
        }
    }

    /// Linear layers' matrices in bf16, computed in f32; the rest in f32.
    pub const BF16_F32: Self = Self {
        dtype: DType::F32,
        quantization: None,
        bf16_weights: true,
    };

    /// `f32`, `bf16`, `f16`, `bf16-f32` (bf16 matrices, f32 compute), or `q8`/`q4` (quantized
    /// decoder, the rest in f32).
    pub fn name(&self) -> String {
        match self.quantization {
            Some(q) => q.name().to_string(),
            None if self.bf16_weights => "bf16-f32".to_string(),
            None => format!("{:?}", self.dtype).to_lowercase(),
        }
    }
}

/// Why [`WeightFormat::auto`] chose `bf16-f32` here.
fn auto_elsewhere_reason() -> &'static str {
    match (
        crate::dense::native_bf16_cpu(),
        crate::dense::onednn_built(),
    ) {
        (false, _) => {
            "bf16-f32: this CPU has no native bf16 products (no AVX512-BF16/AMX): bf16 matrices, \
             f32 arithmetic"
        }
        (true, false) => {
            "bf16-f32: this build has no oneDNN for the CPU's native bf16 (install libdnnl-dev \
             and rebuild)"
        }
        (true, true) => "bf16-f32: oneDNN is turned off (GRASPMOLMO_ONEDNN=0)",
    }
}

/// Where the decoder's matrices come from when a model is built.
#[derive(Debug, Clone, Default)]
pub enum DecoderWeights {
    /// Dense, from the var builder, in its dtype.
    #[default]
    Dense,
    /// From the var builder, quantized as they load (one dense matrix in memory at a time).
    Quantize(Quantization),
    /// Already quantized as `quantization` (a GGUF file), by full tensor name; a matrix
    /// missing here is dense and comes from the var builder.
    Stored {
        tensors: Arc<HashMap<String, Arc<QTensor>>>,
        quantization: Option<Quantization>,
    },
}

impl DecoderWeights {
    /// The quantization a model built from these weights holds.
    pub fn quantization(&self) -> Option<Quantization> {
        match self {
            DecoderWeights::Dense => None,
            DecoderWeights::Quantize(q) => Some(*q),
            DecoderWeights::Stored { quantization, .. } => *quantization,
        }
    }
}

/// From this many input rows on, a quantized projection on the CPU dequantizes its matrix for
/// the product (one matrix at a time) instead of taking a block dot product per row.
pub const DEQUANTIZE_ROWS: usize = 32;

/// `x W^T (+ b)` with a dense or a block-quantized `W` (kept with its full tensor name).
#[derive(Debug, Clone)]
pub(crate) enum Proj {
    Dense {
        name: String,
        /// True for the LM head (its block format differs, [`Quantization::block_type`]).
        head: bool,
        dense: Dense,
    },
    Quantized {
        name: String,
        w: Arc<QTensor>,
        mm: QMatMul,
        bias: Option<Tensor>,
    },
}

impl Proj {
    /// The projection `in_dim -> out_dim` under `vb` (`weight`, and `bias` when `bias`).
    pub(crate) fn new(
        in_dim: usize,
        out_dim: usize,
        bias: bool,
        vb: VarBuilder,
        source: &DecoderWeights,
        head: bool,
    ) -> candle_core::Result<Self> {
        let b = || -> candle_core::Result<Option<Tensor>> {
            bias.then(|| vb.get(out_dim, "bias")).transpose()
        };
        let name = format!("{}.weight", vb.prefix());
        let quantized = match source {
            DecoderWeights::Dense => None,
            DecoderWeights::Quantize(q) => match q.block_type(in_dim, head) {
                Some(t) => {
                    let w = vb.get((out_dim, in_dim), "weight")?.to_dtype(DType::F32)?;
                    Some(Arc::new(QTensor::quantize(&w, t)?))
                }
                None => None,
            },
            DecoderWeights::Stored { tensors, .. } => tensors.get(&name).cloned(),
        };
        Ok(match quantized {
            Some(w) => Proj::Quantized {
                name,
                mm: QMatMul::from_arc(w.clone())?,
                w,
                bias: b()?,
            },
            None => Proj::Dense {
                name,
                head,
                dense: Dense::new(vb.get((out_dim, in_dim), "weight")?, b()?),
            },
        })
    }

    /// Bytes one product reads: the weight in its stored form (blocks or dense) and the bias.
    pub(crate) fn weight_bytes(&self) -> usize {
        match self {
            Proj::Dense { dense, .. } => dense.bytes(),
            Proj::Quantized { w, bias, .. } => {
                w.storage_size_in_bytes() + bias.as_ref().map_or(0, crate::tensor_bytes)
            }
        }
    }

    /// The quantized matrix and its full tensor name, if this projection is quantized.
    pub(crate) fn qtensor(&self) -> Option<(&str, &Arc<QTensor>)> {
        match self {
            Proj::Quantized { name, w, .. } => Some((name, w)),
            Proj::Dense { .. } => None,
        }
    }

    /// The block format `q` gives this dense projection's matrix, with its full tensor name
    /// (`None` when quantized already, or when `q` leaves it dense): the rule `new` applies.
    pub(crate) fn planned(&self, q: Quantization) -> Option<(&str, GgmlDType)> {
        match self {
            Proj::Dense { name, head, dense } => {
                let k = dense.weight().dims().last().copied()?;
                q.block_type(k, *head).map(|t| (name.as_str(), t))
            }
            Proj::Quantized { .. } => None,
        }
    }
}

impl Module for Proj {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Proj::Dense { dense, .. } => dense.forward(x),
            Proj::Quantized { w, mm, bias, .. } => {
                let rows = x.elem_count() / x.dim(candle_core::D::Minus1)?.max(1);
                if rows >= DEQUANTIZE_ROWS && x.device().is_cpu() {
                    // Many rows (a prefill): one dense matrix for this product and a GEMM beat
                    // a block dot product per row, as llama.cpp does for batches. Where oneDNN's
                    // AMX kernels run, in bf16 (decode's block products round the activations
                    // to 8 bits; bf16 keeps 8 significant bits of weights and activations).
                    if x.dtype() == DType::F32 && bf16_kernels() == Bf16Kernels::OneDnn {
                        let w = match q8_0_to_bf16(w)? {
                            Some(w) => w,
                            None => w.dequantize(x.device())?.to_dtype(DType::BF16)?,
                        };
                        let b = bias.as_ref().map(|b| b.to_dtype(DType::BF16)).transpose()?;
                        let y = Dense::new(w, b).forward(&x.to_dtype(DType::BF16)?)?;
                        return y.to_dtype(DType::F32);
                    }
                    let w = w.dequantize(x.device())?.to_dtype(x.dtype())?;
                    return Dense::new(w, bias.clone()).forward(x);
                }
                let y = match q4k_rows(w, x)? {
                    Some(y) => y,
                    None => mm.forward(&x.contiguous()?)?,
                };
                match bias {
                    Some(b) => y.broadcast_add(b),
                    None => Ok(y),
                }
            }
        }
    }
}

/// Outputs per parallel task in [`q4k_rows`]: enough block dot products to outweigh a task's
/// cost, few enough to spread a 3584-row matrix over many threads.
const Q4K_OUTPUTS_PER_TASK: usize = 32;

/// `x @ w^T` for a Q4_K CPU matrix `w` [n, k] on its own blocks, for the rows of a decode step,
/// a speculative verification or a next task's suffix (fewer than [`DEQUANTIZE_ROWS`]; more
/// take the dequantized GEMM): each row of `x`
/// quantized to Q8_K once, then one block dot product per (row, output), outputs in parallel,
/// with candle's `vec_dot` kernel (AVX2 where the CPU has it, as in llama.cpp). candle's own
/// quantized matmul packs a second, tiled copy of every Q4_K matrix on x86 the first time it
/// runs (`repack_x86`), which doubles a q4 model's weight memory; this reads the stored blocks
/// only, so a q4 model holds one copy. Its cost grows with each row (the 4-bit unpacking is
/// redone per row, where candle's tiles unpack once per tile of rows): on the 2-core EPYC the
/// 7B's 20-row suffix takes 4.4 s here against candle's 1.8 s once its copy is packed (15 s
/// the first time), and a decode row 0.44 s against 4.1 s (docs/models.md). `None` where it
/// does not apply (another block format, device or dtype).
fn q4k_rows(w: &QTensor, x: &Tensor) -> candle_core::Result<Option<Tensor>> {
    use candle_core::quantized::k_quants::{BlockQ4K, BlockQ8K, GgmlType, QK_K};
    if w.dtype() != GgmlDType::Q4K || !w.device().is_cpu() || x.dtype() != DType::F32 {
        return Ok(None);
    }
    let (n, k) = w.shape().dims2()?;
    // No rows (an empty step) is candle's to answer: a zero-length chunk below would panic.
    if k == 0
        || !k.is_multiple_of(QK_K)
        || x.dim(candle_core::D::Minus1)? != k
        || x.elem_count() == 0
    {
        return Ok(None);
    }
    let per_row = k / QK_K;
    let data = w.data()?;
    let bytes: &[u8] = &data;
    if bytes.len() != n * per_row * std::mem::size_of::<BlockQ4K>()
        || !(bytes.as_ptr() as usize).is_multiple_of(std::mem::align_of::<BlockQ4K>())
    {
        return Ok(None);
    }
    // SAFETY: a CPU Q4_K storage is a `Vec<BlockQ4K>` (a `repr(C)` struct of an f16 pair and
    // byte arrays, valid for any bits); length and alignment are checked above.
    let blocks: &[BlockQ4K] =
        unsafe { std::slice::from_raw_parts(bytes.as_ptr().cast(), n * per_row) };
    let xs = x.flatten_all()?.to_vec1::<f32>()?;
    let m = xs.len() / k;
    let mut xq = vec![BlockQ8K::zeros(); m * per_row];
    for (row, q) in xs.chunks_exact(k).zip(xq.chunks_exact_mut(per_row)) {
        BlockQ8K::from_float(row, q);
    }
    let out = crate::ops::by_outputs(n, m, Q4K_OUTPUTS_PER_TASK, |first, chunk| {
        for (j, outs) in chunk.chunks_exact_mut(m).enumerate() {
            let o = first + j;
            let wr = &blocks[o * per_row..(o + 1) * per_row];
            for (r, y) in outs.iter_mut().enumerate() {
                *y = BlockQ4K::vec_dot(k, wr, &xq[r * per_row..(r + 1) * per_row]);
            }
        }
    });
    let mut dims = x.dims().to_vec();
    if let Some(last) = dims.last_mut() {
        *last = n;
    }
    Tensor::from_vec(out, dims, x.device()).map(Some)
}

/// The bf16 matrix of a Q8_0 CPU tensor [n, k], rows in parallel: `scale * q` rounded once, the
/// values candle's (single-threaded, f32) dequantize gives, cast to bf16. `None` for other
/// block types or devices.
fn q8_0_to_bf16(w: &QTensor) -> candle_core::Result<Option<Tensor>> {
    if w.dtype() != GgmlDType::Q8_0 || !w.device().is_cpu() {
        return Ok(None);
    }
    let (n, k) = w.shape().dims2()?;
    let data = w.data()?;
    // A block: an f16 scale, then `block` signed 8-bit values (candle's `BlockQ8_0`).
    let (block, block_bytes) = (GgmlDType::Q8_0.block_size(), GgmlDType::Q8_0.type_size());
    let row_bytes = k / block * block_bytes;
    if !k.is_multiple_of(block) || data.len() != n * row_bytes {
        return Ok(None);
    }
    let mut out = vec![half::bf16::ZERO; n * k];
    out.par_chunks_mut(k)
        .zip(data.par_chunks(row_bytes))
        .for_each(|(o, row)| q8_0_row_to_bf16(o, row, block, block_bytes));
    Tensor::from_vec(out, (n, k), &candle_core::Device::Cpu).map(Some)
}

crate::simd::kernel! {
    fn q8_0_row_to_bf16(o: &mut [half::bf16], row: &[u8], block: usize, block_bytes: usize) {
        for (o, b) in o.chunks_mut(block).zip(row.chunks(block_bytes)) {
            let d = half::f16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f32();
            for (o, &q) in o.iter_mut().zip(&b[2..]) {
                *o = crate::simd::f32_to_bf16(d * f32::from(q as i8));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The largest |value| of a tensor.
    fn max_abs(t: &Tensor) -> f32 {
        t.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    /// The parallel Q8_0 -> bf16 dequantization gives candle's dequantized values in bf16.
    #[test]
    fn q8_0_to_bf16_is_candles_dequantize() {
        let t = crate::simd::seeded(&[48, 96], 3.0, 21)
            .to_dtype(DType::F32)
            .unwrap();
        let q = QTensor::quantize(&t, GgmlDType::Q8_0).unwrap();
        let ours = q8_0_to_bf16(&q).unwrap().expect("Q8_0 on the CPU");
        let want = q
            .dequantize(&Device::Cpu)
            .unwrap()
            .to_dtype(DType::BF16)
            .unwrap();
        assert_eq!(crate::simd::max_abs_diff(&ours, &want), 0.0);
        let q4 = QTensor::quantize(&t, GgmlDType::Q4_0).unwrap();
        assert!(q8_0_to_bf16(&q4).unwrap().is_none());
    }

    /// Decode's Q4_K product on the stored blocks gives candle's quantized matmul's values
    /// (the same Q8_K activations and block kernel; only the summation order of candle's
    /// repacked tiles differs), for one row and for a verification's few, and refuses other
    /// block formats.
    #[test]
    fn q4k_rows_on_the_stored_blocks_match_candles_quantized_matmul() {
        let w = crate::simd::seeded(&[160, 512], 0.05, 5)
            .to_dtype(DType::F32)
            .unwrap();
        let q = Arc::new(QTensor::quantize(&w, GgmlDType::Q4K).unwrap());
        let mm = QMatMul::from_arc(q.clone()).unwrap();
        for rows in [1usize, 3, DEQUANTIZE_ROWS - 1] {
            let x = crate::simd::seeded(&[1, rows, 512], 1.0, 7 + rows as u64)
                .to_dtype(DType::F32)
                .unwrap();
            let ours = q4k_rows(&q, &x).unwrap().expect("Q4_K on the CPU");
            assert_eq!(ours.dims(), &[1, rows, 160]);
            let want = mm.forward(&x).unwrap();
            let scale = max_abs(&want);
            let err = crate::simd::max_abs_diff(&ours, &want);
            assert!(err <= 1e-5 * scale, "{rows} rows: {err} of {scale}");
        }
        let empty = Tensor::zeros((1, 0, 512), DType::F32, &Device::Cpu).unwrap();
        assert!(q4k_rows(&q, &empty).unwrap().is_none());
        let q8 = QTensor::quantize(&w, GgmlDType::Q8_0).unwrap();
        let x = crate::simd::seeded(&[1, 1, 512], 1.0, 3)
            .to_dtype(DType::F32)
            .unwrap();
        assert!(q4k_rows(&q8, &x).unwrap().is_none());
    }

    #[test]
    fn block_formats_follow_the_row_length() {
        use Quantization::{Q4, Q8};
        for (q, k, head, want) in [
            (Q8, 64, false, Some(GgmlDType::Q8_0)),
            (Q4, 512, false, Some(GgmlDType::Q4K)),
            (Q4, 96, false, Some(GgmlDType::Q4_0)),
            (Q4, 512, true, Some(GgmlDType::Q8_0)),
            (Q8, 24, false, None),
        ] {
            assert_eq!(q.block_type(k, head), want, "{q} rows of {k}, head {head}");
        }
    }

    /// A quantized projection against the dense one on random weights: the relative error of
    /// the output is what the block format's precision allows.
    #[test]
    fn quantized_projections_stay_close_to_dense() {
        let dev = Device::Cpu;
        let (k, n) = (512, 96);
        // Seeded pseudo-random values in [-1, 1) (xorshift), so the test sees the same numbers
        // every run.
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut values = |len: usize, scale: f32| -> Vec<f32> {
            (0..len)
                .map(|_| {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    scale * ((state >> 40) as f32 / (1u64 << 23) as f32 - 1.0)
                })
                .collect()
        };
        let w = Tensor::from_vec(values(n * k, 0.02), (n, k), &dev).unwrap();
        let b = Tensor::from_vec(values(n, 0.02), n, &dev).unwrap();
        let x = Tensor::from_vec(values(5 * k, 1.0), (1, 5, k), &dev).unwrap();
        let mut ts = HashMap::new();
        ts.insert("p.weight".to_string(), w);
        ts.insert("p.bias".to_string(), b);
        let vb = VarBuilder::from_tensors(ts, DType::F32, &dev);
        let dense = Proj::new(k, n, true, vb.pp("p"), &DecoderWeights::Dense, false).unwrap();
        let want = dense.forward(&x).unwrap();
        let scale = max_abs(&want);
        // Q8_0 also rounds the activations to 8-bit blocks in the product.
        for (q, tol) in [(Quantization::Q8, 0.02f32), (Quantization::Q4, 0.1)] {
            let p = Proj::new(k, n, true, vb.pp("p"), &DecoderWeights::Quantize(q), false).unwrap();
            assert!(p.qtensor().is_some(), "{q} was not quantized");
            let got = p.forward(&x).unwrap();
            let err = max_abs(&(&got - &want).unwrap());
            assert!(err / scale < tol, "{q}: max error {err} of {scale}");
            assert!(
                err > 0.0,
                "{q}: identical to dense, so nothing was quantized"
            );
            // A prefill-sized input takes the dequantized path: the same weights, activations
            // unrounded, so at least as close to dense, and its first rows agree with the
            // block product's.
            let rows = DEQUANTIZE_ROWS + 3;
            let xs = Tensor::from_vec(values(rows * k, 1.0), (1, rows, k), &dev).unwrap();
            let want_many = dense.forward(&xs).unwrap();
            let got_many = p.forward(&xs).unwrap();
            let err_many = max_abs(&(&got_many - &want_many).unwrap());
            let scale_many = max_abs(&want_many);
            assert!(
                err_many / scale_many < tol,
                "{q}, {rows} rows: max error {err_many} of {scale_many}"
            );
            let head = xs.narrow(1, 0, 5).unwrap();
            let by_rows = p.forward(&head).unwrap();
            let err_paths = max_abs(&(&by_rows - &got_many.narrow(1, 0, 5).unwrap()).unwrap());
            assert!(
                err_paths / scale_many < tol,
                "{q}: block and dequantized products differ by {err_paths}"
            );
        }
    }

    /// Every format's name parses back to it; `auto` computes bf16 only where this CPU's bf16
    /// products take oneDNN's native kernels, and says why.
    #[test]
    fn format_names_round_trip_and_auto_takes_bf16_only_where_it_is_native() {
        for name in ["f32", "bf16", "f16", "bf16-f32", "q8", "q4"] {
            let f = WeightFormat::parse(name).expect(name);
            assert_eq!(f.name(), name);
        }
        assert_eq!(WeightFormat::parse("bf17"), None);
        let (f, why) = WeightFormat::auto();
        let native = crate::dense::bf16_kernels() == crate::dense::Bf16Kernels::OneDnn;
        let want = match native {
            true => WeightFormat::from(DType::BF16),
            false => WeightFormat::BF16_F32,
        };
        assert_eq!(f, want, "{why}");
        assert!(why.starts_with(&format!("{}:", f.name())), "{why}");
    }
}
