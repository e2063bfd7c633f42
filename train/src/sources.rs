//! The paper's datasets as training sources: PRISM (`kind = "prism"`: §3.10's CoT samples, one
//! per CSV row, the scene read from its tar when the example is used) and TaskGrasp-Image
//! (`kind = "taskgrasp-image"`: §3.13's samples for the split's training whitelist, the last
//! positive per (object, task) unless `all_positives`).

use std::path::{Path, PathBuf};

use graspmolmo_data::datasets::prism::{self, Prism, PrismRow, Split};
use graspmolmo_data::datasets::taskgrasp::{Positives, TaskGraspImage, TgTrainExample};

use crate::data::{Dataset, Example, ImageSource, Message};
use crate::{Result, TrainError};

/// PRISM rows of one split; each example reads its scene's view from the tar.
#[derive(Debug)]
pub struct PrismSource {
    name: String,
    data: Prism,
    rows: Vec<PrismRow>,
    cot: bool,
}

impl PrismSource {
    pub fn open(name: &str, root: &Path, split: Split, cot: bool) -> Result<Self> {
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
            cot,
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
        let target = prism::training_target(row, obs, view.rgb.width, view.rgb.height, self.cot);
        Ok(Example {
            messages: vec![Message {
                prompt: row.prompt(),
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
