//! LoRA on the tiny model: only the adapters train (the base weights stay byte-identical), the
//! checkpoint holds them in the PEFT layout, a resumed run continues bit for bit, and the merged
//! model gives the logits of base + adapters within 1e-5.

use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{Device, Tensor};
use graspmolmo_tests::fixture;
use graspmolmo_train::config::RunConfig;
use graspmolmo_train::run::Run;

fn config(dir: &Path, name: &str, steps: u64) -> PathBuf {
    let text = format!(
        r#"
[model]
base = "{base}"
[data]
seed = 3
sources = [{{ name = "shapes", kind = "synthetic-pointing", weight = 1.0, count = 20, image_size = [64, 48], seed = 1 }}]
[optim]
warmup_steps = 1
llm = {{ lr = 5e-3 }}
[run]
out = "{out}"
max_steps = {steps}
batch_size = 1
checkpoint_every = 2
[lora]
rank = 4
alpha = 8.0
"#,
        base = fixture("molmo-tiny").display(),
        out = dir.join(name).display(),
    );
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(&p, text).unwrap();
    p
}

fn bytes(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|v| v.to_bits())
        .collect()
}

fn adapters(dir: &Path) -> std::collections::BTreeMap<String, Vec<u32>> {
    candle_core::safetensors::load(dir.join("adapter_model.safetensors"), &Device::Cpu)
        .unwrap()
        .iter()
        .map(|(k, t)| (k.clone(), bytes(t)))
        .collect()
}

#[test]
fn only_adapters_train_and_the_merged_model_equals_base_plus_adapters() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg = RunConfig::from_file(&config(d, "lora", 4)).unwrap();
    let mut run = Run::new(cfg, None, &Device::Cpu).unwrap();
    let trained: Vec<&str> = run.model.trained.iter().map(|(n, _)| n.as_str()).collect();
    assert!(!trained.is_empty());
    assert!(
        trained
            .iter()
            .all(|n| n.contains(".lora_A.") || n.contains(".lora_B.")),
        "{trained:?}"
    );
    run.train(None, false).unwrap();
    // The base is untouched, bit for bit.
    let base = graspmolmo_train::trainer::TrainModel::from_dir(
        &fixture("molmo-tiny"),
        &graspmolmo_train::trainer::FreezeSpec::none(),
        &Device::Cpu,
    )
    .unwrap();
    let now = run.model.current_weights();
    for (k, t) in base.current_weights() {
        assert_eq!(bytes(&t), bytes(&now[&k]), "{k} changed");
    }
    let lora = run.model.lora.as_ref().unwrap();
    assert!(lora.adapters.iter().any(|(_, _, b)| b
        .as_tensor()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
        > 0.0));
    // The PEFT files, and no copy of the base.
    let ckpt = d.join("lora/checkpoints/step-000004");
    assert!(ckpt.join("adapter_model.safetensors").is_file());
    let acfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ckpt.join("adapter_config.json")).unwrap()).unwrap();
    assert_eq!(acfg["peft_type"], "LORA");
    assert_eq!(acfg["r"], 4);
    assert!(!ckpt.join("model.safetensors").exists());
    // Resuming from step 2 gives step 4's adapters bit for bit.
    let cfg2 = config(d, "resumed", 4);
    let o = Command::new(env!("CARGO_BIN_EXE_graspmolmo-train"))
        .arg("--config")
        .arg(&cfg2)
        .args(["--quiet", "--max-steps", "2"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = Command::new(env!("CARGO_BIN_EXE_graspmolmo-train"))
        .arg("--config")
        .arg(&cfg2)
        .arg("--quiet")
        .arg("--resume")
        .arg(d.join("resumed"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        adapters(&d.join("resumed/checkpoints/step-000004")),
        adapters(&ckpt)
    );
    // Merge, then compare logits with base + adapters.
    let merged = d.join("merged");
    let o = Command::new(env!("CARGO_BIN_EXE_graspmolmo-train"))
        .args(["merge-lora", "--base"])
        .arg(fixture("molmo-tiny"))
        .arg("--adapter")
        .arg(&ckpt)
        .arg("--out")
        .arg(&merged)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let runner =
        graspmolmo_predict::MolmoRunner::from_dir(&merged, candle_core::DType::F32, &Device::Cpu)
            .unwrap();
    let ids = runner
        .processor
        .text_ids("point to the red circle")
        .unwrap();
    let logits = |m: &graspmolmo_model::Molmo| -> Vec<f32> {
        m.forward(std::slice::from_ref(&ids), None, &mut m.new_cache())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    };
    let adapted = run.model.compute_model().unwrap().unwrap();
    let (a, b) = (logits(&runner.model), logits(&adapted));
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
    let diff = a
        .iter()
        .zip(&b)
        .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
    assert!(
        diff <= 1e-5 * scale,
        "merged logits differ by {diff:e} (max {scale:e})"
    );
    // And they differ from the base's: the adapters did something.
    let base_logits = logits(&base.model);
    assert!(base_logits
        .iter()
        .zip(&b)
        .any(|(x, y)| (x - y).abs() > 1e-4 * scale));
}
