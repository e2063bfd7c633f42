//! The Molmo fine-tuning optimizer: parameters split into vision tower / connector / LLM
//! components (each with its own learning rate, betas, eps and weight decay), frozen tensors
//! left out, one gradient-norm clip per component, linear warmup then cosine decay, and AdamW
//! with the float32 update sequence of `torch.optim.AdamW` (single-tensor path).

use std::collections::BTreeMap;

use candle_core::{backprop::GradStore, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::{Result, TrainError};

pub use crate::groups::{
    component_of, decays, group_name, ClipReport, Component, GroupConfig, Param,
};

/// Learning-rate schedule: linear warmup from `warmup_min_lr`, then cosine to `alpha_f * peak`
/// at `max_steps` (olmo `CosWithWarmup`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Schedule {
    #[serde(default = "default_warmup")]
    pub warmup_steps: u64,
    #[serde(default)]
    pub warmup_min_lr: f64,
    #[serde(default = "default_alpha_f")]
    pub alpha_f: f64,
    /// Length of the cosine (the run's planned number of steps).
    pub max_steps: u64,
}

fn default_warmup() -> u64 {
    200
}
fn default_alpha_f() -> f64 {
    0.1
}

impl Schedule {
    /// The learning rate at optimizer step `step` (the first step is 1).
    pub fn lr(&self, peak: f64, step: u64) -> f64 {
        let w = self.warmup_steps;
        if step < w {
            return self.warmup_min_lr
                + (peak - self.warmup_min_lr) * step.min(w) as f64 / w as f64;
        }
        let eta_min = peak * self.alpha_f;
        let span = self.max_steps.saturating_sub(w).max(1) as f64;
        let t = (step - w).min(self.max_steps.saturating_sub(w)) as f64;
        eta_min + (peak - eta_min) * (1.0 + (std::f64::consts::PI * t / span).cos()) / 2.0
    }
}

/// AdamW over the trained parameters, grouped by component.
#[derive(Debug)]
pub struct Optimizer {
    pub params: Vec<Param>,
    pub groups: BTreeMap<Component, GroupConfig>,
    pub schedule: Schedule,
    /// Optimizer steps taken so far.
    pub step: u64,
    /// Use the fused in-place loops where they apply (default; off only to benchmark the
    /// tensor-op path, which gives the same bits).
    pub fused_cpu: bool,
}

impl Optimizer {
    pub fn new(
        params: Vec<(String, Var)>,
        groups: BTreeMap<Component, GroupConfig>,
        schedule: Schedule,
    ) -> Result<Self> {
        for c in Component::ALL {
            if !groups.contains_key(&c) {
                return Err(TrainError::Config(format!(
                    "no optimizer settings for the {} group",
                    c.name()
                )));
            }
        }
        Ok(Self {
            params: params
                .into_iter()
                .map(|(name, var)| Param {
                    component: component_of(&name),
                    name,
                    var,
                    exp_avg: None,
                    exp_avg_sq: None,
                })
                .collect(),
            groups,
            schedule,
            step: 0,
            fused_cpu: true,
        })
    }

    /// The learning rate of each component at the next step.
    pub fn next_lrs(&self) -> BTreeMap<Component, f64> {
        self.groups
            .iter()
            .map(|(c, g)| (*c, self.schedule.lr(g.lr, self.step + 1)))
            .collect()
    }

    /// Clips the gradients per component and reports the norms (one process: the canonical
    /// chunked norm of [`crate::flat`], as data-parallel runs compute it).
    pub fn clip(&self, grads: GradStore) -> Result<(BTreeMap<String, Tensor>, ClipReport)> {
        let layout = crate::flat::FlatLayout::new(&self.params, 1);
        let (mut flat, present) = layout.gather_grads(&self.params, Some(&grads))?;
        drop(grads);
        let (coefs, report) =
            crate::flat::clip_coefficients(&layout.square_sums(&flat, 0), &self.groups)?;
        layout.scale(&mut flat, 0, &coefs);
        Ok((self.unflatten(&layout, &flat, &present)?, report))
    }

    /// Per-parameter gradient tensors from a flat vector, for the parameters flagged present.
    pub fn unflatten(
        &self,
        layout: &crate::flat::FlatLayout,
        flat: &[f32],
        present: &[f32],
    ) -> Result<BTreeMap<String, Tensor>> {
        let mut out = BTreeMap::new();
        for ((p, s), &has) in self.params.iter().zip(&layout.segments).zip(present) {
            if has > 0.0 {
                let w = p.var.as_tensor();
                let g =
                    Tensor::from_slice(&flat[s.offset..s.offset + s.len], w.shape(), w.device())?;
                out.insert(p.name.clone(), g);
            }
        }
        Ok(out)
    }

    /// One AdamW step with already clipped gradients (parameters without one are skipped).
    ///
    /// Float32 tensors on the CPU are updated in place by three fused loops (moments, then
    /// weights) instead of ~14 allocating tensor ops; elsewhere the same arithmetic runs as
    /// tensor ops. Both round exactly like the tensor-op sequence.
    pub fn step(&mut self, grads: &BTreeMap<String, Tensor>) -> Result<()> {
        self.step += 1;
        let (groups, schedule, step) = (&self.groups, self.schedule, self.step);
        for p in &mut self.params {
            let Some(g) = grads.get(&p.name) else {
                continue;
            };
            let coef = AdamCoefficients::at(&groups[&p.component], &schedule, step);
            let w = p.var.as_tensor();
            if self.fused_cpu && fused::applies(w, g) {
                let g = g.contiguous()?;
                let m = match p.exp_avg.take() {
                    Some(m) => m,
                    None => g.zeros_like()?,
                };
                let v = match p.exp_avg_sq.take() {
                    Some(v) => v,
                    None => g.zeros_like()?,
                };
                m.inplace_op2(&g, &fused::first_moment(coef))?;
                v.inplace_op2(&g, &fused::second_moment(coef))?;
                w.inplace_op3(&m, &v, &fused::Update(coef))?;
                p.exp_avg = Some(m);
                p.exp_avg_sq = Some(v);
                continue;
            }
            let (w, m, v) = coef.tensor_step(w, p.exp_avg.as_ref(), p.exp_avg_sq.as_ref(), g)?;
            p.var.set(&w)?;
            p.exp_avg = Some(m);
            p.exp_avg_sq = Some(v);
        }
        Ok(())
    }
}

/// The scalars of one parameter's AdamW step.
#[derive(Debug, Clone, Copy)]
pub(crate) struct AdamCoefficients {
    one_minus_b1: f64,
    b2: f64,
    one_minus_b2: f64,
    inv_bias2_sqrt: f64,
    eps: f64,
    decay: f64,
    decays: bool,
    step_size: f64,
}

impl AdamCoefficients {
    /// The coefficients of a component's group at optimizer step `step` (the first is 1).
    pub(crate) fn at(cfg: &GroupConfig, schedule: &Schedule, step: u64) -> Self {
        let lr = schedule.lr(cfg.lr, step);
        let (b1, b2) = cfg.betas;
        let step = step as i32;
        Self {
            one_minus_b1: 1.0 - b1,
            b2,
            one_minus_b2: 1.0 - b2,
            inv_bias2_sqrt: 1.0 / (1.0 - b2.powi(step)).sqrt(),
            eps: cfg.eps,
            decay: 1.0 - lr * cfg.weight_decay,
            decays: cfg.weight_decay != 0.0,
            step_size: lr / (1.0 - b1.powi(step)),
        }
    }

    /// The element-wise f32 step over flat slices (moments, then the weight), rounding exactly
    /// as the fused CPU ops and the tensor ops do: the sharded optimizer's update.
    pub(crate) fn step_slices(&self, w: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32]) {
        let k = fused::Scalars::of(self);
        for (((w, m), v), &g) in w.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
            *m = k.first(*m, g);
            *v = k.second(*v, g);
            *w = k.update(*w, *m, *v);
        }
    }

    /// The step as tensor ops (any device and dtype): new weights, first and second moments.
    fn tensor_step(
        &self,
        w: &Tensor,
        m: Option<&Tensor>,
        v: Option<&Tensor>,
        g: &Tensor,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let m = match m {
            // lerp(m, g, 1 - b1) = m + (1 - b1) (g - m)
            Some(m) => (m + ((g - m)? * self.one_minus_b1)?)?,
            None => (g * self.one_minus_b1)?,
        };
        let v = match v {
            Some(v) => ((v * self.b2)? + (g.sqr()? * self.one_minus_b2)?)?,
            None => (g.sqr()? * self.one_minus_b2)?,
        };
        // Tensor / f64 is an affine multiply by the reciprocal, as in the fused loop.
        let denom = ((v.sqrt()? * self.inv_bias2_sqrt)? + self.eps)?;
        let mut w = w.clone();
        if self.decays {
            w = (w * self.decay)?;
        }
        let w = (w - ((&m / &denom)? * self.step_size)?)?;
        Ok((w, m, v))
    }
}

/// In-place AdamW loops over contiguous f32 CPU storage. Each scalar is rounded to f32 first and
/// each operation is rounded as candle's `affine` and binary ops round, so the results are the
/// tensor-op path's bit for bit.
mod fused {
    use candle_core::{CpuStorage, DType, Device, InplaceOp2, InplaceOp3, Layout, Tensor};

    use super::AdamCoefficients;

    /// Whether the fused loops can update `w` with gradient `g`.
    pub fn applies(w: &Tensor, g: &Tensor) -> bool {
        matches!(w.device(), Device::Cpu)
            && matches!(g.device(), Device::Cpu)
            && w.dtype() == DType::F32
            && g.dtype() == DType::F32
            && w.is_contiguous()
            && w.shape() == g.shape()
    }

    fn slice<'a>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [f32]> {
        match (s, l.contiguous_offsets()) {
            (CpuStorage::F32(d), Some((a, b))) => Ok(&d[a..b]),
            _ => candle_core::bail!("fused AdamW needs contiguous f32 storage"),
        }
    }

    fn slice_mut<'a>(s: &'a mut CpuStorage, l: &Layout) -> candle_core::Result<&'a mut [f32]> {
        match (s, l.contiguous_offsets()) {
            (CpuStorage::F32(d), Some((a, b))) => Ok(&mut d[a..b]),
            _ => candle_core::bail!("fused AdamW needs contiguous f32 storage"),
        }
    }

    /// An in-place update `d = f(d, g)` of a moment buffer `d` by the gradient `g`.
    pub struct Moment<F: Fn(f32, f32) -> f32>(&'static str, F);

    impl<F: Fn(f32, f32) -> f32> InplaceOp2 for Moment<F> {
        fn name(&self) -> &'static str {
            self.0
        }
        fn cpu_fwd(
            &self,
            s1: &mut CpuStorage,
            l1: &Layout,
            s2: &CpuStorage,
            l2: &Layout,
        ) -> candle_core::Result<()> {
            let (d, g) = (slice_mut(s1, l1)?, slice(s2, l2)?);
            for (d, &g) in d.iter_mut().zip(g) {
                *d = (self.1)(*d, g);
            }
            Ok(())
        }
    }

    /// The f32 constants and per-element arithmetic of one AdamW step: the one definition of
    /// the rounding that the fused ops and the sharded optimizer share.
    #[derive(Debug, Clone, Copy)]
    pub struct Scalars {
        one_minus_b1: f32,
        b2: f32,
        one_minus_b2: f32,
        inv_b2: f32,
        eps: f32,
        decay: f32,
        decays: bool,
        step: f32,
    }

    impl Scalars {
        pub fn of(k: &AdamCoefficients) -> Self {
            Self {
                one_minus_b1: k.one_minus_b1 as f32,
                b2: k.b2 as f32,
                one_minus_b2: k.one_minus_b2 as f32,
                inv_b2: k.inv_bias2_sqrt as f32,
                eps: k.eps as f32,
                decay: k.decay as f32,
                decays: k.decays,
                step: k.step_size as f32,
            }
        }

        /// `m = m + (g - m) * (1 - b1)`.
        #[inline]
        pub fn first(&self, m: f32, g: f32) -> f32 {
            m + ((g - m) * self.one_minus_b1 + 0.0)
        }

        /// `v = v * b2 + g^2 * (1 - b2)`.
        #[inline]
        pub fn second(&self, v: f32, g: f32) -> f32 {
            (v * self.b2 + 0.0) + ((g * g) * self.one_minus_b2 + 0.0)
        }

        /// `w = w * (1 - lr wd) - m / (sqrt(v) / sqrt(bias2) + eps) * lr / bias1`.
        #[inline]
        pub fn update(&self, w: f32, m: f32, v: f32) -> f32 {
            let denom = (v.sqrt() * self.inv_b2 + 0.0) * 1.0 + self.eps;
            let base = if self.decays { w * self.decay + 0.0 } else { w };
            base - ((m / denom) * self.step + 0.0)
        }
    }

    pub fn first_moment(k: AdamCoefficients) -> Moment<impl Fn(f32, f32) -> f32> {
        let s = Scalars::of(&k);
        Moment("adamw-first-moment", move |m, g| s.first(m, g))
    }

    pub fn second_moment(k: AdamCoefficients) -> Moment<impl Fn(f32, f32) -> f32> {
        let s = Scalars::of(&k);
        Moment("adamw-second-moment", move |v, g| s.second(v, g))
    }

    /// The weight update of one step.
    pub struct Update(pub AdamCoefficients);
    impl InplaceOp3 for Update {
        fn name(&self) -> &'static str {
            "adamw-update"
        }
        fn cpu_fwd(
            &self,
            s1: &mut CpuStorage,
            l1: &Layout,
            s2: &CpuStorage,
            l2: &Layout,
            s3: &CpuStorage,
            l3: &Layout,
        ) -> candle_core::Result<()> {
            let k = Scalars::of(&self.0);
            let (w, m, v) = (slice_mut(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?);
            for ((w, &m), &v) in w.iter_mut().zip(m).zip(v) {
                *w = k.update(*w, m, v);
            }
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fused_cpu_step_equals_the_tensor_ops_bit_for_bit() {
        let dev = candle_core::Device::Cpu;
        let randn = |seed: u64| {
            let mut rng = crate::data::SplitMix64(seed);
            let v: Vec<f32> = (0..257)
                .map(|_| (rng.next_f64() as f32 - 0.5) * 0.1)
                .collect();
            Tensor::from_vec(v, 257, &dev).unwrap()
        };
        for wd in [0.0, 0.1] {
            let w0 = randn(1);
            let fused_w = Var::from_tensor(&w0).unwrap();
            let (mut tw, mut tm, mut tv) = (w0.clone(), None::<Tensor>, None::<Tensor>);
            let (mut fm, mut fv) = (None::<Tensor>, None::<Tensor>);
            for step in 1..=3 {
                let g = randn(10 + step as u64);
                let coef = AdamCoefficients {
                    one_minus_b1: 0.1,
                    b2: 0.95,
                    one_minus_b2: 1.0 - 0.95,
                    inv_bias2_sqrt: 1.0 / (1.0 - 0.95f64.powi(step)).sqrt(),
                    eps: 1e-6,
                    decay: 1.0 - 1e-3 * wd,
                    decays: wd != 0.0,
                    step_size: 1e-3 / (1.0 - 0.9f64.powi(step)),
                };
                let (w, m, v) = coef.tensor_step(&tw, tm.as_ref(), tv.as_ref(), &g).unwrap();
                (tw, tm, tv) = (w, Some(m), Some(v));
                assert!(fused::applies(fused_w.as_tensor(), &g));
                let m = fm.take().unwrap_or_else(|| g.zeros_like().unwrap());
                let v = fv.take().unwrap_or_else(|| g.zeros_like().unwrap());
                m.inplace_op2(&g, &fused::first_moment(coef)).unwrap();
                v.inplace_op2(&g, &fused::second_moment(coef)).unwrap();
                fused_w
                    .as_tensor()
                    .inplace_op3(&m, &v, &fused::Update(coef))
                    .unwrap();
                (fm, fv) = (Some(m), Some(v));
                let bits = |t: &Tensor| -> Vec<u32> {
                    t.to_vec1::<f32>()
                        .unwrap()
                        .iter()
                        .map(|x| x.to_bits())
                        .collect()
                };
                assert_eq!(
                    bits(fused_w.as_tensor()),
                    bits(&tw),
                    "weights, step {step}, wd {wd}"
                );
                assert_eq!(
                    bits(fm.as_ref().unwrap()),
                    bits(tm.as_ref().unwrap()),
                    "m, step {step}"
                );
                assert_eq!(
                    bits(fv.as_ref().unwrap()),
                    bits(tv.as_ref().unwrap()),
                    "v, step {step}"
                );
            }
        }
    }

    #[test]
    fn the_optimizer_gives_the_same_bits_with_and_without_the_fused_path() {
        let dev = candle_core::Device::Cpu;
        let name = "model.transformer.blocks.0.att_proj.weight".to_string();
        let w0 = Tensor::arange(0f32, 300., &dev)
            .unwrap()
            .affine(1e-3, -0.1)
            .unwrap();
        let run = |fused: bool| -> Vec<u32> {
            let w = Var::from_tensor(&w0).unwrap();
            let mut cfg = GroupConfig::recipe(1e-3);
            cfg.weight_decay = 0.1;
            let groups = Component::ALL.into_iter().map(|c| (c, cfg)).collect();
            let schedule = Schedule {
                warmup_steps: 2,
                warmup_min_lr: 0.0,
                alpha_f: 0.1,
                max_steps: 4,
            };
            let mut opt =
                Optimizer::new(vec![(name.clone(), w.clone())], groups, schedule).unwrap();
            opt.fused_cpu = fused;
            for k in 0..4 {
                let g = (w0.sin().unwrap() * (0.01 * (k + 1) as f64)).unwrap();
                opt.step(&[(name.clone(), g)].into()).unwrap();
            }
            let v: Vec<f32> = w.as_tensor().to_vec1().unwrap();
            v.iter().map(|x| x.to_bits()).collect()
        };
        assert_eq!(run(true), run(false));
    }

    #[test]
    fn schedule_warms_up_then_decays_to_alpha_f() {
        let s = Schedule {
            warmup_steps: 200,
            warmup_min_lr: 0.0,
            alpha_f: 0.1,
            max_steps: 30000,
        };
        assert_eq!(s.lr(0.2, 0), 0.0);
        assert!((s.lr(0.2, 1) - 0.001).abs() < 1e-15);
        assert!((s.lr(0.2, 200) - 0.2).abs() < 1e-15);
        assert!((s.lr(0.2, 15100) - 0.11).abs() < 1e-12);
        assert!((s.lr(0.2, 30000) - 0.02).abs() < 1e-12);
        assert!(
            (s.lr(0.2, 40000) - 0.02).abs() < 1e-12,
            "stays at the floor"
        );
    }
}
