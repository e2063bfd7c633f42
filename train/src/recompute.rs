//! Activation checkpointing: the forward pass keeps only each block's input (detached), and the
//! backward pass recomputes one block at a time in the graph, backpropagates the surrogate
//! `sum(block(x) * dy)` through it and hands `dx` to the block before. Switchable per component
//! (`[run] activation_checkpointing = ["vit", "decoder"]`): the ViT's blocks, the decoder's
//! blocks. The gradients equal those of the whole graph (the same ops on the same values; only
//! the order in which a few residual contributions are summed can differ).

use std::collections::BTreeSet;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use graspmolmo_model::{ImageInputs, Molmo};
use serde::{Deserialize, Serialize};

use crate::{Result, TrainError};

/// A component whose blocks are recomputed in backward.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Checkpointed {
    Vit,
    Decoder,
}

/// Which components recompute their blocks.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Recompute {
    pub vit: bool,
    pub decoder: bool,
}

impl Recompute {
    pub fn of(components: &BTreeSet<Checkpointed>) -> Self {
        Self {
            vit: components.contains(&Checkpointed::Vit),
            decoder: components.contains(&Checkpointed::Decoder),
        }
    }

    pub fn all() -> Self {
        Self {
            vit: true,
            decoder: true,
        }
    }
}

/// Backpropagates `sum(out * grad_out)` into `acc` (the parameters' gradients add up).
pub fn backward_into(out: &Tensor, grad_out: &Tensor, acc: &mut GradStore) -> Result<()> {
    let g = (out * grad_out)?.sum_all()?.backward()?;
    acc.extend(g)?;
    Ok(())
}

/// Recomputes `f` on a leaf copy of `input`, backpropagates `grad_out` through it into `acc`,
/// and returns the gradient of `input` (zeros if `f` ignores it).
fn through(
    input: &Tensor,
    grad_out: &Tensor,
    acc: &mut GradStore,
    f: impl FnOnce(&Tensor) -> Result<Tensor>,
) -> Result<Tensor> {
    let leaf = Var::from_tensor(&input.detach())?;
    let out = f(leaf.as_tensor())?;
    let mut g = (&out * grad_out)?.sum_all()?.backward()?;
    let dx = match g.remove(leaf.as_tensor()) {
        Some(dx) => dx,
        None => input.zeros_like()?,
    };
    acc.extend(g)?;
    Ok(dx)
}

/// The ViT run block by block, its graph dropped: the inputs of the blocks, the stem in the
/// graph (patch embedding, class and positional embeddings, `pre_ln`), and the features as a
/// leaf that the rest of the model's graph starts from.
pub struct VitRun {
    stem: Tensor,
    inputs: Vec<Tensor>,
    /// [`graspmolmo_model::VisionBackbone::vit_features`], a leaf.
    pub features: Var,
}

impl VitRun {
    pub fn forward(model: &Molmo, inputs: &ImageInputs) -> Result<Self> {
        let vision = model.vision();
        let images = model.vision_input(inputs)?;
        let (b, t) = (images.dim(0)?, images.dim(1)?);
        let stem = vision.vit_stem(&images)?;
        let selected = vision.vit_selected().to_vec();
        let last = selected.iter().copied().max().unwrap_or(0);
        let mut x = stem.detach();
        let mut block_inputs = Vec::with_capacity(last + 1);
        let mut outputs: Vec<(usize, Tensor)> = Vec::new();
        for i in 0..=last {
            block_inputs.push(x.clone());
            x = vision.vit_block(i, &x)?.detach();
            if selected.contains(&i) {
                outputs.push((i, x.clone()));
            }
        }
        let parts = selected
            .iter()
            .map(|s| {
                outputs
                    .iter()
                    .find(|(i, _)| i == s)
                    .map(|(_, t)| t.clone())
                    .ok_or_else(|| TrainError::Config(format!("ViT block {s} never ran")))
            })
            .collect::<Result<Vec<_>>>()?;
        let features = Var::from_tensor(&vision.vit_concat(&parts, b, t)?)?;
        Ok(Self {
            stem,
            inputs: block_inputs,
            features,
        })
    }

    /// Backward through the blocks from the features' gradient (taken out of `acc`).
    pub fn backward(self, model: &Molmo, acc: &mut GradStore) -> Result<()> {
        let Some(g) = acc.remove(self.features.as_tensor()) else {
            return Ok(()); // nothing downstream depends on the image
        };
        let vision = model.vision();
        let selected = vision.vit_selected();
        let (n, np, width) = self.stem.dims3()?;
        // The features are the selected outputs side by side: channel block k is output k's.
        let per_output = |k: usize| -> Result<Tensor> {
            Ok(g.narrow(3, k * width, width)?.reshape((n, np, width))?)
        };
        let mut dy: Option<Tensor> = None;
        for i in (0..self.inputs.len()).rev() {
            for (k, _) in selected.iter().enumerate().filter(|(_, &s)| s == i) {
                let part = per_output(k)?;
                dy = Some(match dy {
                    Some(d) => (d + part)?,
                    None => part,
                });
            }
            let Some(d) = dy.take() else { continue };
            dy = Some(through(&self.inputs[i], &d, acc, |x| {
                Ok(vision.vit_block(i, x)?)
            })?);
        }
        if let Some(d) = dy {
            backward_into(&self.stem, &d, acc)?;
        }
        Ok(())
    }
}

/// The decoder run block by block, its graph dropped: the inputs of the blocks and the last
/// block's output as a leaf (`ln_f` and the head start from it).
pub struct DecoderRun {
    inputs: Vec<Tensor>,
    pub last: Var,
}

impl DecoderRun {
    pub fn forward(model: &Molmo, x0: &Tensor) -> Result<Self> {
        let mut x = x0.detach();
        let mut inputs = Vec::with_capacity(model.num_blocks());
        for i in 0..model.num_blocks() {
            inputs.push(x.clone());
            x = model.decoder_block(i, &x)?.detach();
        }
        Ok(Self {
            inputs,
            last: Var::from_tensor(&x)?,
        })
    }

    /// Backward through the blocks from the last output's gradient (taken out of `acc`) into
    /// `x0`'s graph (embeddings and image features).
    pub fn backward(self, model: &Molmo, x0: &Tensor, acc: &mut GradStore) -> Result<()> {
        let Some(mut dy) = acc.remove(self.last.as_tensor()) else {
            return Ok(());
        };
        for i in (0..self.inputs.len()).rev() {
            dy = through(
                &self.inputs[i],
                &dy,
                acc,
                |x| Ok(model.decoder_block(i, x)?),
            )?;
        }
        backward_into(x0, &dy, acc)
    }
}
