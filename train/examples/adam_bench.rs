use candle_core::{Device, Tensor, Var};
use graspmolmo_train::optim::{Component, GroupConfig, Optimizer, Schedule};
use std::collections::BTreeMap;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let n = 50_000_000usize;
    let dev = Device::Cpu;
    let w = Var::from_tensor(&Tensor::randn(0f32, 0.02, n, &dev)?)?;
    let g = Tensor::randn(0f32, 0.01, n, &dev)?;
    let name = "model.transformer.blocks.0.att_proj.weight".to_string();
    let mut groups = BTreeMap::new();
    for c in Component::ALL {
        groups.insert(
            c,
            GroupConfig {
                lr: 1e-3,
                betas: (0.9, 0.95),
                eps: 1e-6,
                weight_decay: 0.1,
                max_grad_norm: 1.0,
            },
        );
    }
    let schedule = Schedule {
        warmup_steps: 0,
        warmup_min_lr: 0.0,
        alpha_f: 1.0,
        max_steps: 100,
    };
    let mut opt = Optimizer::new(vec![(name.clone(), w.clone())], groups, schedule)?;
    let grads: BTreeMap<String, Tensor> = [(name, g.clone())].into();
    let mut fused = vec![];
    for _ in 0..5 {
        let t = Instant::now();
        opt.step(&grads)?;
        fused.push(t.elapsed().as_secs_f64());
    }
    // The old tensor-op sequence.
    let (mut m, mut v) = ((&g * 0.1)?, (g.sqr()? * 0.05)?);
    let mut ops = vec![];
    for step in 1..=5 {
        let t = Instant::now();
        m = (&m + ((&g - &m)? * 0.1)?)?;
        v = ((&v * 0.95)? + (g.sqr()? * 0.05)?)?;
        let denom = ((v.sqrt()? / (1.0 - 0.95f64.powi(step)).sqrt())? + 1e-6)?;
        let ww = (w.as_tensor() * (1.0 - 1e-4))?;
        let ww = (ww - ((&m / &denom)? * (1e-3 / (1.0 - 0.9f64.powi(step))))?)?;
        w.set(&ww)?;
        ops.push(t.elapsed().as_secs_f64());
    }
    println!(
        "50M params, s per step: fused {:?}\ntensor ops {:?}",
        fused, ops
    );
    Ok(())
}
