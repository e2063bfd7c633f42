//! The paper's datasets as training sources: PRISM (`kind = "prism"`: §3.10's CoT samples, one
//! per CSV row, the scene read from its tar when the example is used) and TaskGrasp-Image
//! (`kind = "taskgrasp-image"`: §3.13's samples for the split's training whitelist, the last
//! positive per (object, task) unless `all_positives`).

use std::path::{Path, PathBuf};

use graspmolmo_data::datasets::prism::{self, Prism, PrismRow, PrismTarget, Split};
use graspmolmo_data::datasets::taskgrasp::{Positives, TaskGraspImage, TgTrainExample};

use crate::data::{Dataset, Example, ImageSource, Message, SplitMix64};
use crate::{Result, TrainError};

/// PRISM rows of one split; each example reads its scene's view from the tar.
#[derive(Debug)]
pub struct PrismSource {
    name: String,
    data: Prism,
    rows: Vec<PrismRow>,
    target: PrismTarget,
}

impl PrismSource {
    pub fn open(name: &str, root: &Path, split: Split, target: PrismTarget) -> Result<Self> {
        let data = Prism::open(root)?;
        let rows = data.rows(split)?;
        if rows.is_empty() {
            return Err(TrainError::Data {
                source_name: name.into(),
                reason: format!("{} has no rows", data.csv_path(split).display()),
            });
        }
        Ok(Self {
            name: name.into(),
            data,
            rows,
            target,
        })
    }
}

impl Dataset for PrismSource {
    fn name(&self) -> &str {
        &self.name
    }
    fn len(&self) -> usize {
        self.rows.len()
    }
    fn get(&self, index: usize) -> Result<Example> {
        let row = &self.rows[index % self.rows.len()];
        let bad = |reason: String| TrainError::Example {
            source_name: self.name.clone(),
            index,
            reason,
        };
        let view = self
            .data
            .scene(&row.scene_path)
            .and_then(|s| s.view(&row.view_id))
            .map_err(|e| bad(e.to_string()))?;
        let obs = view
            .obs_index(&row.obs_id)
            .map(|i| &view.obs[i])
            .ok_or_else(|| {
                bad(format!(
                    "{}/{} has no {}",
                    row.scene_path, row.view_id, row.obs_id
                ))
            })?;
        let target = prism::training_target(row, obs, view.rgb.width, view.rgb.height, self.target);
        Ok(Example {
            messages: vec![Message {
                prompt: self.target.prompt(row, obs),
                target,
            }],
            image: ImageSource::Decoded(view.rgb),
            style: Some("pointing".into()),
        })
    }
}

/// TaskGrasp-Image training examples, computed once when the source opens.
#[derive(Debug)]
pub struct TaskGraspSource {
    name: String,
    root: PathBuf,
    examples: Vec<TgTrainExample>,
}

impl TaskGraspSource {
    /// `splits_final/<mode>/<fold>/train_split.txt` is the whitelist.
    pub fn open(
        name: &str,
        root: &Path,
        mode: &str,
        fold: u32,
        all_positives: bool,
    ) -> Result<Self> {
        let data = TaskGraspImage::open(root)?;
        let whitelist = data.split(mode, fold)?.train_pairs;
        let positives = if all_positives {
            Positives::All
        } else {
            Positives::Last
        };
        let examples =
            data.training_examples(&whitelist, positives)
                .map_err(|e| TrainError::Data {
                    source_name: name.into(),
                    reason: e.to_string(),
                })?;
        if examples.is_empty() {
            return Err(TrainError::Data {
                source_name: name.into(),
                reason: format!(
                    "{}: no training example for split {mode}/{fold}",
                    root.display()
                ),
            });
        }
        Ok(Self {
            name: name.into(),
            root: root.to_path_buf(),
            examples,
        })
    }
}

impl Dataset for TaskGraspSource {
    fn name(&self) -> &str {
        &self.name
    }
    fn len(&self) -> usize {
        self.examples.len()
    }
    fn get(&self, index: usize) -> Result<Example> {
        let e = &self.examples[index % self.examples.len()];
        Ok(Example {
            image: ImageSource::File(self.root.join(&e.image)),
            messages: vec![Message {
                prompt: e.prompt.clone(),
                target: e.target.clone(),
            }],
            style: Some("pointing".into()),
        })
    }
}

/// A PixMo set (`kind = "pixmo-..."`): each parquet row is one conversation about one image of
/// the `images` cache, formatted as Molmo does with the trainer's seeded draws. A row whose
/// image was not fetched (or fails to decode) fails that example, which training skips and counts.
#[derive(Debug)]
pub struct PixmoSource {
    name: String,
    set: graspmolmo_data::datasets::pixmo::PixmoSet,
    images: PathBuf,
    format: graspmolmo_data::datasets::pixmo::FormatOptions,
}

impl PixmoSource {
    pub fn open(
        name: &str,
        kind: graspmolmo_data::datasets::pixmo::PixmoKind,
        path: &Path,
        split: Option<&str>,
        images: &Path,
        style: Option<&str>,
        transcripts: bool,
    ) -> Result<Self> {
        let set = graspmolmo_data::datasets::pixmo::PixmoSet::open(kind, path, split)?;
        if set.is_empty() {
            return Err(TrainError::Data {
                source_name: name.into(),
                reason: format!("{} has no rows", path.display()),
            });
        }
        Ok(Self {
            name: name.into(),
            set,
            images: images.to_path_buf(),
            format: graspmolmo_data::datasets::pixmo::FormatOptions {
                style: style.unwrap_or(kind.default_style()).to_string(),
                transcripts,
            },
        })
    }
}

impl Dataset for PixmoSource {
    fn name(&self) -> &str {
        &self.name
    }
    fn len(&self) -> usize {
        self.set.len()
    }
    fn get(&self, index: usize) -> Result<Example> {
        self.get_with(index, &mut SplitMix64(index as u64))
    }
    fn get_with(&self, index: usize, rng: &mut SplitMix64) -> Result<Example> {
        let bad = |reason: String| TrainError::Example {
            source_name: self.name.clone(),
            index,
            reason,
        };
        let row = self.set.row(index % self.set.len())?;
        let path =
            crate::data::images::lookup(&self.images, &row.image_url, row.image_sha256.as_deref())
                .ok_or_else(|| {
                    bad(format!(
                        "image {} is not in the cache {} (run graspmolmo-train fetch-images)",
                        row.image_url,
                        self.images.display()
                    ))
                })?;
        let size = match self.set.kind {
            graspmolmo_data::datasets::pixmo::PixmoKind::Count => Some(
                image::image_dimensions(&path)
                    .map(|(w, h)| (w as usize, h as usize))
                    .map_err(|e| bad(format!("{}: {e}", path.display())))?,
            ),
            _ => None,
        };
        let conv = row
            .conversation(self.set.kind, &self.format, size, rng)
            .map_err(bad)?;
        Ok(Example {
            image: ImageSource::File(path),
            messages: conv
                .turns
                .into_iter()
                .map(|(prompt, target)| Message { prompt, target })
                .collect(),
            // The style prefix is already on the prompt.
            style: None,
        })
    }
}

/// A question/answer parquet set (`kind = "parquet-qa"`, the academic group): configurable
/// columns, images stored in the rows or fetched by URL; every question gets the set's style
/// prefix (`vqa2: ...`), as Molmo's `demo_or_style` gives non-demo styles.
#[derive(Debug)]
pub struct ParquetQaSource {
    name: String,
    set: graspmolmo_data::datasets::parquet::QaSet,
    images: Option<PathBuf>,
    style: String,
}

impl ParquetQaSource {
    pub fn open(
        name: &str,
        path: &Path,
        split: Option<&str>,
        columns: (&str, &str, &str),
        images: Option<&Path>,
        style: &str,
    ) -> Result<Self> {
        let set = graspmolmo_data::datasets::parquet::QaSet::open(
            path, split, columns.0, columns.1, columns.2,
        )?;
        if set.is_empty() {
            return Err(TrainError::Data {
                source_name: name.into(),
                reason: format!("{} has no rows", path.display()),
            });
        }
        Ok(Self {
            name: name.into(),
            set,
            images: images.map(Path::to_path_buf),
            style: style.into(),
        })
    }
}

impl Dataset for ParquetQaSource {
    fn name(&self) -> &str {
        &self.name
    }
    fn len(&self) -> usize {
        self.set.len()
    }
    fn get(&self, index: usize) -> Result<Example> {
        use graspmolmo_data::datasets::parquet::RowImage;
        let row = self.set.row(index % self.set.len())?;
        let image = match row.image {
            RowImage::Bytes(b) => ImageSource::Encoded(b),
            RowImage::Url { url, sha256 } => {
                let found = self
                    .images
                    .as_deref()
                    .and_then(|c| crate::data::images::lookup(c, &url, sha256.as_deref()));
                ImageSource::File(found.ok_or_else(|| TrainError::Example {
                    source_name: self.name.clone(),
                    index,
                    reason: format!("image {url} is not in the images cache (run graspmolmo-train fetch-images)"),
                })?)
            }
        };
        Ok(Example {
            image,
            messages: vec![Message {
                prompt: graspmolmo_data::formatter::with_prefix(
                    Some(&format!("{}:", self.style)),
                    &row.question,
                ),
                target: row.answer,
            }],
            style: None,
        })
    }
}
