//! One data-parallel optimizer step over a [`Collective`]: every rank trains on its share of
//! the global batch (positions `i` with `i % world == rank`), the loss divisor is the global
//! number of loss tokens, losses and metrics are summed over ranks, and the gradients are
//! reduced in one flat buffer ([`FlatLayout`]). Then either every rank runs the same AdamW step
//! (plain data parallelism), or, with ZeRO-1, each rank keeps the Adam moments of its 1/N of the
//! flat vector: gradients are reduce-scattered, the rank steps its shard (the same per-element
//! arithmetic as the unsharded optimizer, so the weights are bit-equal), and the updated shards
//! are all-gathered. Clipping uses global per-component norms in both.

use candle_core::Tensor;

use super::Collective;
use crate::batch::TrainExample;
use crate::flat::{clip_coefficients, FlatLayout};
use crate::optim::{AdamCoefficients, Optimizer};
use crate::trainer::{local_gradients, LossSums, StepReport, TrainModel};
use crate::{Result, TrainError};

/// ZeRO-1 state of this rank: the Adam moments over its shard of the flat vector, and, when the
/// ranks hold half-precision weights, the f32 master weights of the shard.
#[derive(Debug, Clone, PartialEq)]
pub struct ZeroShard {
    pub exp_avg: Vec<f32>,
    pub exp_avg_sq: Vec<f32>,
    pub master: Option<Vec<f32>>,
}

/// The data-parallel step: the collectives, the flat layout, and the ZeRO-1 shard if sharded.
pub struct DataParallel {
    pub comm: Box<dyn Collective>,
    pub layout: FlatLayout,
    pub zero: Option<ZeroShard>,
}

impl DataParallel {
    pub fn new(comm: Box<dyn Collective>, zero1: bool, optimizer: &Optimizer) -> Self {
        let layout = FlatLayout::new(&optimizer.params, comm.world_size());
        let zero = zero1.then(|| ZeroShard {
            exp_avg: vec![0.0; layout.shard_len()],
            exp_avg_sq: vec![0.0; layout.shard_len()],
            master: None,
        });
        Self { comm, layout, zero }
    }

    /// Keeps this rank's shard of `masters` (f32, one per parameter in optimizer order) as the
    /// ZeRO-1 master weights: the layout of half-precision weights on every rank.
    pub fn keep_masters(&mut self, masters: &[Tensor]) -> Result<()> {
        let range = self.layout.shard(self.rank());
        let tensors: Vec<&Tensor> = masters.iter().collect();
        let shard = self.layout.gather_tensors(&tensors, range)?;
        match &mut self.zero {
            Some(z) => z.master = Some(shard),
            None => {
                return Err(TrainError::Config(
                    "master weight shards need run.zero1 = true".into(),
                ))
            }
        }
        Ok(())
    }

    /// Parameter `i`'s master weights in f32, assembled from the shards (a collective: every
    /// rank calls it for the same `i`); the current weights where there are no shards.
    pub fn gather_master(&self, optimizer: &Optimizer, i: usize) -> Result<Tensor> {
        let seg = &self.layout.segments[i];
        let w = optimizer.params[i].var.as_tensor();
        let Some(Some(_)) = self.zero.as_ref().map(|z| z.master.as_ref()) else {
            return Ok(w.to_dtype(candle_core::DType::F32)?);
        };
        let mut out = vec![0f32; seg.len];
        for q in 0..self.world() {
            let r = self.layout.shard(q);
            let (a, b) = (seg.offset.max(r.start), (seg.offset + seg.len).min(r.end));
            if a >= b {
                continue;
            }
            let mut bytes = Vec::new();
            if q == self.rank() {
                let m = self.zero.as_ref().and_then(|z| z.master.as_ref());
                let m = m.map(|m| &m[a - r.start..b - r.start]).unwrap_or_default();
                bytes = m.iter().flat_map(|v| v.to_le_bytes()).collect();
            }
            self.comm.broadcast_bytes(&mut bytes, q)?;
            if bytes.len() != 4 * (b - a) {
                return Err(TrainError::Distributed(format!(
                    "rank {q} sent {} bytes of {}'s master weights, not {}",
                    bytes.len(),
                    seg.name,
                    4 * (b - a)
                )));
            }
            for (k, c) in bytes.chunks_exact(4).enumerate() {
                out[a - seg.offset + k] = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
            }
        }
        Ok(Tensor::from_vec(out, w.shape(), &candle_core::Device::Cpu)?)
    }

    pub fn rank(&self) -> usize {
        self.comm.rank()
    }

    pub fn world(&self) -> usize {
        self.comm.world_size()
    }

    /// This rank's share of a global batch.
    pub fn share<T>(&self, batch: Vec<T>) -> Vec<T> {
        let (rank, world) = (self.rank(), self.world());
        batch
            .into_iter()
            .enumerate()
            .filter(|(i, _)| i % world == rank)
            .map(|(_, e)| e)
            .collect()
    }

    /// One optimizer step on this rank's examples `local` (of a global batch).
    pub fn step(
        &mut self,
        model: &TrainModel,
        optimizer: &mut Optimizer,
        local: &[TrainExample],
        n_sources: usize,
        z_loss_scale: f64,
    ) -> Result<StepReport> {
        let mut n = [local.iter().map(TrainExample::loss_weight).sum::<f64>()];
        self.comm.all_reduce_f64(&mut n)?;
        let n_total = n[0];
        if n_total <= 0.0 {
            return Err(TrainError::Example {
                source_name: "batch".into(),
                index: 0,
                reason: "no target tokens in the global batch".into(),
            });
        }
        let (grads, sums) = local_gradients(model, local, z_loss_scale, n_total)?;
        let mut v = sums.to_vec(n_sources);
        self.comm.all_reduce_f64(&mut v)?;
        let mut report = LossSums::from_vec(&v).report(n_total)?;
        let (mut flat, mut present) = self
            .layout
            .gather_grads(&optimizer.params, grads.as_ref())?;
        drop(grads);
        self.comm.all_reduce_f32(&mut present)?;
        report.lrs = optimizer
            .next_lrs()
            .into_iter()
            .map(|(c, lr)| (c.name().to_string(), lr))
            .collect();
        let layout = &self.layout;
        match &mut self.zero {
            None => {
                self.comm.all_reduce_f32(&mut flat)?;
                let (coefs, clip) =
                    clip_coefficients(&layout.square_sums(&flat, 0), &optimizer.groups)?;
                layout.scale(&mut flat, 0, &coefs);
                let g = optimizer.unflatten(layout, &flat, &present)?;
                drop(flat);
                optimizer.step(&g)?;
                report.clip = clip;
            }
            Some(zero) => {
                let range = layout.shard(self.comm.rank());
                let mut shard = vec![0f32; range.len()];
                self.comm.reduce_scatter_f32(&flat, &mut shard)?;
                drop(flat);
                let mut sq = layout.square_sums(&shard, range.start);
                self.comm.all_reduce_f64(&mut sq)?;
                let (coefs, clip) = clip_coefficients(&sq, &optimizer.groups)?;
                layout.scale(&mut shard, range.start, &coefs);
                // The f32 weights of the shard: the masters when the ranks hold half precision.
                let mut gathered;
                let w: &mut Vec<f32> = match zero.master.as_mut() {
                    Some(m) => m,
                    None => {
                        gathered = layout.gather_weights(&optimizer.params, range.clone())?;
                        &mut gathered
                    }
                };
                optimizer.step += 1;
                for (i, a, b) in layout.pieces(range.clone()) {
                    if present[i] <= 0.0 {
                        continue;
                    }
                    let c = layout.segments[i].component;
                    let k = AdamCoefficients::at(
                        &optimizer.groups[&c],
                        &optimizer.schedule,
                        optimizer.step,
                    );
                    let r = a - range.start..b - range.start;
                    k.step_slices(
                        &mut w[r.clone()],
                        &mut zero.exp_avg[r.clone()],
                        &mut zero.exp_avg_sq[r.clone()],
                        &shard[r],
                    );
                }
                let mut full = vec![0f32; layout.padded];
                self.comm.all_gather_f32(w, &mut full)?;
                layout.scatter_weights(&optimizer.params, &full)?;
                report.clip = clip;
            }
        }
        report.step = optimizer.step;
        Ok(report)
    }
}

/// Gradients, clipping and one AdamW step over `batch`, in one process.
pub fn train_step(
    model: &TrainModel,
    optimizer: &mut Optimizer,
    batch: &[TrainExample],
    z_loss_scale: f64,
) -> Result<StepReport> {
    let n_sources = batch.iter().map(|e| e.source + 1).max().unwrap_or(0);
    DataParallel::new(Box::new(crate::dist::SingleProcess), false, optimizer).step(
        model,
        optimizer,
        batch,
        n_sources,
        z_loss_scale,
    )
}
