//! Training runs on the tiny model and the synthetic pointing data: a run killed (SIGKILL) while
//! writing its second checkpoint and resumed equals an uninterrupted run bit for bit; one batch
//! overfits; a checkpoint loads with the inference loader and gives the in-memory logits; bad
//! configs and bad examples give typed errors; a decode failure mid-run is skipped and counted;
//! a non-finite loss stops the run with the last good checkpoint kept.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::Stdio;

use candle_core::{DType, Device, Tensor};
use graspmolmo_tests::fixture;
use graspmolmo_train::checkpoint;
use graspmolmo_train::config::{
    JsonlSourceConfig, RunConfig, SourceConfig, SourceKind, SyntheticSourceConfig,
};
use graspmolmo_train::run::Run;
use graspmolmo_train::TrainError;

use crate::bin;

/// A run config over the tiny model and 64x48 synthetic pointing images.
fn config(dir: &Path, extra_optim: &str, run: &str) -> PathBuf {
    let base = fixture("molmo-tiny");
    let text = format!(
        r#"
[model]
base = "{base}"

[data]
seed = 11
sources = [
  {{ name = "shapes", kind = "synthetic-pointing", weight = 3.0, count = 40, image_size = [64, 48], seed = 1 }},
  {{ name = "shapes-b", kind = "synthetic-pointing", weight = 1.0, count = 40, image_size = [48, 64], seed = 2 }},
]

[optim]
warmup_steps = 2
vit = {{ lr = 1e-3 }}
connector = {{ lr = 1e-3 }}
llm = {{ lr = 2e-3 }}
{extra_optim}

[run]
out = "{out}"
{run}
"#,
        base = base.display(),
        out = dir.join("out").display(),
    );
    let p = dir.join("run.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// The synthetic-pointing fields of a source the test config made.
fn synthetic(s: &mut SourceConfig) -> &mut SyntheticSourceConfig {
    match &mut s.kind {
        SourceKind::SyntheticPointing(c) => c,
        k => panic!("source {} is {}, not synthetic-pointing", s.name, k.name()),
    }
}

fn losses(out: &Path) -> Vec<(u64, f32)> {
    std::fs::read_to_string(out.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (
                v["step"].as_u64().unwrap(),
                v["total_loss"].as_f64().unwrap() as f32,
            )
        })
        .collect()
}

#[test]
fn a_run_killed_in_its_second_checkpoint_write_resumes_bit_for_bit() {
    let run_cfg = "max_steps = 12\nbatch_size = 1\ncheckpoint_every = 4\nkeep_last = 2";
    // Uninterrupted.
    let a = tempfile::tempdir().unwrap();
    let cfg_a = config(a.path(), "", run_cfg);
    let st = bin()
        .arg("--config")
        .arg(&cfg_a)
        .arg("--quiet")
        .status()
        .unwrap();
    assert!(st.success());

    // Killed while writing the step-8 checkpoint (its second), then resumed.
    let b = tempfile::tempdir().unwrap();
    let cfg_b = config(b.path(), "", run_cfg);
    let mut child = bin()
        .arg("--config")
        .arg(&cfg_b)
        .args(["--quiet", "--max-steps", "8"])
        .env(checkpoint::STALL_ENV, "2")
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let mut saw = false;
    for line in BufReader::new(stderr).lines() {
        let line = line.unwrap();
        if line.contains("STALLING IN CHECKPOINT WRITE 2") {
            saw = true;
            break;
        }
    }
    assert!(saw, "the trainer never reached its second checkpoint write");
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let root = b.path().join("out/checkpoints");
    let partials: Vec<_> = std::fs::read_dir(&root)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().contains(".partial"))
        .collect();
    assert_eq!(partials.len(), 1, "the half-written checkpoint is on disk");
    let latest = checkpoint::latest(&root).unwrap();
    assert!(
        latest.ends_with("step-000004"),
        "the half-written step 8 is never picked: {}",
        latest.display()
    );

    let st = bin()
        .arg("--config")
        .arg(&cfg_b)
        .arg("--resume")
        .arg(b.path().join("out"))
        .arg("--quiet")
        .status()
        .unwrap();
    assert!(st.success());

    let (la, lb) = (losses(&a.path().join("out")), losses(&b.path().join("out")));
    assert_eq!(la.len(), 12);
    assert_eq!(la, lb, "same loss at every step");
    let wa = std::fs::read(
        a.path()
            .join("out/checkpoints/step-000012/model.safetensors"),
    )
    .unwrap();
    let wb = std::fs::read(
        b.path()
            .join("out/checkpoints/step-000012/model.safetensors"),
    )
    .unwrap();
    assert!(wa == wb, "final weights differ");
    let oa = std::fs::read(
        a.path()
            .join("out/checkpoints/step-000012/optimizer.safetensors"),
    )
    .unwrap();
    let ob = std::fs::read(
        b.path()
            .join("out/checkpoints/step-000012/optimizer.safetensors"),
    )
    .unwrap();
    assert!(oa == ob, "final optimizer state differs");
}

#[test]
fn one_batch_overfits_and_the_checkpoint_loads_for_inference_with_the_same_logits() {
    let dir = tempfile::tempdir().unwrap();
    // One example repeated: a source of size 1.
    let cfg_path = config(
        dir.path(),
        "",
        "max_steps = 60\nbatch_size = 1\ncheckpoint_every = 60",
    );
    let mut cfg = RunConfig::from_file(&cfg_path).unwrap();
    cfg.data.sources.truncate(1);
    synthetic(&mut cfg.data.sources[0]).count = 1;
    cfg.optim.vit.lr = 3e-3;
    cfg.optim.connector.lr = 1e-2;
    cfg.optim.llm.lr = 1e-2;
    cfg.optim.alpha_f = 1.0;
    let mut run = Run::new(cfg, None, &Device::Cpu).unwrap();
    let summary = run.train(None, false).unwrap();
    let losses = losses(&dir.path().join("out"));
    let (first, last) = (losses[0].1, losses.last().unwrap().1);
    // Overfitting one example means answering it with its target: greedy decoding of the
    // example's prompt gives the trained target text, token for token. (A loss threshold holds
    // for one set of random fixture weights by luck; this holds for any that can learn.)
    let example = run.sources[0].get(0).unwrap();
    let message = &example.messages[0];
    let inputs = run
        .processor
        .process(&example.image.load().unwrap(), &message.prompt)
        .unwrap();
    let model = &run.model.model;
    let image = graspmolmo_predict::inputs::image_inputs(&inputs, &Device::Cpu).unwrap();
    let encoded = model.encode_image(&image).unwrap();
    let target_ids = run.processor.tokenizer.encode(&message.target).unwrap();
    let gen = model
        .generate(
            &inputs.input_ids,
            Some(&encoded),
            &graspmolmo_model::GenerationConfig {
                max_new_tokens: target_ids.len() + 8,
                ..Default::default()
            },
        )
        .unwrap();
    let answer = run.processor.tokenizer.decode(&gen.tokens, true).unwrap();
    assert_eq!(
        answer.trim(),
        message.target.trim(),
        "greedy answer after {} steps (loss {first} -> {last})",
        summary.steps
    );
    assert!(last < first, "loss {first} -> {last}");

    // The checkpoint opens with the inference loader and gives the in-memory model's logits.
    let ckpt = summary.last_checkpoint.unwrap();
    let loaded = graspmolmo_model::Molmo::from_dir(&ckpt, DType::F32, &Device::Cpu).unwrap();
    let ids = vec![vec![151643u32, 2657, 25, 1459, 311, 279, 2518]];
    let x = |m: &graspmolmo_model::Molmo| -> Vec<f32> {
        let (h, _) = m
            .decode_hidden(m.embed(&ids).unwrap(), &mut m.new_cache(), false)
            .unwrap();
        m.logits(&h)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    };
    assert_eq!(
        x(&loaded),
        x(&run.model.model),
        "checkpoint logits equal the in-memory model's"
    );
    for f in [
        "config.json",
        "tokenizer.json",
        "preprocessor_config.json",
        "model.safetensors",
    ] {
        assert!(ckpt.join(f).is_file(), "{f} missing from the checkpoint");
    }
}

#[test]
fn bad_configs_and_examples_are_typed_errors() {
    let dir = tempfile::tempdir().unwrap();
    let good = config(dir.path(), "", "max_steps = 2\nbatch_size = 1");
    let text = std::fs::read_to_string(&good).unwrap();
    // Writes `text` with `from` replaced by `to` and returns the path and the config error.
    let rejected = |name: &str, from: &str, to: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, text.replace(from, to)).unwrap();
        let e = RunConfig::from_file(&p).unwrap_err().to_string();
        (p, e)
    };
    let (unknown, e) = rejected(
        "unknown.toml",
        "max_steps = 2",
        "max_steps = 2\nlearning_rate = 3",
    );
    assert!(e.contains("learning_rate"), "{e}");
    let (_, e) = rejected(
        "missing.toml",
        r#"{ name = "shapes-b", kind = "synthetic-pointing", weight = 1.0, count = 40, image_size = [48, 64], seed = 2 }"#,
        r#"{ name = "prism", kind = "jsonl", weight = 1.0, path = "no/such/file.jsonl" }"#,
    );
    assert!(e.contains("prism") && e.contains("does not exist"), "{e}");
    // Options of one source kind that the source rejects, each named with the source.
    for (file, to, why) in [
        (
            "radius.toml",
            "seed = 2, shape_radius = [0.3, 0.2] }",
            "shape_radius",
        ),
        (
            "anonymous.toml",
            "seed = 2, anonymous = true }",
            "shapes = [1, 1]",
        ),
        (
            "target.toml",
            "seed = 2, target = \"point\" }",
            "target is a prism option",
        ),
    ] {
        let (_, e) = rejected(file, "seed = 2 }", to);
        assert!(e.contains("shapes-b") && e.contains(why), "{file}: {e}");
    }
    // The CLI exits 2 on a bad config.
    let out = bin().arg("--config").arg(&unknown).output().unwrap();
    assert_eq!(out.status.code(), Some(2));

    // An example whose target has no tokens.
    let processor = graspmolmo_data::Processor::from_dir(fixture("molmo-tiny")).unwrap();
    let ex = graspmolmo_train::data::Example {
        image: graspmolmo_train::data::ImageSource::Decoded(graspmolmo_data::RgbImage {
            width: 8,
            height: 8,
            data: vec![0; 192],
        }),
        messages: vec![graspmolmo_train::data::Message {
            prompt: "point to the cup".into(),
            target: "   ".into(),
        }],
        style: None,
    };
    let e = graspmolmo_train::batch::tokenize_with(&processor, &ex, 0, false, &Device::Cpu)
        .unwrap_err();
    assert!(
        matches!(
            e,
            TrainError::DataPipeline(graspmolmo_data::DataError::Empty { .. })
        ),
        "{e}"
    );
}

#[test]
fn a_broken_image_is_skipped_and_a_non_finite_loss_stops_with_the_last_good_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    // A JSONL source with one good and one broken image.
    let scene =
        graspmolmo_train::data::synthetic::SyntheticPointing::new("s", 3, 1, 64, 48).scene(0);
    std::fs::write(
        dir.path().join("good.png"),
        scene.image.encode_png().unwrap(),
    )
    .unwrap();
    std::fs::write(dir.path().join("broken.png"), b"\x89PNG not really").unwrap();
    let sample = |img: &str| {
        serde_json::json!({"image": img, "conversations": [
            {"from": "human", "value": "point to the shape"},
            {"from": "gpt", "value": "<point x=\"50.0\" y=\"50.0\" alt=\"shape\">shape</point>"}]})
        .to_string()
    };
    std::fs::write(
        dir.path().join("data.jsonl"),
        format!("{}\n{}\n", sample("good.png"), sample("broken.png")),
    )
    .unwrap();
    let cfg_path = config(
        dir.path(),
        "",
        "max_steps = 4\nbatch_size = 2\ncheckpoint_every = 1",
    );
    let mut cfg = RunConfig::from_file(&cfg_path).unwrap();
    cfg.data.sources.truncate(1);
    cfg.data.sources[0] = SourceConfig {
        name: "jsonl".into(),
        weight: 1.0,
        group: None,
        size: None,
        kind: SourceKind::Jsonl(JsonlSourceConfig {
            path: dir.path().join("data.jsonl"),
        }),
    };
    let mut run = Run::new(cfg.clone(), None, &Device::Cpu).unwrap();
    let s = run.train(Some(2), false).unwrap();
    assert_eq!(s.steps, 2, "the run continues past the broken image");
    assert!(s.skipped_examples >= 1, "the broken image is counted");

    // Poison a weight: the next loss is NaN, the run stops, and step 2's checkpoint stays.
    let (_, v) = run
        .model
        .trained
        .iter()
        .find(|(n, _)| n.ends_with("ln_f.weight"))
        .cloned()
        .unwrap();
    let nan = Tensor::full(f32::NAN, v.as_tensor().shape(), &Device::Cpu).unwrap();
    v.set(&nan).unwrap();
    let e = run.train(None, false).unwrap_err();
    assert!(matches!(e, TrainError::NonFinite(_)), "{e}");
    let latest = checkpoint::latest(&dir.path().join("out/checkpoints")).unwrap();
    assert!(latest.ends_with("step-000002"));
    let w = candle_core::safetensors::load(latest.join("model.safetensors"), &Device::Cpu).unwrap();
    let lnf = w
        .iter()
        .find(|(n, _)| n.ends_with("ln_f.weight"))
        .unwrap()
        .1;
    let vals: Vec<f32> = lnf.flatten_all().unwrap().to_vec1().unwrap();
    assert!(
        vals.iter().all(|x| x.is_finite()),
        "the kept checkpoint is the last good one"
    );
}

#[test]
fn a_small_crop_model_trains_and_its_checkpoint_carries_the_processor_config() {
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = config(
        dir.path(),
        "",
        "max_steps = 1\nbatch_size = 1\ncheckpoint_every = 1",
    );
    let ex = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/pointing");
    // The tiny architecture on 112-px crops (8x8 patches, 4x4 image tokens per crop).
    let arch = graspmolmo_tests::tiny_config_with_crop(112);
    let arch_path = dir.path().join("config-112.json");
    std::fs::write(&arch_path, arch.to_string()).unwrap();
    let mut cfg = RunConfig::from_file(&cfg_path).unwrap();
    cfg.model.init = "random".into();
    cfg.model.config = Some(arch_path);

    // Without the matching processor config the run says what to set.
    let Err(e) = Run::new(cfg.clone(), None, &Device::Cpu) else {
        panic!("a 112-px ViT with the base folder's 336-px processor was accepted");
    };
    assert!(
        matches!(e, TrainError::Config(_)) && e.to_string().contains("model.preprocessor"),
        "{e}"
    );

    cfg.model.preprocessor = Some(ex.join("preprocessor-112.json"));
    let mut run = Run::new(cfg, None, &Device::Cpu).unwrap();
    let summary = run.train(None, false).unwrap();
    let ckpt = summary.last_checkpoint.unwrap();
    assert_eq!(
        std::fs::read(ckpt.join("preprocessor_config.json")).unwrap(),
        std::fs::read(ex.join("preprocessor-112.json")).unwrap()
    );
    let processor = graspmolmo_data::Processor::from_dir(&ckpt).unwrap();
    assert_eq!(processor.config.base_image_input_size, [112, 112]);
    let loaded = graspmolmo_model::Molmo::from_dir(&ckpt, DType::F32, &Device::Cpu).unwrap();
    assert_eq!(loaded.config().vision.image_default_input_size, [112, 112]);
}

#[test]
fn the_example_pointing_configs_are_valid() {
    for name in ["pointing.toml", "pointing-one-shape.toml"] {
        let p = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("examples")
            .join(name);
        let cfg = RunConfig::from_file(&p).unwrap();
        assert_eq!(cfg.model.init, "random", "{name}");
        let arch = graspmolmo_model::Config::from_file(cfg.model.config.as_ref().unwrap()).unwrap();
        let pc =
            graspmolmo_data::ProcessorConfig::from_file(cfg.model.preprocessor_path()).unwrap();
        assert_eq!(
            arch.vision.image_default_input_size, pc.base_image_input_size,
            "{name}"
        );
    }
}

/// Two runs on one folder: the second is refused, naming the holder's PID and host; once the
/// first is gone the folder is free again (a holder killed outright leaves its record but no
/// lock, which `FolderLock`'s own tests show being taken over).
#[test]
fn a_second_run_on_one_folder_is_refused_naming_the_holder() {
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = config(
        dir.path(),
        "",
        "max_steps = 1\nbatch_size = 1\ncheckpoint_every = 1",
    );
    let cfg = RunConfig::from_file(&cfg_path).unwrap();
    let first = Run::new(cfg.clone(), None, &Device::Cpu).unwrap();
    let Err(e) = Run::new(cfg.clone(), None, &Device::Cpu) else {
        panic!("two runs shared one run folder");
    };
    let msg = e.to_string();
    assert!(
        matches!(e, TrainError::Lock(_))
            && msg.contains("in use by graspmolmo-train")
            && msg.contains(&format!("PID {}", std::process::id()))
            && msg.contains(&graspmolmo_data::lock::host_name()),
        "{msg}"
    );
    drop(first);
    let again = Run::new(cfg, None, &Device::Cpu).unwrap();
    drop(again);
}

/// Every checkpoint records its files' sha256: a flipped byte in the newest one is found by
/// name when a model is loaded from it (what `predict --model` does), and `--resume` of the
/// run folder falls back to the checkpoint before it.
#[test]
fn a_flipped_byte_is_named_on_load_and_resume_falls_back_to_the_previous_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = config(
        dir.path(),
        "",
        "max_steps = 2\nbatch_size = 1\ncheckpoint_every = 1\nkeep_last = 4",
    );
    let cfg = RunConfig::from_file(&cfg_path).unwrap();
    let mut run = Run::new(cfg.clone(), None, &Device::Cpu).unwrap();
    run.train(None, false).unwrap();
    drop(run);
    let root = dir.path().join("out/checkpoints");
    let newest = root.join(checkpoint::step_dir_name(2));
    assert!(newest
        .join(graspmolmo_weights::checksums::CHECKSUMS_FILE)
        .is_file());
    // Both load before the damage.
    graspmolmo_model::Molmo::from_dir(&newest, DType::F32, &Device::Cpu).unwrap();
    let weights = newest.join("model.safetensors");
    let mut bytes = std::fs::read(&weights).unwrap();
    let i = bytes.len() - 100;
    bytes[i] ^= 0x01;
    std::fs::write(&weights, bytes).unwrap();
    let Err(e) = graspmolmo_model::Molmo::from_dir(&newest, DType::F32, &Device::Cpu) else {
        panic!("a checkpoint with a flipped byte loaded");
    };
    let msg = e.to_string();
    assert!(
        msg.contains("model.safetensors") && msg.contains("sha256"),
        "{msg}"
    );
    // Resuming the run folder: the damaged step 2 is skipped, step 1 resumes.
    let resumed = Run::new(cfg.clone(), Some(&dir.path().join("out")), &Device::Cpu).unwrap();
    assert_eq!(resumed.step(), 1);
    drop(resumed);
    // Resuming the damaged checkpoint by name is an error naming the file.
    let Err(e) = Run::new(cfg, Some(&newest), &Device::Cpu) else {
        panic!("resumed from a damaged checkpoint");
    };
    assert!(e.to_string().contains("model.safetensors"), "{e}");
}
