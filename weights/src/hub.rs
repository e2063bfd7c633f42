//! Resolving a model by Hugging Face repo id (default `allenai/GraspMolmo`) or local folder, with
//! the standard hub cache (`HF_HUB_CACHE`, else `HF_HOME/hub`, else `~/.cache/huggingface/hub`), so
//! models fetched by the Python tools are found; `HF_HUB_OFFLINE=1` never touches the network.

use std::path::{Path, PathBuf};

use hf_hub::{Cache, Repo, RepoType};

use crate::{Result, WeightsError};

/// The model GraspMolmo's predictor loads by default.
pub const DEFAULT_REPO: &str = "allenai/GraspMolmo";

/// Files of a model directory besides the weights; the preprocessor config is optional.
const REQUIRED: [&str; 2] = ["config.json", "tokenizer.json"];
const OPTIONAL: [&str; 1] = ["preprocessor_config.json"];

/// Where a model comes from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelSource {
    Dir(PathBuf),
    Hub { repo: String, revision: String },
}

impl ModelSource {
    /// An existing folder is a local model; anything else of the form `owner/name` is a repo id.
    pub fn parse(spec: &str, revision: Option<&str>) -> Self {
        let path = Path::new(spec);
        let looks_like_repo = spec.matches('/').count() == 1 && !spec.starts_with(['.', '/', '~']);
        if path.exists() || !looks_like_repo {
            ModelSource::Dir(path.to_path_buf())
        } else {
            ModelSource::Hub {
                repo: spec.to_string(),
                revision: revision.unwrap_or("main").to_string(),
            }
        }
    }
}

/// The hub cache folder the environment selects.
pub fn cache_dir() -> PathBuf {
    match std::env::var_os("HF_HUB_CACHE") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => Cache::from_env().path().clone(),
    }
}

/// True when `HF_HUB_OFFLINE` is set to 1/true/yes/on.
pub fn offline() -> bool {
    std::env::var("HF_HUB_OFFLINE")
        .is_ok_and(|v| matches!(v.to_ascii_lowercase().as_str(), "1" | "true" | "yes" | "on"))
}

fn hub_error(repo: &str, revision: &str, file: &str, reason: String) -> WeightsError {
    WeightsError::Hub {
        repo: repo.into(),
        revision: revision.into(),
        file: file.into(),
        reason,
    }
}

/// Checks that `dir` is a model folder (it exists and holds `config.json`), so that a wrong path
/// is reported as such rather than as the first file a loader happens to open.
pub fn check_model_dir(dir: &Path) -> Result<()> {
    let not = |reason: String| WeightsError::NotAModel {
        dir: dir.to_path_buf(),
        reason,
    };
    if !dir.exists() {
        return Err(not("does not exist (pass a model folder or a Hugging Face repo id such as allenai/GraspMolmo)".into()));
    }
    if !dir.is_dir() {
        return Err(not(
            "is not a folder (pass the folder holding config.json, not a file in it)".into(),
        ));
    }
    if !dir.join("config.json").is_file() {
        return Err(not(format!(
            "is not a model: it has no config.json (a model folder holds {} and model.safetensors or its .index.json)",
            REQUIRED.join(", ")
        )));
    }
    Ok(())
}

/// A folder holding every file of the model: the folder itself (checked with
/// [`check_model_dir`]), or the hub snapshot (downloaded with a progress bar when missing and
/// the network is allowed).
pub fn resolve(source: &ModelSource) -> Result<PathBuf> {
    let (repo_id, revision) = match source {
        ModelSource::Dir(d) => {
            check_model_dir(d)?;
            return Ok(d.clone());
        }
        ModelSource::Hub { repo, revision } => (repo.as_str(), revision.as_str()),
    };
    let cache = Cache::new(cache_dir());
    let repo = Repo::with_revision(repo_id.to_string(), RepoType::Model, revision.to_string());
    let cached = cache.repo(repo.clone());
    let offline = offline();
    let mut api = None;
    let mut fetch = |file: &str, required: bool| -> Result<Option<PathBuf>> {
        if let Some(p) = cached.get(file) {
            return Ok(Some(p));
        }
        if offline {
            if !required {
                return Ok(None);
            }
            return Err(hub_error(
                repo_id,
                revision,
                file,
                format!(
                    "it is not in the hub cache at {} and HF_HUB_OFFLINE is set. Fetch it with \
                     `huggingface-cli download {repo_id} --revision {revision}` (or unset HF_HUB_OFFLINE), \
                     or point HF_HUB_CACHE / HF_HOME at a cache that has it, or pass a local folder",
                    cache.path().display()
                ),
            ));
        }
        if api.is_none() {
            let built = hf_hub::api::sync::ApiBuilder::from_cache(cache.clone())
                .with_progress(true)
                .build()
                .map_err(|e| hub_error(repo_id, revision, file, e.to_string()))?;
            api = Some(built.repo(repo.clone()));
        }
        let Some(api) = api.as_ref() else {
            unreachable!("api was just built")
        };
        match api.get(file) {
            Ok(p) => Ok(Some(p)),
            Err(_) if !required => Ok(None),
            Err(e) => Err(hub_error(
                repo_id,
                revision,
                file,
                format!(
                    "download failed ({e}); without network, fetch the model elsewhere into the hub \
                     cache ({}; HF_HUB_CACHE / HF_HOME) and set HF_HUB_OFFLINE=1, or pass a local folder",
                    cache.path().display()
                ),
            )),
        }
    };
    let mut first = None;
    for f in REQUIRED {
        let p = fetch(f, true)?.ok_or_else(|| hub_error(repo_id, revision, f, "missing".into()))?;
        first.get_or_insert(p);
    }
    for f in OPTIONAL {
        fetch(f, false)?;
    }
    if let Some(index) = fetch(crate::checkpoint::INDEX_FILE, false)? {
        let text = std::fs::read_to_string(&index).map_err(|source| WeightsError::Io {
            path: index.clone(),
            source,
        })?;
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| WeightsError::BadIndex {
                path: index.clone(),
                reason: e.to_string(),
            })?;
        let mut shards: Vec<String> = v["weight_map"]
            .as_object()
            .map(|m| {
                m.values()
                    .filter_map(|s| s.as_str().map(String::from))
                    .collect()
            })
            .unwrap_or_default();
        shards.sort();
        shards.dedup();
        for s in shards {
            fetch(&s, true)?;
        }
    } else {
        fetch(crate::checkpoint::SINGLE_FILE, true)?;
    }
    let config = first.unwrap_or_default();
    Ok(config.parent().map(Path::to_path_buf).unwrap_or_default())
}
