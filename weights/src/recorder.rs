//! A var-builder backend that records every tensor a module tree asks for and hands back
//! zero-strided placeholders, so the 7B tree can be described without allocating its weights.

use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;

use crate::TensorSpec;

/// Records `(name, shape)` of each request; clones share one record.
#[derive(Debug, Clone, Default)]
pub struct ShapeRecorder {
    specs: Arc<Mutex<Vec<TensorSpec>>>,
}

impl ShapeRecorder {
    pub fn new() -> Self {
        Self::default()
    }

    /// The requests so far, in request order.
    pub fn specs(&self) -> Vec<TensorSpec> {
        self.specs.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// A var builder over this recorder (placeholders are broadcast scalars: no weight memory).
    pub fn var_builder(&self, dtype: DType, device: &Device) -> candle_nn::VarBuilder<'static> {
        candle_nn::VarBuilder::from_backend(Box::new(self.clone()), dtype, device.clone())
    }
}

impl SimpleBackend for ShapeRecorder {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        if let Ok(mut specs) = self.specs.lock() {
            specs.push(TensorSpec {
                name: name.to_string(),
                shape: s.dims().to_vec(),
            });
        }
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        candle_core::bail!("shape recorder cannot provide {name} without a shape")
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        true
    }
}
