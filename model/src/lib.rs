//! Neural networks of GraspMolmo in candle: Molmo (CLIP vision tower, 2x2 attention pooling,
//! SwiGLU projector, Qwen2-shaped decoder with a KV cache) and its generation loop, and the
//! Contact-GraspNet grasp proposer (PointNet++ with its point-set operations). The decoder can
//! hold weight-only quantized matrices (GGUF block formats, [`quantized`]).
//! No file formats or CLI here: weights come through a candle `VarBuilder` (see `graspmolmo-weights`).

mod alloc;
mod attention;
mod autograd;
pub mod contact_graspnet;
mod dense;
pub mod error;
pub mod generation;
pub mod loading;
pub mod molmo;
#[cfg(graspmolmo_onednn)]
pub mod onednn;
mod ops;
pub mod point_ops;
pub mod quantized;
mod simd;

pub use alloc::{
    collect_freed_memory, keep_freed_memory, peak_rss_bytes, purge_freed_memory_after, tensor_bytes,
};
pub use autograd::AutogradScope;
pub use contact_graspnet::{CgnConfig, CgnOutput, ContactGraspNet, FpsSampling};
pub use dense::{bf16_kernels, onednn_built, Bf16Kernels};
pub use error::{ModelError, Result};
pub use generation::{
    DraftStats, Generation, GenerationConfig, NgramDraft, Prefix, Sampling, StopReason,
};
pub use molmo::{Config, EncodedImage, ImageInputs, KvCache, Molmo, VisionConfig, MID_CONFIG};
pub use quantized::{DecoderWeights, Quantization, WeightFormat};

/// Picks the compute device: CUDA or Metal device 0 when that feature is built and a device is
/// present, the CPU otherwise.
pub fn default_device() -> candle_core::Device {
    device_at(0)
}

/// CUDA or Metal device `ordinal` (a data-parallel rank's local rank) when that feature is built
/// and the device is present, the CPU otherwise.
pub fn device_at(ordinal: usize) -> candle_core::Device {
    #[cfg(feature = "cuda")]
    if let Ok(d) = candle_core::Device::new_cuda(ordinal) {
        return d;
    }
    #[cfg(feature = "metal")]
    if let Ok(d) = candle_core::Device::new_metal(ordinal) {
        return d;
    }
    let _ = ordinal;
    candle_core::Device::Cpu
}
