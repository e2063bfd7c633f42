//! The trainable model and the loss: Molmo built over `Var`s for the trained tensors (frozen ones
//! stay plain tensors, so they get no gradient), the original loss (cross-entropy on the target
//! tokens plus `z_loss_scale * logsumexp^2`, both summed and divided by the batch's total number
//! of loss tokens), and one optimizer step over a batch (examples run one at a time, gradients
//! summed).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, IndexOp, Tensor, Var, D};
use graspmolmo_model::{AutogradScope, Config, Molmo};
use graspmolmo_weights::{Checkpoint, SyntheticBackend};
use serde::{Deserialize, Serialize};

pub use crate::config::{FreezeSpec, Precision};

use crate::batch::TrainExample;
use crate::config::PositionInit;
use crate::lora::LoraConfig;
pub use crate::lora::{merge_adapter, Lora};
use crate::optim::ClipReport;
use crate::recompute::{DecoderRun, Recompute, VitRun};
use crate::{Result, TrainError};

/// Molmo with its weights held by name, the trained ones as `Var`s.
pub struct TrainModel {
    pub model: Molmo,
    pub config: Config,
    /// The config.json text checkpoints are written with.
    pub config_json: String,
    /// Every weight (trained ones share storage with their `Var`).
    pub weights: BTreeMap<String, Tensor>,
    pub trained: Vec<(String, Var)>,
    /// dtype the forward and backward run in; the `Var`s (master weights) stay f32.
    compute_dtype: DType,
    /// Frozen weights cast to `compute_dtype` once (trained ones are cast every step).
    frozen_compute: HashMap<String, Tensor>,
    /// LoRA: the adapters (then the only trained tensors) and their scale.
    pub lora: Option<Lora>,
    /// Components whose blocks are recomputed in backward (activation checkpointing).
    pub recompute: Recompute,
}

/// Weight name of the output head, which `example_gradients` differentiates itself.
pub const HEAD_WEIGHT: &str = "model.transformer.ff_out.weight";

impl std::fmt::Debug for TrainModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "TrainModel({} weights, {} trained)",
            self.weights.len(),
            self.trained.len()
        )
    }
}

impl TrainModel {
    /// Builds from f32 tensors by HF name (all that the config's module tree needs).
    pub fn from_tensors(
        config: &Config,
        config_json: String,
        tensors: HashMap<String, Tensor>,
        freeze: &FreezeSpec,
        device: &Device,
    ) -> Result<Self> {
        let mut weights = BTreeMap::new();
        let mut trained = Vec::new();
        for (name, t) in tensors {
            let t = t.to_dtype(DType::F32)?.to_device(device)?;
            if freeze.is_frozen(&name) {
                weights.insert(name, t);
            } else {
                let v = Var::from_tensor(&t)?;
                weights.insert(name.clone(), v.as_tensor().clone());
                trained.push((name, v));
            }
        }
        trained.sort_by(|a, b| a.0.cmp(&b.0));
        let map: HashMap<String, Tensor> = weights
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        let vb = candle_nn::VarBuilder::from_tensors(map, DType::F32, device);
        let model = Molmo::new(config, vb)?;
        Ok(Self {
            model,
            config: config.clone(),
            config_json,
            weights,
            trained,
            compute_dtype: DType::F32,
            frozen_compute: HashMap::new(),
            lora: None,
            recompute: Recompute::default(),
        })
    }

    /// Freezes every weight and adds LoRA adapters to the target linears of the decoder blocks
    /// ([`Lora::new`]), which become the only trained tensors. `adapters` (PEFT names) restores
    /// saved ones instead.
    pub fn with_lora(
        mut self,
        cfg: &LoraConfig,
        adapters: Option<&HashMap<String, Tensor>>,
    ) -> Result<Self> {
        for (name, v) in std::mem::take(&mut self.trained) {
            self.weights.insert(name, v.as_tensor().detach());
        }
        let lora = Lora::new(cfg, &self.weights, adapters, self.model.device())?;
        self.trained = lora.trained();
        self.lora = Some(lora);
        let dtype = self.compute_dtype;
        self.set_compute_dtype(dtype)?;
        Ok(self)
    }

    /// Runs forward and backward in `dtype` (bf16 for mixed precision); master weights and the
    /// optimizer stay f32.
    pub fn set_compute_dtype(&mut self, dtype: DType) -> Result<()> {
        self.compute_dtype = dtype;
        self.frozen_compute.clear();
        if dtype != DType::F32 {
            let trained: std::collections::HashSet<&str> =
                self.trained.iter().map(|(n, _)| n.as_str()).collect();
            for (name, t) in &self.weights {
                if !trained.contains(name.as_str()) {
                    self.frozen_compute.insert(name.clone(), t.to_dtype(dtype)?);
                }
            }
        }
        Ok(())
    }

    pub fn compute_dtype(&self) -> DType {
        self.compute_dtype
    }

    /// ZeRO-1's layout with half-precision compute: the trained weights themselves become
    /// `dtype` `Var`s (every rank holds these, and gradients arrive in `dtype`); their f32 values
    /// before the cast, in `trained` order, are returned as the master weights, which only the
    /// optimizer shards keep from now on.
    pub fn hold_trained_in(&mut self, dtype: DType) -> Result<Vec<Tensor>> {
        if self.lora.is_some() {
            return Err(TrainError::Config(
                "LoRA keeps its adapters in f32; run.zero1 with bf16 weights does not apply".into(),
            ));
        }
        let mut masters = Vec::with_capacity(self.trained.len());
        for (name, var) in self.trained.iter_mut() {
            let master = var.as_tensor().clone();
            let held = Var::from_tensor(&master.to_dtype(dtype)?)?;
            self.weights.insert(name.clone(), held.as_tensor().clone());
            *var = held;
            masters.push(master);
        }
        // The step's and the evaluation's model over the held tensors (shared storage).
        let map: HashMap<String, Tensor> = self
            .weights
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        let vb = candle_nn::VarBuilder::from_tensors(map, dtype, self.model.device());
        self.model = Molmo::new(&self.config, vb)?;
        self.set_compute_dtype(dtype)?;
        Ok(masters)
    }

    /// Whether the trained `Var`s hold half-precision weights ([`Self::hold_trained_in`]).
    pub fn holds_half_weights(&self) -> bool {
        self.trained
            .first()
            .is_some_and(|(_, v)| v.as_tensor().dtype() != DType::F32)
    }

    /// For mixed precision, the model a step runs: built over `compute_dtype` casts of the master
    /// `Var`s, so that gradients flow back to them in f32. `None` in f32: the step runs `model`.
    pub fn compute_model(&self) -> Result<Option<Molmo>> {
        if let Some(lora) = &self.lora {
            // The base (frozen) with `W + scale B A` on the targets, in the graph of the adapters.
            let mut map: HashMap<String, Tensor> = if self.compute_dtype == DType::F32 {
                self.weights.clone().into_iter().collect()
            } else {
                self.frozen_compute.clone()
            };
            lora.merge_into(&mut map)?;
            let vb =
                candle_nn::VarBuilder::from_tensors(map, self.compute_dtype, self.model.device());
            return Ok(Some(Molmo::new(&self.config, vb)?));
        }
        if self.compute_dtype == DType::F32 {
            return Ok(None);
        }
        let mut map = self.frozen_compute.clone();
        for (name, v) in &self.trained {
            map.insert(name.clone(), v.as_tensor().to_dtype(self.compute_dtype)?);
        }
        let vb = candle_nn::VarBuilder::from_tensors(map, self.compute_dtype, self.model.device());
        Ok(Some(Molmo::new(&self.config, vb)?))
    }

    /// The master tensor of the output head when it is trained.
    pub fn trained_head(&self) -> Option<&Tensor> {
        self.trained
            .iter()
            .find(|(n, _)| n == HEAD_WEIGHT)
            .map(|(_, v)| v.as_tensor())
    }

    /// Loads a model directory (config.json + safetensors), validated, in f32.
    pub fn from_dir(dir: &Path, freeze: &FreezeSpec, device: &Device) -> Result<Self> {
        let path = dir.join("config.json");
        let config = Config::from_file(&path)?;
        let json =
            std::fs::read_to_string(&path).map_err(|source| TrainError::Io { path, source })?;
        let ckpt = Checkpoint::open(dir)?;
        let expected = graspmolmo_model::loading::expected_tensors(&config)?;
        ckpt.validate(&expected)?;
        let mut tensors = HashMap::new();
        for spec in &expected {
            tensors.insert(
                spec.name.clone(),
                ckpt.load(&spec.name, DType::F32, device)?,
            );
        }
        Self::from_tensors(&config, json, tensors, freeze, device)
    }

    /// A randomly initialised model of `config`: seeded uniform weights of standard deviation
    /// 0.02, norms near 1, and the ViT and connector at the scales of [`random_init_std`].
    pub fn random(
        config_path: &Path,
        seed: u64,
        freeze: &FreezeSpec,
        device: &Device,
    ) -> Result<Self> {
        Self::random_with(config_path, seed, PositionInit::Random, freeze, device)
    }

    /// [`Self::random`] with the ViT position embeddings set by `positions`.
    pub fn random_with(
        config_path: &Path,
        seed: u64,
        positions: PositionInit,
        freeze: &FreezeSpec,
        device: &Device,
    ) -> Result<Self> {
        let config = &Config::from_file(config_path)?;
        let json = std::fs::read_to_string(config_path).map_err(|source| TrainError::Io {
            path: config_path.to_path_buf(),
            source,
        })?;
        use candle_nn::var_builder::SimpleBackend;
        // Uniform on [-a, a] has standard deviation a / sqrt(3).
        const STD: f64 = 0.02;
        let backend = SyntheticBackend::new(seed, (STD * 3f64.sqrt()) as f32);
        let mut tensors = HashMap::new();
        for s in graspmolmo_model::loading::expected_tensors(config)? {
            let t = backend.get(
                s.shape.clone().into(),
                &s.name,
                candle_nn::Init::Const(0.0),
                DType::F32,
                device,
            )?;
            let t = match random_init_std(config, &s.name, &s.shape) {
                Some(std) => (t * (std / STD))?,
                None => t,
            };
            let t = match positions {
                PositionInit::Sincos if s.name.ends_with("image_vit.positional_embedding") => {
                    sincos_positions(&t, config.vision.image_emb_dim)?
                }
                _ => t,
            };
            tensors.insert(s.name, t);
        }
        Self::from_tensors(config, json, tensors, freeze, device)
    }

    /// Current values of every weight (trained ones read from their `Var`); with LoRA, the
    /// base weights (the adapters are separate: [`Lora::peft_tensors`]).
    pub fn current_weights(&self) -> BTreeMap<String, Tensor> {
        let mut out = self.weights.clone();
        if self.lora.is_none() {
            for (name, v) in &self.trained {
                out.insert(name.clone(), v.as_tensor().clone());
            }
        }
        out
    }
}

/// One example's loss sums (`ce_sum` = sum over loss tokens of w * CE, `z_sum` likewise, both
/// before the batch divisor) and its gradients (already scaled by the divisor).
#[derive(Debug)]
pub struct ExampleGradients {
    pub grads: candle_core::backprop::GradStore,
    pub ce_sum: f64,
    pub z_sum: f64,
    pub n_tokens: f64,
    pub correct: usize,
}

/// `[num_pos, width]` position embeddings whose patch rows (row 0 is the class token's, kept)
/// hold a 2-D code of the patch's grid row and column: a quarter of the width each for
/// `cos(pi k (u + 0.5) / g)` and `sin(...)` of the column, then of the row (`k = 1..`, `g` the
/// grid side), at amplitude 0.7 (the rms of a random patch embedding at init is ~0.5).
fn sincos_positions(random: &Tensor, width: usize) -> Result<Tensor> {
    let (num_pos, w) = random.dims2()?;
    let grid = ((num_pos - 1) as f64).sqrt().round() as usize;
    if grid * grid + 1 != num_pos || w != width || !width.is_multiple_of(4) {
        return Err(TrainError::Config(format!(
            "positions = \"sincos\" needs a square patch grid and a width divisible by 4, not {num_pos} positions of width {w}"
        )));
    }
    let mut v: Vec<f32> = random.flatten_all()?.to_vec1()?;
    let q = width / 4;
    let code =
        |u: usize, k: usize| std::f64::consts::PI * (k + 1) as f64 * (u as f64 + 0.5) / grid as f64;
    for r in 0..grid {
        for c in 0..grid {
            let row = &mut v[(1 + r * grid + c) * width..][..width];
            for k in 0..q {
                row[k] = (0.7 * code(c, k).cos()) as f32;
                row[q + k] = (0.7 * code(c, k).sin()) as f32;
                row[2 * q + k] = (0.7 * code(r, k).cos()) as f32;
                row[3 * q + k] = (0.7 * code(r, k).sin()) as f32;
            }
        }
    }
    Ok(Tensor::from_vec(v, (num_pos, width), random.device())?)
}

/// The standard deviation `TrainModel::random` gives a tensor instead of 0.02, if any.
///
/// - ViT positional and class embeddings: CLIP's `emb_dim^-0.5` (at 0.02 the position signal
///   is ~4% of the patch signal and a random model barely sees where a patch is).
/// - ViT block matrices: GPT-2/CLIP scaled init (`width^-0.5` for q/k/v, `(2 width)^-0.5` for
///   the MLP input, `width^-0.5 (2 layers)^-0.5` for the two residual outputs). At 0.02 a
///   32-wide block is near the identity, so random features are linear in the pixels, the
///   position embedding cancels between a shape's token and a background token, and the
///   decoder gets no first-order signal about where a shape is.
/// - Connector (pooling, projector) matrices: `fan_in^-0.5`; at 0.02 the pooling and the SwiGLU
///   projector multiply image features by ~1e-5 and the decoder's RMSNorm eps zeroes them.
fn random_init_std(config: &Config, name: &str, shape: &[usize]) -> Option<f64> {
    if name.ends_with("positional_embedding") || name.ends_with("class_embedding") {
        return Some((config.vision.image_emb_dim as f64).powf(-0.5));
    }
    if !(name.ends_with(".weight") && shape.len() == 2) {
        return None;
    }
    if name.contains(".image_pooling_2d.") || name.contains(".image_projector.") {
        return Some((shape[1] as f64).powf(-0.5));
    }
    if name.contains(".image_vit.transformer.resblocks.") {
        let width = config.vision.image_emb_dim as f64;
        let residual_out =
            width.powf(-0.5) * (2.0 * config.vision.image_num_layers as f64).powf(-0.5);
        return Some(
            if name.contains(".attention.wo.") || name.contains(".feed_forward.w2.") {
                residual_out
            } else if name.contains(".feed_forward.w1.") {
                (2.0 * width).powf(-0.5)
            } else {
                width.powf(-0.5)
            },
        );
    }
    None
}

/// Forward pass of one unpadded example, its loss sums and the gradients of
/// `scale * (ce_sum + z_sum)`; the head weight's gradient goes to `head_master` (the trained
/// head's `Var`, none when the head is frozen).
///
/// The output head is differentiated in closed form instead of through candle's graph: with
/// `p = softmax(logits)` a loss row's logit gradient is `scale * w * (p * (1 + 2 z lse) - onehot)`,
/// so the head weight gets `G^T h` and the hidden states `G W`, which is pushed through the rest
/// of the model with the surrogate `sum(h * dh)`. Same values as the autograd of the composed
/// loss, without the graph's zero-filled accumulators of [tokens, vocab] and [vocab, hidden].
/// With `recompute`, the ViT's and/or the decoder's blocks keep only their inputs and are
/// recomputed one at a time in backward ([`crate::recompute`]).
pub fn example_gradients(
    model: &Molmo,
    head_master: Option<&Tensor>,
    ex: &TrainExample,
    z_loss_scale: f64,
    scale: f64,
    recompute: Recompute,
) -> Result<ExampleGradients> {
    let _scope = AutogradScope::enter();
    let dev = model.device();
    let positions: Vec<u32> = (0..ex.loss_mask.len())
        .filter(|&t| ex.loss_mask[t] > 0.0)
        .map(|t| t as u32)
        .collect();
    if positions.is_empty() {
        return Err(TrainError::Example {
            source_name: format!("source {}", ex.source),
            index: 0,
            reason: "the example has no target tokens (empty target)".into(),
        });
    }
    let inputs = ex.image_inputs()?;
    let vit_run = match recompute.vit {
        true => Some(VitRun::forward(model, &inputs)?),
        false => None,
    };
    let image =
        model.encode_image_with(&inputs, vit_run.as_ref().map(|r| r.features.as_tensor()))?;
    let x = model.inject(&model.embed(std::slice::from_ref(&ex.input_ids))?, &image)?;
    let (hidden, decoder_run) = if recompute.decoder {
        let run = DecoderRun::forward(model, &x)?;
        (model.final_norm(run.last.as_tensor())?, Some(run))
    } else {
        (
            model
                .decode_hidden(x.clone(), &mut model.new_cache(), false)?
                .0,
            None,
        )
    };
    let n = positions.len();
    let idx = Tensor::from_vec(positions.clone(), n, dev)?;
    let h = hidden.i(0)?.index_select(&idx, 0)?; // [n, hidden], in the graph
    let head = model.lm_head_weight()?;
    let hd = h.detach().to_dtype(DType::F32)?;
    let wd = head.detach().to_dtype(DType::F32)?;
    let logits = hd.matmul(&wd.t()?)?; // [n, vocab]
    let max = logits.max_keepdim(D::Minus1)?;
    let shifted_exp = logits.broadcast_sub(&max)?.exp()?;
    let sum_exp = shifted_exp.sum_keepdim(D::Minus1)?;
    let lse = (sum_exp.log()? + &max)?; // [n, 1]
    let labels: Vec<u32> = positions.iter().map(|&t| ex.labels[t as usize]).collect();
    let lab = Tensor::from_vec(labels.clone(), (n, 1), dev)?;
    let target = logits.gather(&lab, D::Minus1)?;
    let w: Vec<f32> = positions
        .iter()
        .map(|&t| ex.loss_mask[t as usize])
        .collect();
    let w = Tensor::from_vec(w, (n, 1), dev)?;
    let ce_sum = (&lse - &target)?.mul(&w)?.sum_all()?.to_scalar::<f32>()? as f64;
    let z_sum = (lse.sqr()? * z_loss_scale)?
        .mul(&w)?
        .sum_all()?
        .to_scalar::<f32>()? as f64;
    let argmax: Vec<u32> = logits.argmax(D::Minus1)?.to_vec1()?;
    let correct = argmax.iter().zip(&labels).filter(|(a, b)| a == b).count();

    // G = scale * w * (softmax * (1 + 2 z lse) - onehot(label)).
    let ws = (&w * scale)?;
    let row = ((((&lse * (2.0 * z_loss_scale))? + 1.0)? * &ws)? / &sum_exp)?;
    let g = shifted_exp.broadcast_mul(&row)?;
    let g = g.scatter_add(&lab, &ws.neg()?, D::Minus1)?;
    let dh = g.matmul(&wd)?.to_dtype(h.dtype())?;
    let surrogate = (&h * &dh)?.sum_all()?;
    let mut grads = surrogate.backward()?;
    if let Some(run) = decoder_run {
        run.backward(model, &x, &mut grads)?;
    }
    if let Some(run) = vit_run {
        run.backward(model, &mut grads)?;
    }
    if let Some(master) = head_master {
        let dw = g.t()?.matmul(&hd)?.to_dtype(master.dtype())?;
        let dw = match grads.get(master) {
            Some(prev) => (prev + dw)?,
            None => dw,
        };
        grads.insert(master, dw);
    }
    Ok(ExampleGradients {
        grads,
        ce_sum,
        z_sum,
        n_tokens: ex.loss_weight(),
        correct,
    })
}

/// What one optimizer step did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StepReport {
    pub step: u64,
    pub ce_loss: f32,
    pub z_loss: f32,
    pub total_loss: f32,
    pub n_loss_tokens: f64,
    pub accuracy: f64,
    /// Mean CE per loss token of each data source in the batch.
    pub per_source_ce: BTreeMap<usize, f64>,
    pub clip: ClipReport,
    pub lrs: BTreeMap<String, f64>,
}

/// What a rank's examples contribute to a step's loss and metrics (sums, before the divisor).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LossSums {
    pub ce: f64,
    pub z: f64,
    pub correct: usize,
    /// Per source index: (CE sum, loss tokens).
    pub per_source: BTreeMap<usize, (f64, f64)>,
}

impl LossSums {
    /// The step report of (all ranks') sums over `n_total` loss tokens; a non-finite loss is an
    /// error.
    pub fn report(&self, n_total: f64) -> Result<StepReport> {
        let ce_loss = (self.ce / n_total) as f32;
        let z_loss = (self.z / n_total) as f32;
        let total = ce_loss + z_loss;
        if !total.is_finite() {
            return Err(TrainError::NonFinite(format!(
                "loss is {total} (ce {ce_loss}, z {z_loss})"
            )));
        }
        Ok(StepReport {
            step: 0,
            ce_loss,
            z_loss,
            total_loss: total,
            n_loss_tokens: n_total,
            accuracy: self.correct as f64 / n_total,
            per_source_ce: self
                .per_source
                .iter()
                .filter(|(_, (_, n))| *n > 0.0)
                .map(|(k, (c, n))| (*k, c / n.max(1.0)))
                .collect(),
            clip: ClipReport::default(),
            lrs: BTreeMap::new(),
        })
    }

    /// As a flat vector `[ce, z, correct, (ce_s, n_s) for s in 0..n_sources]` (for a reduce).
    pub fn to_vec(&self, n_sources: usize) -> Vec<f64> {
        let mut v = vec![self.ce, self.z, self.correct as f64];
        for s in 0..n_sources {
            let (c, n) = self.per_source.get(&s).copied().unwrap_or_default();
            v.extend([c, n]);
        }
        v
    }

    pub fn from_vec(v: &[f64]) -> Self {
        Self {
            ce: v[0],
            z: v[1],
            correct: v[2] as usize,
            per_source: v[3..]
                .chunks_exact(2)
                .enumerate()
                .map(|(s, c)| (s, (c[0], c[1])))
                .collect(),
        }
    }
}

/// The gradients of `batch`'s share of a loss over `n_total` loss tokens (summed over the
/// examples, each backwarded on its own with the divisor), and the loss sums. `None` for an
/// empty share.
pub fn local_gradients(
    model: &TrainModel,
    batch: &[TrainExample],
    z_loss_scale: f64,
    n_total: f64,
) -> Result<(Option<candle_core::backprop::GradStore>, LossSums)> {
    let mut grads: Option<candle_core::backprop::GradStore> = None;
    let mut sums = LossSums::default();
    let cast = model.compute_model()?;
    let compute = cast.as_ref().unwrap_or(&model.model);
    let head = model.trained_head();
    for ex in batch {
        let l = example_gradients(
            compute,
            head,
            ex,
            z_loss_scale,
            1.0 / n_total,
            model.recompute,
        )?;
        sums.ce += l.ce_sum;
        sums.z += l.z_sum;
        sums.correct += l.correct;
        let e = sums.per_source.entry(ex.source).or_default();
        e.0 += l.ce_sum;
        e.1 += l.n_tokens;
        let mut g = l.grads;
        if model.holds_half_weights() {
            // Half-precision gradients are summed over the examples in f32, as the ranks' are.
            for (_, v) in &model.trained {
                if let Some(gi) = g.remove(v.as_tensor()) {
                    g.insert(v.as_tensor(), gi.to_dtype(DType::F32)?);
                }
            }
        }
        grads = Some(match grads {
            None => g,
            Some(mut acc) => {
                for (_, v) in &model.trained {
                    if let Some(gi) = g.get(v.as_tensor()) {
                        let sum = match acc.get(v.as_tensor()) {
                            Some(a) => (a + gi)?,
                            None => gi.clone(),
                        };
                        acc.insert(v.as_tensor(), sum);
                    }
                }
                acc
            }
        });
    }
    Ok((grads, sums))
}

/// The gradients of the batch loss (summed over the examples, each backwarded on its own with
/// the batch divisor) and the loss values, in one process.
pub fn batch_gradients(
    model: &TrainModel,
    batch: &[TrainExample],
    z_loss_scale: f64,
) -> Result<(candle_core::backprop::GradStore, StepReport)> {
    let n_total: f64 = batch.iter().map(TrainExample::loss_weight).sum();
    if n_total <= 0.0 {
        return Err(TrainError::Example {
            source_name: "batch".into(),
            index: 0,
            reason: "no target tokens in the batch".into(),
        });
    }
    let (grads, sums) = local_gradients(model, batch, z_loss_scale, n_total)?;
    let report = sums.report(n_total)?;
    Ok((
        grads.ok_or_else(|| TrainError::Config("empty batch".into()))?,
        report,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn std_of(t: &Tensor) -> f64 {
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        let mean = v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
        (v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
    }

    #[test]
    fn sincos_positions_code_each_patch_row_and_column() {
        let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/pointing/config-112.json");
        let free = FreezeSpec::default();
        let name = "model.vision_backbone.image_vit.positional_embedding";
        let random = TrainModel::random(&cfg, 3, &free, &Device::Cpu).unwrap();
        let coded =
            TrainModel::random_with(&cfg, 3, PositionInit::Sincos, &free, &Device::Cpu).unwrap();
        let rows =
            |m: &TrainModel| -> Vec<Vec<f32>> { m.current_weights()[name].to_vec2().unwrap() };
        let (r, c) = (rows(&random), rows(&coded));
        // 112-px crops of 14-px patches: an 8x8 grid after the class position; width 32.
        assert_eq!((c.len(), c[0].len()), (65, 32));
        assert_eq!(c[0], r[0], "the class position keeps its random init");
        let pi = std::f32::consts::PI;
        for (row, col) in [(0usize, 0usize), (3, 5), (7, 2)] {
            let v = &c[1 + row * 8 + col];
            for k in 0..8 {
                let (fc, fr) = (
                    pi * (k + 1) as f32 * (col as f32 + 0.5) / 8.0,
                    pi * (k + 1) as f32 * (row as f32 + 0.5) / 8.0,
                );
                for (got, want) in [
                    (v[k], 0.7 * fc.cos()),
                    (v[8 + k], 0.7 * fc.sin()),
                    (v[16 + k], 0.7 * fr.cos()),
                    (v[24 + k], 0.7 * fr.sin()),
                ] {
                    assert!((got - want).abs() < 1e-6, "patch ({row}, {col}) dim {k}");
                }
            }
        }
        // Every patch's code is its own.
        for a in 1..65 {
            for b in a + 1..65 {
                assert!(c[a].iter().zip(&c[b]).any(|(x, y)| (x - y).abs() > 1e-3));
            }
        }
    }

    #[test]
    fn a_random_model_has_scaled_vit_and_connector_weights() {
        let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/pointing/config-112.json");
        let m = TrainModel::random(&cfg, 3, &FreezeSpec::default(), &Device::Cpu).unwrap();
        let w = m.current_weights();
        let vb = "model.vision_backbone";
        let block = format!("{vb}.image_vit.transformer.resblocks.4");
        // 32-wide ViT with 10 layers; pooling input 64 (two ViT layers), projector hidden 256.
        let (width, layers) = (32f64, 10f64);
        for (name, want) in [
            (format!("{block}.attention.wq.weight"), width.powf(-0.5)),
            (
                format!("{block}.attention.wo.weight"),
                (width * 2.0 * layers).powf(-0.5),
            ),
            (
                format!("{block}.feed_forward.w1.weight"),
                (2.0 * width).powf(-0.5),
            ),
            (
                format!("{block}.feed_forward.w2.weight"),
                (width * 2.0 * layers).powf(-0.5),
            ),
            (
                format!("{vb}.image_vit.positional_embedding"),
                width.powf(-0.5),
            ),
            (format!("{vb}.image_pooling_2d.wq.weight"), 64f64.powf(-0.5)),
            (format!("{vb}.image_projector.w2.weight"), 256f64.powf(-0.5)),
            ("model.transformer.blocks.0.att_proj.weight".into(), 0.02),
        ] {
            let Some(t) = w.get(&name) else {
                panic!("no tensor {name}");
            };
            let got = std_of(t);
            assert!(
                (got / want - 1.0).abs() < 0.15,
                "{name}: std {got}, want {want}"
            );
        }
    }
}
