//! Opening a Molmo model directory: config, checkpoint validation against the module tree, build.

use std::path::Path;

use candle_core::{DType, Device};
use graspmolmo_weights::{Checkpoint, ShapeRecorder, TensorSpec};

use crate::{Config, Molmo, Result};

/// Every tensor the module tree for `cfg` asks for, in request order, without allocating weights.
pub fn expected_tensors(cfg: &Config) -> Result<Vec<TensorSpec>> {
    let recorder = ShapeRecorder::new();
    Molmo::new(cfg, recorder.var_builder(DType::F32, &Device::Cpu))?;
    Ok(recorder.specs())
}

impl Molmo {
    /// Loads `dir/config.json` and the checkpoint beside it, validates every tensor name and
    /// shape before building, and converts the weights to `dtype` on `device`.
    pub fn from_dir(dir: impl AsRef<Path>, dtype: DType, device: &Device) -> Result<Self> {
        let dir = dir.as_ref();
        let cfg = Config::from_file(dir.join("config.json"))?;
        let ckpt = Checkpoint::open(dir)?;
        Self::from_checkpoint(&cfg, ckpt, dtype, device)
    }

    /// Validates `ckpt` against `cfg` (one error listing every problem), then builds the model.
    pub fn from_checkpoint(
        cfg: &Config,
        ckpt: Checkpoint,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        ckpt.validate(&expected_tensors(cfg)?)?;
        Molmo::new(cfg, ckpt.into_var_builder(dtype, device))
    }
}
