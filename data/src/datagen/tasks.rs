//! The task side of generated data (§3.4, §5.7, §5.8): `tasks.json`'s candidate grasps with their
//! tasks (the built-in library's, or a released file's), the annotated library and the match
//! sets that task matching builds from them.

use std::collections::{BTreeMap, BTreeSet};

use super::assets::ProceduralAsset;

/// One candidate grasp of a category in `tasks.json` (§3.4) with its tasks.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TaskGrasp {
    pub key: String,
    /// `info.natural_language`.
    pub description: String,
    pub tasks: Vec<String>,
}

/// `tasks.json`: category -> candidate grasps.
pub type Tasks = BTreeMap<String, Vec<TaskGrasp>>;

/// The annotated library (§5.8 step 1): per `(category, object id)` the grasp descriptions that
/// occur in any obs.
pub type AnnotatedLibrary = BTreeMap<(String, String), BTreeSet<String>>;

/// Match sets (§5.8 step 4): per `(category, object id, candidate description)` the annotated
/// descriptions that describe the same grasp.
pub type MatchSets = BTreeMap<(String, String, String), BTreeSet<String>>;

/// The tasks of the procedural assets: one candidate grasp per part, its description the
/// part's grasp description.
pub fn builtin_tasks(assets: &[ProceduralAsset]) -> Tasks {
    let mut out = Tasks::new();
    for a in assets {
        let grasps = out.entry(a.category.to_string()).or_default();
        for (p, (d, t)) in a.grasp_descriptions.iter().zip(&a.tasks).enumerate() {
            if t.is_empty() || grasps.iter().any(|g| &g.description == d) {
                continue;
            }
            grasps.push(TaskGrasp {
                key: format!("grasp_{p}"),
                description: d.clone(),
                tasks: t.iter().map(|s| s.to_string()).collect(),
            });
        }
    }
    out
}

/// `tasks.json` text (§3.4).
pub fn tasks_json(tasks: &Tasks) -> String {
    let v: serde_json::Map<String, serde_json::Value> = tasks
        .iter()
        .map(|(c, grasps)| {
            let g: serde_json::Map<String, serde_json::Value> = grasps
                .iter()
                .map(|g| {
                    (
                        g.key.clone(),
                        serde_json::json!({
                            "info": {"natural_language": g.description},
                            "tasks": g.tasks.iter().map(|t| serde_json::json!({"text": t})).collect::<Vec<_>>(),
                        }),
                    )
                })
                .collect();
            (c.clone(), serde_json::Value::Object(g))
        })
        .collect();
    serde_json::to_string_pretty(&serde_json::Value::Object(v)).unwrap_or_default()
}
