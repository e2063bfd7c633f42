//! Data-parallel training over MPI (`mpirun -np 2`, feature `mpi`) on the tiny model: 2 ranks
//! with global batch 2 equal 1 process bit for bit (batch 4 within 1e-6); ZeRO-1 equals the
//! unsharded optimizer bit for bit after every step; a SIGKILLed rank ends the job with an error
//! naming it, and the run resumes on 2 ranks bit for bit and on 1 rank within 1e-6; a 2-rank
//! checkpoint loads for inference; ZeRO-1 with bf16 weights on the ranks and f32 master shards
//! equals one process's run of that layout bit for bit, and resumes bit for bit; a frozen
//! (SIGSTOPped) rank ends the job within the watchdog's timeout with a message naming it.
#![cfg(feature = "mpi")]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use candle_core::Device;
use graspmolmo_tests::fixture;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_graspmolmo-train")
}

fn mpirun(np: usize) -> Command {
    let mut c = Command::new("mpirun");
    c.args([
        "--allow-run-as-root",
        "--oversubscribe",
        "-np",
        &np.to_string(),
        bin(),
    ]);
    c
}

fn config(dir: &Path, name: &str, batch: usize, steps: u64, every: u64, zero1: bool) -> PathBuf {
    config_with(dir, name, batch, steps, every, zero1, "")
}

/// [`config`] with more lines in `[run]`.
fn config_with(
    dir: &Path,
    name: &str,
    batch: usize,
    steps: u64,
    every: u64,
    zero1: bool,
    run_extra: &str,
) -> PathBuf {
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
llm = {{ lr = 2e-3, max_grad_norm = 0.5 }}
[run]
out = "{out}"
max_steps = {steps}
batch_size = {batch}
checkpoint_every = {every}
keep_last = 100
zero1 = {zero1}
{run_extra}
"#,
        base = fixture("molmo-tiny").display(),
        out = dir.join(name).display(),
    );
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(&p, text).unwrap();
    p
}

/// Runs `c`, asserting success; its stderr.
fn run_ok(mut c: Command) -> String {
    let o = c.output().unwrap();
    assert!(
        o.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn train(np: usize, cfg: &Path, extra: &[&str]) -> String {
    let mut c = if np == 1 {
        Command::new(bin())
    } else {
        mpirun(np)
    };
    c.arg("--config").arg(cfg).arg("--quiet").args(extra);
    run_ok(c)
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

fn weights(out: &Path, step: u64) -> std::collections::BTreeMap<String, Vec<f32>> {
    let p = out.join(format!("checkpoints/step-{step:06}/model.safetensors"));
    candle_core::safetensors::load(&p, &Device::Cpu)
        .unwrap()
        .into_iter()
        .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect()
}

/// The largest difference between two weight sets relative to the reference's largest
/// magnitude, over the whole model.
fn max_rel(
    a: &std::collections::BTreeMap<String, Vec<f32>>,
    b: &std::collections::BTreeMap<String, Vec<f32>>,
) -> f32 {
    let scale = b
        .values()
        .flatten()
        .fold(0f32, |m, v| m.max(v.abs()))
        .max(1e-12);
    let diff = a
        .iter()
        .flat_map(|(k, x)| x.iter().zip(&b[k]).map(|(p, q)| (p - q).abs()))
        .fold(0f32, f32::max);
    eprintln!("max |diff| {diff:e}, max |w| {scale:e}");
    diff / scale
}

/// One mpirun at a time (two jobs on the CI's two cores would only slow each other).
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn two_ranks_equal_one_process_and_zero1_equals_the_unsharded_optimizer() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // Global batch 2: one example per rank, so the gradient sum of two is exact.
    train(1, &config(d, "one-b2", 2, 3, 1, false), &[]);
    train(2, &config(d, "ddp-b2", 2, 3, 1, false), &[]);
    train(2, &config(d, "zero-b2", 2, 3, 1, true), &[]);
    assert_eq!(losses(&d.join("one-b2")), losses(&d.join("ddp-b2")));
    assert_eq!(losses(&d.join("one-b2")), losses(&d.join("zero-b2")));
    for step in 1..=3 {
        let one = weights(&d.join("one-b2"), step);
        assert_eq!(one, weights(&d.join("ddp-b2"), step), "DDP, step {step}");
        assert_eq!(
            one,
            weights(&d.join("zero-b2"), step),
            "ZeRO-1, step {step}"
        );
    }
    // Global batch 4: two examples per rank, summed in another order: within 1e-6.
    train(1, &config(d, "one-b4", 4, 2, 2, false), &[]);
    train(2, &config(d, "ddp-b4", 4, 2, 2, false), &[]);
    for ((s1, a), (s2, b)) in losses(&d.join("one-b4"))
        .iter()
        .zip(losses(&d.join("ddp-b4")))
    {
        assert_eq!(*s1, s2);
        assert!(((a - b) / a).abs() < 1e-6, "step {s1}: {a} vs {b}");
    }
    let rel = max_rel(
        &weights(&d.join("ddp-b4"), 2),
        &weights(&d.join("one-b4"), 2),
    );
    assert!(rel < 1e-6, "weights differ by {rel:e}");
    // The 2-rank checkpoint is a model folder the inference side loads unchanged.
    let ckpt = d.join("zero-b2/checkpoints/step-000003");
    let runner =
        graspmolmo_predict::MolmoRunner::from_dir(&ckpt, candle_core::DType::F32, &Device::Cpu)
            .unwrap();
    let out = runner
        .generate(
            None,
            "hello",
            &graspmolmo_model::GenerationConfig {
                max_new_tokens: 3,
                ..Default::default()
            },
        )
        .unwrap();
    assert!(!out.token_ids.is_empty());
}

/// ZeRO-1 in bf16: every rank holds bf16 weights and its shard of the f32 masters and moments;
/// the checkpoints hold the masters gathered tensor by tensor.
#[test]
fn zero1_with_bf16_weights_equals_one_process_and_resumes_bit_for_bit() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let bf16 = "precision = \"bf16\"";
    train(1, &config_with(d, "one", 2, 3, 1, true, bf16), &[]);
    let log = train(2, &config_with(d, "two", 2, 3, 1, true, bf16), &[]);
    assert!(log.contains("bf16 weights on every rank"), "{log}");
    assert_eq!(losses(&d.join("one")), losses(&d.join("two")));
    for step in 1..=3 {
        let one = weights(&d.join("one"), step);
        assert_eq!(one, weights(&d.join("two"), step), "step {step}");
    }
    // The masters moved off their bf16 values: the file holds f32 weights, not bf16 casts.
    let w = weights(&d.join("two"), 3);
    let off_grid = w
        .values()
        .flatten()
        .filter(|v| half::bf16::from_f32(**v).to_f32() != **v)
        .count();
    assert!(off_grid > 0, "every saved weight is a bf16 value");
    // Killed after step 2 (here: stopped), resumed on 2 ranks: step 3 bit for bit.
    let cfg = config_with(d, "resumed", 2, 3, 1, true, bf16);
    train(2, &cfg, &["--max-steps", "2"]);
    train(2, &cfg, &["--resume", d.join("resumed").to_str().unwrap()]);
    assert_eq!(losses(&d.join("two")), losses(&d.join("resumed")));
    assert_eq!(weights(&d.join("two"), 3), weights(&d.join("resumed"), 3));
}

/// The PIDs of the processes of an `mpirun` whose environment gives them `rank`.
fn rank_pids(rank: usize) -> Vec<u32> {
    let want = format!("OMPI_COMM_WORLD_RANK={rank}");
    std::fs::read_dir("/proc")
        .unwrap()
        .flatten()
        .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
        .filter(|pid| {
            let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
            let env = std::fs::read(format!("/proc/{pid}/environ")).unwrap_or_default();
            String::from_utf8_lossy(&cmd).contains("graspmolmo-train")
                && env.split(|&b| b == 0).any(|kv| kv == want.as_bytes())
        })
        .collect()
}

/// Starts a 2-rank job on `cfg` (output piped, `env` set), waits until its `metrics.jsonl` has
/// `lines` lines, and returns it with the PIDs of its rank 1.
fn started_job(
    cfg: &Path,
    out: &Path,
    lines: usize,
    env: &[(&str, &str)],
) -> (std::process::Child, Vec<u32>) {
    let job = mpirun(2)
        .envs(env.iter().copied())
        .arg("--config")
        .arg(cfg)
        .arg("--quiet")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let metrics = out.join("metrics.jsonl");
    let start = std::time::Instant::now();
    while std::fs::read_to_string(&metrics).map_or(0, |t| t.lines().count()) < lines {
        assert!(start.elapsed().as_secs() < 300, "the run did not get going");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let victims = rank_pids(1);
    assert!(!victims.is_empty(), "rank 1 not found");
    (job, victims)
}

/// A finished job's stdout and stderr.
fn output_text(out: &std::process::Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

#[test]
fn a_killed_rank_stops_the_job_and_the_run_resumes_on_two_or_one_ranks() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let whole = config(d, "whole", 2, 8, 2, true);
    train(2, &whole, &[]);
    let cfg = config(d, "killed", 2, 8, 2, true);
    let (job, victims) = started_job(&cfg, &d.join("killed"), 5, &[]);
    for pid in victims {
        let _ = Command::new("kill").args(["-9", &pid.to_string()]).status();
    }
    let killed_at = std::time::Instant::now();
    let out = job.wait_with_output().unwrap();
    assert!(
        killed_at.elapsed().as_secs() < 60,
        "the job hung after losing a rank"
    );
    assert!(!out.status.success());
    let err = output_text(&out);
    assert!(
        err.contains("rank 1") || err.contains("[[") && err.contains(",1]"),
        "{err}"
    );
    // Resume on 2 ranks: bit for bit the uninterrupted run.
    let latest = (0..=8)
        .rev()
        .find(|s| d.join(format!("killed/checkpoints/step-{s:06}")).is_dir());
    let latest = latest.expect("a checkpoint before the kill");
    assert!(latest < 8);
    train(2, &cfg, &["--resume", d.join("killed").to_str().unwrap()]);
    assert_eq!(weights(&d.join("killed"), 8), weights(&d.join("whole"), 8));
    assert_eq!(losses(&d.join("killed")), losses(&d.join("whole")));
    // The same checkpoint on 1 rank (the moments re-sharded): within 1e-6.
    let single = config(d, "single", 2, 8, 2, true);
    let from = d.join(format!("killed/checkpoints/step-{latest:06}"));
    train(1, &single, &["--resume", from.to_str().unwrap()]);
    let rel = max_rel(
        &weights(&d.join("single"), 8),
        &weights(&d.join("whole"), 8),
    );
    assert!(rel < 1e-6, "1-rank resume differs by {rel:e}");
}

#[test]
fn a_frozen_rank_ends_the_job_within_the_timeout_naming_it() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg = config(d, "frozen", 2, 400, 1000, false);
    let timeout_s = 3;
    let (job, victims) = started_job(
        &cfg,
        &d.join("frozen"),
        3,
        &[("GRASPMOLMO_DIST_TIMEOUT", &timeout_s.to_string())],
    );
    let job_pid = job.id();
    let signal = |sig: &str, pids: &[u32]| {
        for pid in pids {
            let _ = Command::new("kill").args([sig, &pid.to_string()]).status();
        }
    };
    // SIGSTOP: the process stays, its sockets stay open, nothing it does moves on.
    signal("-STOP", &victims);
    let frozen_at = std::time::Instant::now();
    // If the job hung, this test must still end: kill everything after two minutes.
    let (done_tx, done_rx) = std::sync::mpsc::channel::<()>();
    let reaper = {
        let victims = victims.clone();
        std::thread::spawn(move || {
            if done_rx
                .recv_timeout(std::time::Duration::from_secs(120))
                .is_err()
            {
                for pid in victims.iter().chain([&job_pid]) {
                    let _ = Command::new("kill").args(["-9", &pid.to_string()]).status();
                }
            }
        })
    };
    let out = job.wait_with_output().unwrap();
    let took = frozen_at.elapsed();
    let _ = done_tx.send(());
    reaper.join().unwrap();
    signal("-9", &victims);
    let err = output_text(&out);
    assert!(
        took.as_secs() < timeout_s + 30,
        "the job took {took:?} to end after rank 1 froze (limit {timeout_s} s): {err}"
    );
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("rank 1 (pid") && err.contains("frozen or gone"),
        "the message names the frozen rank: {err}"
    );
    eprintln!("a frozen rank ended the job in {took:?}");
}
