//! Seeded synthetic weights for benchmarks and tests: uniform values with a fixed scale, norm
//! weights near one, so that a random model of any size can be built without a file.

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use graspmolmo_core::hash::fnv1a;

/// Deterministic weights: each tensor's values depend only on the seed and its name.
#[derive(Debug, Clone)]
pub struct SyntheticBackend {
    seed: u64,
    scale: f32,
}

impl SyntheticBackend {
    /// `scale` is the half-width of the uniform distribution of matrix entries.
    pub fn new(seed: u64, scale: f32) -> Self {
        Self { seed, scale }
    }

    /// The `n` values of tensor `name`.
    pub fn values(&self, name: &str, n: usize) -> Vec<f32> {
        let mut state = (self.seed ^ fnv1a(name)) | 1;
        let is_norm = name.ends_with("norm.weight")
            || name.ends_with("ln_f.weight")
            || name.ends_with("pre_ln.weight");
        let (center, half) = if is_norm {
            (1.0f32, 0.1f32)
        } else {
            (0.0, self.scale)
        };
        (0..n)
            .map(|_| {
                // xorshift64*: fast and good enough for weights
                state ^= state >> 12;
                state ^= state << 25;
                state ^= state >> 27;
                let r = state.wrapping_mul(0x2545_f491_4f6c_dd1d);
                let u = (r >> 40) as f32 / (1u64 << 24) as f32; // [0, 1)
                center + half * (2.0 * u - 1.0)
            })
            .collect()
    }

    pub fn var_builder(&self, dtype: DType, device: &Device) -> candle_nn::VarBuilder<'static> {
        candle_nn::VarBuilder::from_backend(Box::new(self.clone()), dtype, device.clone())
    }
}

impl SimpleBackend for SyntheticBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let values = self.values(name, s.elem_count());
        Tensor::from_vec(values, s, dev)?.to_dtype(dtype)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        candle_core::bail!("synthetic backend cannot provide {name} without a shape")
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        true
    }
}
