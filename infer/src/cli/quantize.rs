//! `graspmolmo quantize`: a model folder whose decoder is weight-only quantized (q8 or q4), loadable
//! like the original (`--model OUT`): config, tokenizer and processor files copied, every tensor
//! in one `model.gguf` (written one tensor at a time), validated by opening it again before the
//! folder appears.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use graspmolmo_infer::InferError;
use graspmolmo_model::{Config, Quantization};
use graspmolmo_weights::gguf::{GgufCheckpoint, QUANTIZATION_KEY, QUANTIZED_FILE};
use graspmolmo_weights::hub::{resolve, ModelSource};

use super::bad_arg;

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum QuantArg {
    Q8,
    Q4,
}

#[derive(clap::Args)]
pub struct QuantizeCmd {
    /// The dense model: a folder or a Hugging Face repo id (e.g. allenai/GraspMolmo).
    #[arg(long)]
    model: String,
    /// Revision of a hub model.
    #[arg(long)]
    revision: Option<String>,
    /// q8: Q8_0 blocks (8.5 bits per weight); q4: Q4_K (4.5 bits) where rows allow, else Q4_0,
    /// the LM head at Q8_0.
    #[arg(long, value_enum)]
    to: QuantArg,
    /// Also store the token embedding block-quantized (dequantized when the model loads): for
    /// small models, whose file is mostly the 152k-row vocabulary (the shipped mini model).
    /// Off by default: quantizing while loading (`--dtype q8`) keeps the embedding exact.
    #[arg(long)]
    embedding: bool,
    /// The folder to write (must not exist); written beside it first, then renamed.
    #[arg(long)]
    out: PathBuf,
    /// Print one JSON object (sizes, tensor counts by block type) instead of text.
    #[arg(long)]
    json: bool,
}

/// Files of the source folder that the quantized one does not carry (its weights).
fn is_weights(name: &str) -> bool {
    name.ends_with(".safetensors")
        || name.ends_with(".safetensors.index.json")
        || name == QUANTIZED_FILE
}

fn folder_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| e.metadata().ok())
        .filter(|m| m.is_file())
        .map(|m| m.len())
        .sum()
}

impl QuantizeCmd {
    pub fn run(self) -> anyhow::Result<u8> {
        let q = match self.to {
            QuantArg::Q8 => Quantization::Q8,
            QuantArg::Q4 => Quantization::Q4,
        };
        // One writer per output: a second quantize of the same --out is refused by name.
        let _lock =
            graspmolmo_data::lock::FolderLock::acquire_beside(&self.out, "graspmolmo quantize")
                .map_err(|e| bad_arg("--out", e.to_string()))?;
        if self.out.exists() {
            return Err(bad_arg(
                "--out",
                format!("{} already exists; pass a new folder", self.out.display()),
            ));
        }
        let src = resolve(&ModelSource::parse(&self.model, self.revision.as_deref()))
            .map_err(InferError::from)?;
        if src.join(QUANTIZED_FILE).is_file() {
            return Err(bad_arg(
                "--model",
                format!(
                    "{} is already quantized ({QUANTIZED_FILE}); quantize the dense checkpoint",
                    src.display()
                ),
            ));
        }
        let started = Instant::now();
        eprintln!("quantizing {} to {q} ...", src.display());
        let parent = match self.out.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent)
            .with_context(|| format!("creating {}", parent.display()))?;
        let name = self
            .out
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "quantized".into());
        let tmp = parent.join(format!(".{name}.{}.partial", std::process::id()));
        let result = (|| -> anyhow::Result<std::collections::BTreeMap<String, usize>> {
            std::fs::create_dir(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
            for entry in
                std::fs::read_dir(&src).with_context(|| format!("reading {}", src.display()))?
            {
                let entry = entry?;
                let file_name = entry.file_name().to_string_lossy().into_owned();
                // The source's own checksums (a training checkpoint's) list its dense weights, which
                // the copy does not have.
                if !entry.file_type()?.is_file()
                    || is_weights(&file_name)
                    || file_name == graspmolmo_weights::checksums::CHECKSUMS_FILE
                {
                    continue;
                }
                std::fs::copy(entry.path(), tmp.join(&file_name))
                    .with_context(|| format!("copying {}", entry.path().display()))?;
            }
            let metadata = [
                (QUANTIZATION_KEY, q.name().to_string()),
                ("general.architecture", "molmo".to_string()),
                ("graspmolmo.source", src.display().to_string()),
            ];
            let bar = indicatif::ProgressBar::new(0);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "quantize {bar:30} {pos}/{len} tensors ({elapsed} elapsed, ETA {eta})",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            let counts = graspmolmo_model::loading::quantize_dir(
                &src,
                q,
                &tmp.join(QUANTIZED_FILE),
                &metadata,
                self.embedding,
                |done, total| {
                    bar.set_length(total as u64);
                    bar.set_position(done as u64);
                },
            )
            .map_err(InferError::from)?;
            bar.finish_and_clear();
            // Read back: header, byte ranges, names and shapes against the model.
            let cfg = Config::from_file(tmp.join("config.json")).map_err(InferError::from)?;
            let g = GgufCheckpoint::open(&tmp.join(QUANTIZED_FILE)).map_err(InferError::from)?;
            g.validate(
                &graspmolmo_model::loading::expected_tensors(&cfg).map_err(InferError::from)?,
            )
            .map_err(InferError::from)?;
            std::fs::rename(&tmp, &self.out)
                .with_context(|| format!("renaming {} to {}", tmp.display(), self.out.display()))?;
            Ok(counts)
        })();
        let by_type = match result {
            Ok(counts) => counts,
            Err(e) => {
                let _ = std::fs::remove_dir_all(&tmp);
                return Err(e);
            }
        };
        let (before, after) = (folder_bytes(&src), folder_bytes(&self.out));
        let seconds = started.elapsed().as_secs_f64();
        if self.json {
            println!(
                "{}",
                serde_json::json!({"out": self.out, "quantization": q.name(),
                    "source_bytes": before, "bytes": after, "tensors": by_type, "seconds": seconds})
            );
        } else {
            println!(
                "wrote {} ({q}): {:.1} MiB from {:.1} MiB in {seconds:.1} s; tensors by block type: {}",
                self.out.display(),
                after as f64 / 1048576.0,
                before as f64 / 1048576.0,
                by_type
                    .iter()
                    .map(|(k, v)| format!("{k} {v}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        Ok(0)
    }
}
