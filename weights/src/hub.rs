//! Resolving a model by Hugging Face repo id (default `allenai/GraspMolmo`) or local folder, with
//! the standard hub cache (`HF_HUB_CACHE`, else `HF_HOME/hub`, else `~/.cache/huggingface/hub`), so
//! models fetched by the Python tools are found; `HF_HUB_OFFLINE=1` never touches the network.
//! Downloads go to `HF_ENDPOINT` (default huggingface.co) with `HF_TOKEN` (or the token file),
//! through [`crate::http`] (system certificates, `SSL_CERT_FILE`, `HTTPS_PROXY` / `NO_PROXY`).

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
    let offline = offline();
    let mut remote: Option<Remote> = None;
    let mut fetch = |file: &str, required: bool| -> Result<Option<PathBuf>> {
        if let Some(p) = cached_file(&cache, &repo, file) {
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
        if remote.is_none() {
            let client = crate::http::HttpClient::from_env()
                .map_err(|e| hub_error(repo_id, revision, file, e.to_string()))?;
            remote = Some(Remote {
                client,
                endpoint: endpoint(),
                token: std::env::var("HF_TOKEN")
                    .ok()
                    .filter(|t| !t.trim().is_empty())
                    .or_else(|| cache.token()),
            });
        }
        let Some(remote) = remote.as_ref() else {
            unreachable!("remote was just set")
        };
        match remote.download(&cache, &repo, file) {
            Ok(p) => Ok(Some(p)),
            Err(Download::NotFound) if !required => Ok(None),
            Err(e) => Err(hub_error(
                repo_id,
                revision,
                file,
                format!(
                    "download from {} failed ({e}); without network, fetch the model elsewhere into the hub \
                     cache ({}; HF_HUB_CACHE / HF_HOME) and set HF_HUB_OFFLINE=1, or pass a local folder",
                    remote.endpoint,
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

/// The hub's address: `HF_ENDPOINT` (a mirror), else huggingface.co.
pub fn endpoint() -> String {
    std::env::var("HF_ENDPOINT")
        .ok()
        .map(|e| e.trim().trim_end_matches('/').to_string())
        .filter(|e| !e.is_empty())
        .unwrap_or_else(|| "https://huggingface.co".to_string())
}

/// A cached file of `repo` at its revision: through `refs/<revision>`, or directly under
/// `snapshots/<revision>` when the revision is a commit hash.
fn cached_file(cache: &Cache, repo: &Repo, file: &str) -> Option<PathBuf> {
    if let Some(p) = cache.repo(repo.clone()).get(file) {
        return Some(p);
    }
    let rev = repo.revision();
    let is_commit = rev.len() == 40 && rev.bytes().all(|b| b.is_ascii_hexdigit());
    let p = cache
        .path()
        .join(repo.folder_name())
        .join("snapshots")
        .join(rev)
        .join(file);
    (is_commit && p.is_file()).then_some(p)
}

/// The hub over HTTP, for files missing from the cache.
struct Remote {
    client: crate::http::HttpClient,
    endpoint: String,
    token: Option<String>,
}

/// Why a hub file could not be downloaded.
#[derive(Debug, thiserror::Error)]
enum Download {
    #[error("the repository has no such file (HTTP 404)")]
    NotFound,
    #[error(transparent)]
    Http(#[from] crate::http::HttpError),
    #[error("{0}")]
    Other(String),
}

impl Remote {
    /// Downloads `file` into the cache in the layout of the Python tools (`blobs/<etag>`,
    /// `snapshots/<commit>/<file>` linking to it, `refs/<revision>`), as huggingface_hub does:
    /// a ranged GET without redirects gives the commit and etag, then the content follows any
    /// redirect (LFS files live on a CDN). The blob is written to a temporary file and renamed,
    /// and checked against its sha256 when the etag is one.
    fn download(
        &self,
        cache: &Cache,
        repo: &Repo,
        file: &str,
    ) -> std::result::Result<PathBuf, Download> {
        let url = format!(
            "{}/{}/resolve/{}/{file}",
            self.endpoint,
            repo_url_path(repo),
            repo.revision().replace('/', "%2F")
        );
        let auth = self.token.as_ref().map(|t| format!("Bearer {t}"));
        let mut headers = vec![("Range", "bytes=0-0")];
        if let Some(a) = &auth {
            headers.push(("Authorization", a.as_str()));
        }
        // Metadata: follow relative redirects only (a renamed repo), stop at a CDN redirect.
        let mut meta_url = url.clone();
        let meta = loop {
            let resp = match self.client.request("GET", &meta_url, &headers) {
                Err(crate::http::HttpError::Status { status: 404, .. }) => {
                    return Err(Download::NotFound)
                }
                other => other?,
            };
            let relative = resp.header("Location").is_some_and(|l| l.starts_with('/'));
            match crate::http::redirect_target(&meta_url, &resp)? {
                Some(next) if relative => meta_url = next,
                _ => break resp,
            }
        };
        let commit = meta
            .header("X-Repo-Commit")
            .map(str::to_string)
            .ok_or_else(|| {
                Download::Other(format!(
                    "{url}: no X-Repo-Commit header (not a hub server?)"
                ))
            })?;
        let etag = meta
            .header("X-Linked-Etag")
            .or_else(|| meta.header("ETag"))
            .map(|e| e.trim_start_matches("W/").trim_matches('"').to_string())
            .filter(|e| !e.is_empty() && !e.contains(['/', '\\', '.']))
            .ok_or_else(|| Download::Other(format!("{url}: no usable ETag header")))?;
        let content_url = crate::http::redirect_target(&meta_url, &meta)?.unwrap_or(url.clone());
        drop(meta);
        let root = cache.path().join(repo.folder_name());
        let blob = root.join("blobs").join(&etag);
        let pointer = root.join("snapshots").join(&commit).join(file);
        let io = |p: &Path, e: std::io::Error| Download::Other(format!("{}: {e}", p.display()));
        if !blob.is_file() {
            let dir = root.join("blobs");
            std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
            let mut get_headers = vec![];
            if let Some(a) = &auth {
                get_headers.push(("Authorization", a.as_str()));
            }
            let resp = self.client.get(&content_url, &get_headers)?;
            let len = resp
                .header("Content-Length")
                .and_then(|v| v.parse::<u64>().ok());
            let expect_sha = (etag.len() == 64 && etag.bytes().all(|b| b.is_ascii_hexdigit()))
                .then(|| etag.to_ascii_lowercase());
            crate::fsutil::download_to(resp.into_reader(), &blob, len, file, expect_sha.as_deref())
                .map_err(|e| Download::Other(e.to_string()))?;
        }
        if let Some(dir) = pointer.parent() {
            std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        }
        if !pointer.exists() {
            link_or_copy(&blob, &pointer).map_err(|e| io(&pointer, e))?;
        }
        if repo.revision() != commit {
            cache
                .repo(repo.clone())
                .create_ref(&commit)
                .map_err(|e| io(&root.join("refs"), e))?;
        }
        Ok(pointer)
    }
}

/// `owner/name` for models, `datasets/owner/name` and `spaces/owner/name` otherwise.
fn repo_url_path(repo: &Repo) -> String {
    let folder = repo.folder_name();
    let (kind, id) = folder.split_once("--").unwrap_or(("models", &folder));
    let id = id.replacen("--", "/", 1);
    match kind {
        "models" => id,
        other => format!("{other}/{id}"),
    }
}

/// The snapshot entry: a relative symlink to the blob as the Python tools make it, or a copy
/// where links are not allowed.
fn link_or_copy(blob: &Path, pointer: &Path) -> std::io::Result<()> {
    #[cfg(unix)]
    {
        let depth = pointer
            .strip_prefix(
                blob.parent()
                    .and_then(Path::parent)
                    .unwrap_or(Path::new("")),
            )
            .map(|p| p.components().count().saturating_sub(1))
            .unwrap_or(0);
        let mut rel = PathBuf::new();
        for _ in 0..depth {
            rel.push("..");
        }
        rel.push("blobs");
        rel.push(blob.file_name().unwrap_or_default());
        if std::os::unix::fs::symlink(&rel, pointer).is_ok() {
            return Ok(());
        }
    }
    let tmp = pointer.with_extension(format!("{}.partial", std::process::id()));
    std::fs::copy(blob, &tmp)?;
    std::fs::rename(&tmp, pointer)
}
