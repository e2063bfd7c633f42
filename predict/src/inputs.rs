//! Processor outputs as candle tensors for the model, and as a safetensors file with the
//! reference fixture's names, dtypes and shapes (`input_ids` i64 [L], `images` f32 [T, 576, 588],
//! `image_input_idx` i32 [T, 144], `image_masks` f32 [T, 576]).

use std::path::Path;

use candle_core::{Device, Tensor};
use graspmolmo_core::MolmoInputs;
use graspmolmo_model::ImageInputs;

use crate::Result;

/// The four arrays as unbatched tensors, in the processor's dtypes.
pub fn to_tensors(inputs: &MolmoInputs, device: &Device) -> Result<Vec<(&'static str, Tensor)>> {
    let (t, p, d, c) = (
        inputs.n_crops,
        inputs.patches_per_crop,
        inputs.patch_dim,
        inputs.pooled_per_crop,
    );
    let ids: Vec<i64> = inputs.input_ids.iter().map(|&v| v as i64).collect();
    let n = ids.len();
    Ok(vec![
        ("input_ids", Tensor::from_vec(ids, n, device)?),
        (
            "images",
            Tensor::from_slice(&inputs.images, (t, p, d), device)?,
        ),
        (
            "image_input_idx",
            Tensor::from_slice(&inputs.image_input_idx, (t, c), device)?,
        ),
        (
            "image_masks",
            Tensor::from_slice(&inputs.image_masks, (t, p), device)?,
        ),
    ])
}

/// Batch-1 image inputs for [`graspmolmo_model::Molmo::encode_image`].
pub fn image_inputs(inputs: &MolmoInputs, device: &Device) -> Result<ImageInputs> {
    let (t, p, d) = (inputs.n_crops, inputs.patches_per_crop, inputs.patch_dim);
    let images = Tensor::from_slice(&inputs.images, (t, p, d), device)?;
    let masks = Tensor::from_slice(&inputs.image_masks, (t, p), device)?;
    let idx: Vec<i64> = inputs.image_input_idx.iter().map(|&v| v as i64).collect();
    Ok(ImageInputs::single(images, Some(masks), &idx)?)
}

/// Writes the four arrays to `path` atomically.
pub fn write_safetensors(inputs: &MolmoInputs, path: &Path) -> Result<()> {
    let tensors = to_tensors(inputs, &Device::Cpu)?;
    let bytes =
        safetensors::serialize(tensors.iter().map(|(n, t)| (*n, t)), None).map_err(|e| {
            crate::InferError::Argument {
                what: "inputs",
                why: format!("cannot serialize: {e}"),
            }
        })?;
    graspmolmo_weights::fsutil::write_atomic(path, &bytes)?;
    Ok(())
}
