//! GGUF files (the project's quantized checkpoints, `model.gguf`): header, metadata, tensor
//! infos and their byte ranges, validation against a model's tensors, and loading them.
#![no_main]
use candle_core::{DType, Device};
use graspmolmo_weights::gguf::GgufCheckpoint;
use graspmolmo_weights::TensorSpec;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    graspmolmo_fuzz::init();
    let dir = graspmolmo_fuzz::fresh_dir("gguf");
    let path = dir.join("model.gguf");
    std::fs::write(&path, data).expect("scratch write");
    let Ok(g) = GgufCheckpoint::open(&path) else {
        return;
    };
    let _ = g.metadata("graspmolmo.quantization");
    let expected: Vec<TensorSpec> = g
        .shapes()
        .into_iter()
        .map(|(name, shape)| TensorSpec { name, shape })
        .collect();
    let _ = g.validate(&expected);
    let _ = g.load(DType::F32, &Device::Cpu);
});
