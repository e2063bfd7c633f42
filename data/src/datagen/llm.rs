//! Task-to-grasp matching by an LLM (§5.8 steps 3-4) through an OpenAI-compatible
//! `/chat/completions` endpoint: one query per (object, candidate grasp), strict JSON output,
//! sent `batch` at a time in parallel, every answer appended to a JSONL cache as it arrives (a
//! rerun sends only what is missing). Answers are keyed by the query's `custom_id`, not the
//! model's echo, and only verbatim copies of the offered descriptions are kept.

use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use super::tasks::{AnnotatedLibrary, MatchSets, Tasks};
use crate::{DataError, Result};

/// Where and how to ask.
#[derive(Debug, Clone, PartialEq)]
pub struct LlmConfig {
    /// Base URL, e.g. `https://api.openai.com/v1`; `/chat/completions` is appended.
    pub url: String,
    pub model: String,
    pub api_key: Option<String>,
    /// Requests in flight at once.
    pub batch: usize,
    /// The JSONL cache of answers.
    pub cache: PathBuf,
    pub timeout_s: u64,
}

const SYSTEM_PROMPT: &str = "You are an expert in linguistics and robotics. You are given the \
description of a candidate grasp on an object and a list of annotated grasp descriptions of the \
same object. Return every annotated description that describes a grasp on a similar part of the \
object in a similar manner as the candidate (for example, \"midpoint of the mug handle\" matches \
\"mug handle\"). Copy the matching descriptions verbatim. Return an empty list if none match. \
Echo the candidate description.";

/// One query: `custom_id` = `<Category>_<objId>___<candidate>`.
#[derive(Debug, Clone, PartialEq)]
pub struct Query {
    pub custom_id: String,
    pub category: String,
    pub object_id: String,
    pub candidate: String,
    pub annotated: Vec<String>,
}

/// The queries of §5.8 step 3, in a fixed order.
pub fn queries(tasks: &Tasks, library: &AnnotatedLibrary) -> Vec<Query> {
    let mut out = Vec::new();
    for ((category, object_id), descriptions) in library {
        for g in tasks.get(category).into_iter().flatten() {
            out.push(Query {
                custom_id: format!("{category}_{object_id}___{}", g.description),
                category: category.clone(),
                object_id: object_id.clone(),
                candidate: g.description.clone(),
                annotated: descriptions.iter().cloned().collect(),
            });
        }
    }
    out
}

/// The user message of a query (§5.8 step 3).
pub fn user_message(q: &Query) -> String {
    let mut s = format!(
        "The object is a(n) {}. The candidate grasp description is: \"{}\". The annotated grasp descriptions are:",
        q.category, q.candidate
    );
    for d in &q.annotated {
        s.push_str("\n- ");
        s.push_str(d);
    }
    s
}

/// The request body of a query.
pub fn request_body(model: &str, q: &Query) -> serde_json::Value {
    serde_json::json!({
        "model": model,
        "max_tokens": 8192,
        "messages": [
            {"role": "system", "content": SYSTEM_PROMPT},
            {"role": "user", "content": user_message(q)},
        ],
        "response_format": {
            "type": "json_schema",
            "json_schema": {
                "name": "grasp_match",
                "strict": true,
                "schema": {
                    "type": "object",
                    "properties": {
                        "candidate_grasp_desc": {"type": "string"},
                        "matching_grasp_descs": {"type": "array", "items": {"type": "string"}},
                    },
                    "required": ["candidate_grasp_desc", "matching_grasp_descs"],
                    "additionalProperties": false,
                },
            },
        },
    })
}

fn llm_error(url: &str, what: impl std::fmt::Display) -> DataError {
    DataError::Datagen(format!("LLM matching at {url}: {what}"))
}

/// Reads the cache: custom_id -> matching descriptions (a torn last line is ignored).
fn read_cache(path: &Path) -> BTreeMap<String, Vec<String>> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return BTreeMap::new();
    };
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| {
            let id = v.get("custom_id")?.as_str()?.to_string();
            let m = v
                .get("matching_grasp_descs")?
                .as_array()?
                .iter()
                .filter_map(|d| d.as_str().map(str::to_string))
                .collect();
            Some((id, m))
        })
        .collect()
}

/// Asks one query; `Ok(None)` when the answer is not the requested JSON (skipped, as the
/// reference skips malformed lines, and asked again on the next run).
fn ask(agent: &ureq::Agent, cfg: &LlmConfig, q: &Query) -> Result<Option<Vec<String>>> {
    let url = format!("{}/chat/completions", cfg.url.trim_end_matches('/'));
    let mut req = agent.post(&url).set("Content-Type", "application/json");
    if let Some(k) = &cfg.api_key {
        req = req.set("Authorization", &format!("Bearer {k}"));
    }
    let body = request_body(&cfg.model, q).to_string();
    let resp = req.send_string(&body).map_err(|e| match e {
        ureq::Error::Status(code, r) => llm_error(
            &url,
            format!(
                "{} answered HTTP {code}: {}",
                q.custom_id,
                r.into_string()
                    .unwrap_or_default()
                    .chars()
                    .take(300)
                    .collect::<String>()
            ),
        ),
        other => llm_error(&url, format!("{}: {other}", q.custom_id)),
    })?;
    let text = resp
        .into_string()
        .map_err(|e| llm_error(&url, format!("{}: {e}", q.custom_id)))?;
    let content = serde_json::from_str::<serde_json::Value>(&text)
        .ok()
        .and_then(|v| {
            v.pointer("/choices/0/message/content")
                .and_then(|c| c.as_str())
                .map(str::to_string)
        });
    let Some(content) = content else {
        tracing::warn!(custom_id = %q.custom_id, "the LLM's reply is not a chat completion; skipped");
        return Ok(None);
    };
    let Ok(answer) = serde_json::from_str::<serde_json::Value>(&content) else {
        tracing::warn!(custom_id = %q.custom_id, "the LLM's answer is not JSON; skipped");
        return Ok(None);
    };
    let Some(list) = answer
        .get("matching_grasp_descs")
        .and_then(|m| m.as_array())
    else {
        tracing::warn!(custom_id = %q.custom_id, "the LLM's answer has no matching_grasp_descs; skipped");
        return Ok(None);
    };
    let mut kept = Vec::new();
    for d in list.iter().filter_map(|d| d.as_str()) {
        if q.annotated.iter().any(|a| a == d) {
            kept.push(d.to_string());
        } else {
            tracing::warn!(custom_id = %q.custom_id, returned = d, "not one of the offered descriptions; dropped");
        }
    }
    Ok(Some(kept))
}

/// Match sets by the LLM, with the cache; returns them and the number of requests sent.
pub fn llm_matches(
    cfg: &LlmConfig,
    tasks: &Tasks,
    library: &AnnotatedLibrary,
) -> Result<(MatchSets, usize)> {
    let all = queries(tasks, library);
    let cached = read_cache(&cfg.cache);
    let todo: Vec<&Query> = all
        .iter()
        .filter(|q| !cached.contains_key(&q.custom_id))
        .collect();
    let answers: Mutex<BTreeMap<String, Vec<String>>> = Mutex::new(cached);
    if let Some(dir) = cfg.cache.parent() {
        std::fs::create_dir_all(dir).map_err(|e| llm_error(&cfg.url, e))?;
    }
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&cfg.cache)
        .map_err(|e| llm_error(&cfg.url, format!("{}: {e}", cfg.cache.display())))?;
    let file = Mutex::new(file);
    let agent = ureq::AgentBuilder::new()
        .timeout(std::time::Duration::from_secs(cfg.timeout_s.max(1)))
        .build();
    let mut sent = 0;
    for chunk in todo.chunks(cfg.batch.max(1)) {
        sent += chunk.len();
        let results: Vec<Result<()>> = std::thread::scope(|s| {
            let handles: Vec<_> = chunk
                .iter()
                .map(|q| {
                    let (agent, answers, file) = (&agent, &answers, &file);
                    s.spawn(move || -> Result<()> {
                        let Some(m) = ask(agent, cfg, q)? else {
                            return Ok(());
                        };
                        let line = serde_json::json!({
                            "custom_id": q.custom_id,
                            "matching_grasp_descs": m,
                        });
                        if let Ok(mut f) = file.lock() {
                            writeln!(f, "{line}")
                                .and_then(|_| f.flush())
                                .map_err(|e| llm_error(&cfg.url, e))?;
                        }
                        if let Ok(mut a) = answers.lock() {
                            a.insert(q.custom_id.clone(), m);
                        }
                        Ok(())
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join()
                        .unwrap_or_else(|_| Err(llm_error(&cfg.url, "a request thread panicked")))
                })
                .collect()
        });
        for r in results {
            r?;
        }
    }
    let answers = answers.into_inner().unwrap_or_default();
    let mut out = MatchSets::new();
    for q in &all {
        if let Some(m) = answers.get(&q.custom_id).filter(|m| !m.is_empty()) {
            out.insert(
                (q.category.clone(), q.object_id.clone(), q.candidate.clone()),
                m.iter().cloned().collect::<BTreeSet<String>>(),
            );
        }
    }
    Ok((out, sent))
}
