//! AdamW step time on the CPU for one float32 tensor of N parameters (default 50 M), with the
//! fused in-place loops and with the tensor-op path (same results bit for bit). Prints the
//! median of steps 2..=STEPS (step 1 also allocates the moments).
//!
//!   cargo run --release -p graspmolmo-train --example bench_adamw -- [N] [STEPS]

use std::collections::BTreeMap;
use std::time::Instant;

use candle_core::{Device, Tensor, Var};
use graspmolmo_train::optim::{Component, GroupConfig, Optimizer, Schedule};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let n: usize = args.next().map_or(Ok(50_000_000), |s| s.parse())?;
    let steps: usize = args.next().map_or(Ok(6), |s| s.parse())?.max(2);
    let dev = Device::Cpu;
    let g = Tensor::randn(0f32, 0.01, n, &dev)?;
    let name = "model.transformer.blocks.0.att_proj.weight".to_string();
    let grads: BTreeMap<String, Tensor> = [(name.clone(), g)].into();
    println!("| path | params | step (median of steps 2..={steps}) |\n|---|---|---|");
    for fused in [true, false] {
        let w = Var::from_tensor(&Tensor::randn(0f32, 0.02, n, &dev)?)?;
        let groups = Component::ALL
            .into_iter()
            .map(|c| (c, GroupConfig::recipe(1e-3)))
            .collect();
        let schedule = Schedule {
            warmup_steps: 0,
            warmup_min_lr: 0.0,
            alpha_f: 1.0,
            max_steps: steps as u64,
        };
        let mut opt = Optimizer::new(vec![(name.clone(), w)], groups, schedule)?;
        opt.fused_cpu = fused;
        let mut times = vec![];
        for _ in 0..steps {
            let t = Instant::now();
            opt.step(&grads)?;
            times.push(t.elapsed().as_secs_f64());
        }
        let path = if fused {
            "fused in place"
        } else {
            "tensor ops"
        };
        println!(
            "| {path} | {:.1} M | {:.3} s |",
            n as f64 / 1e6,
            median(times[1..].to_vec())
        );
    }
    Ok(())
}
