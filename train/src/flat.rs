//! The trained parameters as one flat f32 vector in optimizer order: the unit of the
//! data-parallel collectives (gradients reduced in one buffer) and of ZeRO-1's partition (rank r
//! owns `[r * shard, (r + 1) * shard)`, the vector padded to a multiple of the world size).
//! Gradient norms are computed here in one canonical way, independent of the world size: sums
//! of squares in f64 over fixed chunks of [`NORM_CHUNK`] elements, added in chunk order, so one
//! process, plain data parallelism and ZeRO-1 clip with the same coefficients to the last bit.

use std::collections::BTreeMap;
use std::ops::Range;

use candle_core::{backprop::GradStore, DType, Tensor};
use serde::{Deserialize, Serialize};

use crate::groups::{ClipReport, Component, GroupConfig, Param};
use crate::{Result, TrainError};

/// Elements per chunk of the canonical gradient norm (shards are multiples of it).
pub const NORM_CHUNK: usize = 1 << 16;

/// One parameter's place in the flat vector.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Segment {
    pub name: String,
    pub offset: usize,
    pub len: usize,
    pub component: Component,
}

/// The flat vector of a world size.
#[derive(Debug, Clone, PartialEq)]
pub struct FlatLayout {
    pub segments: Vec<Segment>,
    /// Elements of all parameters.
    pub total: usize,
    /// `total` rounded up to `world * shard`, `shard` a multiple of [`NORM_CHUNK`].
    pub padded: usize,
    pub world: usize,
}

fn component_index(c: Component) -> usize {
    match c {
        Component::Vit => 0,
        Component::Connector => 1,
        Component::Llm => 2,
    }
}

impl FlatLayout {
    pub fn new(params: &[Param], world: usize) -> Self {
        let mut offset = 0;
        let segments: Vec<Segment> = params
            .iter()
            .map(|p| {
                let len = p.var.as_tensor().elem_count();
                let s = Segment {
                    name: p.name.clone(),
                    offset,
                    len,
                    component: p.component,
                };
                offset += len;
                s
            })
            .collect();
        let world = world.max(1);
        let unit = world * NORM_CHUNK;
        let padded = offset.div_ceil(unit).max(1) * unit;
        Self {
            segments,
            total: offset,
            padded,
            world,
        }
    }

    /// Elements each rank owns.
    pub fn shard_len(&self) -> usize {
        self.padded / self.world
    }

    /// The flat range rank `rank` owns.
    pub fn shard(&self, rank: usize) -> Range<usize> {
        let n = self.shard_len();
        rank * n..(rank + 1) * n
    }

    pub fn n_chunks(&self) -> usize {
        self.padded / NORM_CHUNK
    }

    /// The parts of segments inside `range`: (segment index, flat start, flat end).
    pub fn pieces(&self, range: Range<usize>) -> impl Iterator<Item = (usize, usize, usize)> + '_ {
        self.segments.iter().enumerate().filter_map(move |(i, s)| {
            let (a, b) = (s.offset.max(range.start), (s.offset + s.len).min(range.end));
            (a < b).then_some((i, a, b))
        })
    }

    /// The gradients of `params` as one padded flat vector (zeros where a parameter has none),
    /// and one flag per segment (1.0 where it has one).
    pub fn gather_grads(
        &self,
        params: &[Param],
        grads: Option<&GradStore>,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let mut flat = vec![0f32; self.padded];
        let mut present = vec![0f32; self.segments.len()];
        if let Some(grads) = grads {
            for (i, (p, s)) in params.iter().zip(&self.segments).enumerate() {
                if let Some(g) = grads.get(p.var.as_tensor()) {
                    let v: Vec<f32> = g.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
                    flat[s.offset..s.offset + s.len].copy_from_slice(&v);
                    present[i] = 1.0;
                }
            }
        }
        Ok((flat, present))
    }

    /// The current weights in `range` (zeros in the padding).
    pub fn gather_weights(&self, params: &[Param], range: Range<usize>) -> Result<Vec<f32>> {
        let tensors: Vec<&Tensor> = params.iter().map(|p| p.var.as_tensor()).collect();
        self.gather_tensors(&tensors, range)
    }

    /// `tensors` (one per segment, in order) in `range` as f32 (zeros in the padding).
    pub fn gather_tensors(&self, tensors: &[&Tensor], range: Range<usize>) -> Result<Vec<f32>> {
        let mut out = vec![0f32; range.len()];
        for (i, a, b) in self.pieces(range.clone()) {
            let s = &self.segments[i];
            let w = tensors[i].flatten_all()?;
            let v: Vec<f32> = w
                .narrow(0, a - s.offset, b - a)?
                .to_dtype(DType::F32)?
                .to_vec1()?;
            out[a - range.start..b - range.start].copy_from_slice(&v);
        }
        Ok(out)
    }

    /// Sets every parameter from a full flat vector (`[0, total)` used).
    pub fn scatter_weights(&self, params: &[Param], flat: &[f32]) -> Result<()> {
        for (p, s) in params.iter().zip(&self.segments) {
            let w = p.var.as_tensor();
            let t = Tensor::from_slice(&flat[s.offset..s.offset + s.len], w.shape(), w.device())?
                .to_dtype(w.dtype())?;
            p.var.set(&t)?;
        }
        Ok(())
    }

    /// Per (chunk, component) sums of squares of `data`, which holds flat `[base, base +
    /// data.len())`: a vector of `n_chunks * 3` f64, zero outside `data`'s chunks.
    pub fn square_sums(&self, data: &[f32], base: usize) -> Vec<f64> {
        let mut sums = vec![0f64; self.n_chunks() * 3];
        for (i, a, b) in self.pieces(base..base + data.len()) {
            let c = component_index(self.segments[i].component);
            for (k, &g) in data[a - base..b - base].iter().enumerate() {
                let chunk = (a + k) / NORM_CHUNK;
                sums[chunk * 3 + c] += g as f64 * g as f64;
            }
        }
        sums
    }

    /// Scales the gradients in `data` (flat `[base, ..)`) by their component's clip coefficient,
    /// `g * c + 0` as candle's affine rounds, where the coefficient is below 1.
    pub fn scale(&self, data: &mut [f32], base: usize, coefs: &BTreeMap<Component, f32>) {
        for (i, a, b) in self.pieces(base..base + data.len()) {
            let c = coefs
                .get(&self.segments[i].component)
                .copied()
                .unwrap_or(1.0);
            if c < 1.0 {
                for g in &mut data[a - base..b - base] {
                    *g = *g * c + 0.0;
                }
            }
        }
    }
}

/// The clip coefficient of each component from reduced chunk sums (olmo clips each component
/// on its own): `min(max_norm / (norm + 1e-6), 1)`.
pub fn clip_coefficients(
    sums: &[f64],
    groups: &BTreeMap<Component, GroupConfig>,
) -> Result<(BTreeMap<Component, f32>, ClipReport)> {
    let mut report = ClipReport::default();
    let mut coefs = BTreeMap::new();
    for c in Component::ALL {
        let k = component_index(c);
        let total: f64 = sums.chunks_exact(3).map(|s| s[k]).sum();
        let norm = total.sqrt() as f32;
        if !norm.is_finite() {
            return Err(TrainError::NonFinite(format!(
                "gradient norm of the {} group is {norm}",
                c.name()
            )));
        }
        let max = groups[&c].max_grad_norm as f32;
        let coef = (max / (norm + 1e-6)).min(1.0);
        report.pre_clip_norm.insert(c, norm);
        report.clip_coef.insert(c, coef);
        coefs.insert(c, coef);
    }
    Ok((coefs, report))
}
