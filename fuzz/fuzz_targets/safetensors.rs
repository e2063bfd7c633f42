//! Safetensors checkpoints: a single `model.safetensors` (header JSON, offsets, dtypes) or a
//! shard index (`model.safetensors.index.json`) naming a shard; then validation of names and
//! shapes against what a model asks for, and loading every tensor.
#![no_main]
use candle_core::{DType, Device};
use graspmolmo_weights::{Checkpoint, TensorSpec};
use libfuzzer_sys::fuzz_target;

fn expected() -> Vec<TensorSpec> {
    [("model.a.weight", vec![2, 3]), ("model.b.bias", vec![4])]
        .into_iter()
        .map(|(n, s)| TensorSpec {
            name: n.into(),
            shape: s,
        })
        .collect()
}

fuzz_target!(|data: &[u8]| {
    graspmolmo_fuzz::init();
    let Some((which, bytes)) = graspmolmo_fuzz::select(data, 2) else {
        return;
    };
    let dir = graspmolmo_fuzz::fresh_dir("safetensors");
    if which == 0 {
        std::fs::write(dir.join("model.safetensors"), bytes).expect("scratch write");
    } else {
        // The index is the input; the shard it may name is a small valid file.
        let a = candle_core::Tensor::zeros((2, 3), DType::F32, &Device::Cpu).expect("tensor");
        let b = candle_core::Tensor::zeros(4, DType::BF16, &Device::Cpu).expect("tensor");
        candle_core::safetensors::save(
            &[("model.a.weight", a), ("model.b.bias", b)]
                .into_iter()
                .collect(),
            dir.join("model-00001-of-00001.safetensors"),
        )
        .expect("scratch write");
        std::fs::write(dir.join("model.safetensors.index.json"), bytes).expect("scratch write");
    }
    let Ok(ckpt) = Checkpoint::open(&dir) else {
        return;
    };
    let _ = ckpt.validate(&expected());
    for spec in ckpt.specs() {
        let _ = ckpt.load(&spec.name, DType::F32, &Device::Cpu);
        let _ = ckpt.load(&spec.name, DType::BF16, &Device::Cpu);
    }
});
