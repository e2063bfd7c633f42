//! Molmo's Qwen2-shaped decoder, as specified in `docs/design/molmo-model.md`: RMS norms, rotary
//! embeddings, the decoder blocks and the external KV cache they read and extend.

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::VarBuilder;

use crate::attention::{attention, Causal};

use super::config::*;
use crate::autograd::differentiable;
use crate::quantized::{DecoderWeights, Proj};

/// Molmo's RMSNorm: normalise in f32, cast back, then scale by the weight.
#[derive(Debug, Clone)]
pub(super) struct RmsNorm {
    pub(super) weight: Tensor,
    pub(super) eps: f64,
}

impl RmsNorm {
    pub(super) fn new(size: usize, eps: f64, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            weight: vb.get(size, "weight")?,
            eps,
        })
    }
}

impl Module for RmsNorm {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dtype = x.dtype();
        if dtype == DType::F32 {
            if differentiable() {
                return candle_nn::ops::rms_norm_slow(x, &self.weight, self.eps as f32);
            }
            return candle_nn::ops::rms_norm(&x.contiguous()?, &self.weight, self.eps as f32);
        }
        if let Some(y) = crate::ops::rms_norm(x, &self.weight, self.eps)? {
            return Ok(y);
        }
        let xf = x.to_dtype(DType::F32)?;
        let ms = xf.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = xf
            .broadcast_div(&(ms + self.eps)?.sqrt()?)?
            .to_dtype(dtype)?;
        normed.broadcast_mul(&self.weight)
    }
}

/// Rotate-half rotary tables (`cos`, `sin` of shape [max_pos, head_dim / 2]), computed in f32.
#[derive(Debug, Clone)]
pub(super) struct Rotary {
    pub(super) cos: Tensor,
    pub(super) sin: Tensor,
}

impl Rotary {
    pub(super) fn new(cfg: &Config, device: &Device) -> candle_core::Result<Self> {
        let d = cfg.head_dim();
        let theta = cfg.rope_theta as f32;
        let inv: Vec<f32> = (0..d / 2)
            .map(|i| 1.0 / theta.powf((2 * i) as f32 / d as f32))
            .collect();
        let n = cfg.max_position_embeddings;
        let mut freqs = Vec::with_capacity(n * d / 2);
        for p in 0..n {
            for f in &inv {
                freqs.push(p as f32 * f);
            }
        }
        let freqs = Tensor::from_vec(freqs, (n, d / 2), device)?;
        Ok(Self {
            cos: freqs.cos()?,
            sin: freqs.sin()?,
        })
    }

    /// Rotates `x` [B, H, L, D] at positions `start..start + L` in f32.
    pub(super) fn apply(&self, x: &Tensor, start: usize) -> candle_core::Result<Tensor> {
        let l = x.dim(2)?;
        let cos = self.cos.narrow(0, start, l)?;
        let sin = self.sin.narrow(0, start, l)?;
        let dtype = x.dtype();
        let xf = x.to_dtype(DType::F32)?.contiguous()?;
        if differentiable() {
            return candle_nn::rotary_emb::rope_slow(&xf, &cos, &sin)?.to_dtype(dtype);
        }
        candle_nn::rotary_emb::rope(&xf, &cos, &sin)?.to_dtype(dtype)
    }
}

#[derive(Debug, Clone)]
pub(super) struct DecoderBlock {
    pub(super) attn_norm: RmsNorm,
    pub(super) att_proj: Proj,
    pub(super) attn_out: Proj,
    pub(super) ff_norm: RmsNorm,
    pub(super) ff_proj: Proj,
    pub(super) ff_out: Proj,
    pub(super) heads: usize,
    pub(super) kv_heads: usize,
    pub(super) head_dim: usize,
    pub(super) mlp_hidden: usize,
}

impl DecoderBlock {
    pub(super) fn new(
        cfg: &Config,
        vb: VarBuilder,
        w: &DecoderWeights,
    ) -> candle_core::Result<Self> {
        let h = cfg.hidden_size;
        let hd = cfg.head_dim();
        let qkv = (cfg.num_attention_heads + 2 * cfg.num_key_value_heads) * hd;
        Ok(Self {
            attn_norm: RmsNorm::new(h, cfg.layer_norm_eps, vb.pp("attn_norm"))?,
            att_proj: Proj::new(h, qkv, cfg.qkv_bias, vb.pp("att_proj"), w, false)?,
            attn_out: Proj::new(h, h, false, vb.pp("attn_out"), w, false)?,
            ff_norm: RmsNorm::new(h, cfg.layer_norm_eps, vb.pp("ff_norm"))?,
            ff_proj: Proj::new(h, cfg.intermediate_size, false, vb.pp("ff_proj"), w, false)?,
            ff_out: Proj::new(cfg.mlp_hidden(), h, false, vb.pp("ff_out"), w, false)?,
            heads: cfg.num_attention_heads,
            kv_heads: cfg.num_key_value_heads,
            head_dim: hd,
            mlp_hidden: cfg.mlp_hidden(),
        })
    }

    /// One block over `x` [B, L, H] whose first token sits at position `start`.
    pub(super) fn forward(
        &self,
        x: &Tensor,
        rotary: &Rotary,
        start: usize,
        cache: &mut Option<(Tensor, Tensor)>,
    ) -> candle_core::Result<Tensor> {
        let (b, l, _) = x.dims3()?;
        let (hd, nh, nkv) = (self.head_dim, self.heads, self.kv_heads);
        let h = self.attn_norm.forward(x)?;
        let qkv = self.att_proj.forward(&h)?;
        let heads = |off: usize, n: usize| -> candle_core::Result<Tensor> {
            qkv.narrow(2, off * hd, n * hd)?
                .reshape((b, l, n, hd))?
                .transpose(1, 2)?
                .contiguous()
        };
        let q = rotary.apply(&heads(0, nh)?, start)?;
        let k = rotary.apply(&heads(nh, nkv)?, start)?;
        let v = heads(nh + nkv, nkv)?;
        let (k, v) = match cache.take() {
            Some((pk, pv)) => (Tensor::cat(&[&pk, &k], 2)?, Tensor::cat(&[&pv, &v], 2)?),
            None => (k, v),
        };
        *cache = Some((k.clone(), v.clone()));
        let rep = nh / nkv;
        // GQA without copying K/V: the `rep` query heads of a group attend as one longer query.
        let q = q.reshape((b, nkv, rep * l, hd))?;
        let scale = 1.0 / (hd as f64).sqrt();
        let causal = (l > 1).then_some(Causal { start, len: l });
        let out = attention(&q, &k, &v, scale, causal, false)?;
        let out = out
            .reshape((b, nh, l, hd))?
            .transpose(1, 2)?
            .reshape((b, l, nh * hd))?;
        let x = crate::ops::residual_add(x, &self.attn_out.forward(&out)?)?;
        let h = self.ff_norm.forward(&x)?;
        let u = self.ff_proj.forward(&h)?;
        let act = crate::ops::swiglu(&u, self.mlp_hidden)?;
        crate::ops::residual_add(&x, &self.ff_out.forward(&act)?)
    }
}

/// Per-layer keys and values (post-RoPE, before the GQA expansion) and the cached length.
#[derive(Debug, Clone, Default)]
pub struct KvCache {
    pub(super) layers: Vec<Option<(Tensor, Tensor)>>,
    pub(super) len: usize,
}

impl KvCache {
    pub fn new(num_layers: usize) -> Self {
        Self {
            layers: vec![None; num_layers],
            len: 0,
        }
    }
    /// Positions already in the cache (the position of the next token).
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Keeps the first `len` positions (a speculative draft's rejected tokens dropped).
    pub fn truncate(&mut self, len: usize) -> candle_core::Result<()> {
        if len >= self.len {
            return Ok(());
        }
        for (k, v) in self.layers.iter_mut().flatten() {
            *k = k.narrow(2, 0, len)?;
            *v = v.narrow(2, 0, len)?;
        }
        self.len = len;
        Ok(())
    }

    /// Bytes held by the keys and values.
    pub fn bytes(&self) -> usize {
        use crate::tensor_bytes;
        self.layers
            .iter()
            .flatten()
            .map(|(k, v)| tensor_bytes(k) + tensor_bytes(v))
            .sum()
    }
}
