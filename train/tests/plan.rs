//! `graspmolmo-train plan` for Molmo-7B-D: the parameter count equals the released checkpoint's,
//! and on 64 GPUs of 80 GB plain data parallelism does not fit while ZeRO-1 and LoRA do.

use std::process::Command;

use graspmolmo_tests::{fixture, read_json};

/// `graspmolmo-train plan --json` of `cfg` on 64 GPUs of 80 GB.
fn plan_json(cfg: &std::path::Path) -> serde_json::Value {
    let o = Command::new(env!("CARGO_BIN_EXE_graspmolmo-train"))
        .args([
            "plan",
            "--gpus",
            "64",
            "--gpu-memory",
            "80",
            "--json",
            "--config",
        ])
        .arg(cfg)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn molmo_7b_on_64_gpus_fits_with_zero1_not_with_plain_ddp() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("run.toml");
    std::fs::write(
        &cfg,
        format!(
            "[model]\nbase = \"{}\"\n[data]\nsources = [{{ name = \"s\", kind = \"synthetic-pointing\", weight = 1.0, count = 4 }}]\n[run]\nout = \"{}\"\nmax_steps = 10000\nbatch_size = 512\n",
            fixture("molmo-7b-d").display(),
            dir.path().join("out").display()
        ),
    )
    .unwrap();
    let p = plan_json(&cfg);
    let released = read_json("molmo-7b-d/weight_names.json");
    assert_eq!(p["parameters"], released["total_parameters"]);
    let fits = |s: &str| {
        p["schemes"]
            .as_array()
            .unwrap()
            .iter()
            .find(|x| x["scheme"] == s)
            .unwrap_or_else(|| panic!("no scheme {s}"))["fits"]
            .as_bool()
            .unwrap()
    };
    assert!(!fits("ddp"));
    assert!(fits("zero1"));
    assert!(fits("lora"));
    // Plain DDP: 14 bytes of training state per trained parameter (bf16 gradient, f32 master,
    // two f32 moments), beside the 2 bytes of bf16 weights per parameter.
    let ddp = &p["schemes"][0]["terms"];
    let t = p["trained_parameters"].as_f64().unwrap();
    let state = ddp["gradients"].as_f64().unwrap()
        + ddp["master_weights"].as_f64().unwrap()
        + ddp["moments"].as_f64().unwrap();
    assert_eq!(state, 14.0 * t);

    // Recomputing the ViT's and the decoder's blocks keeps one hidden state per block.
    let text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(
        &cfg,
        format!("{text}activation_checkpointing = [\"vit\", \"decoder\"]\n"),
    )
    .unwrap();
    let q = plan_json(&cfg);
    assert_eq!(
        q["activation_checkpointing"],
        serde_json::json!(["vit", "decoder"])
    );
    let act = |p: &serde_json::Value| p["schemes"][1]["terms"]["activations"].as_f64().unwrap();
    assert!(act(&q) < act(&p) / 4.0, "{} vs {}", act(&q), act(&p));
}
