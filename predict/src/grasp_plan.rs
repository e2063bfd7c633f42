//! From a prediction to the grasp a robot executes: the chosen camera-frame grasp of a
//! `predict --json` answer (`graspmolmo_robot::grasp` plans it, `graspmolmo_robot::execute` runs
//! the plan). Shared by `execute` and the service's `/v1/plan`.

use graspmolmo_robot::calibration::isometry;
use nalgebra::Isometry3;

use serde::Deserialize;

use crate::{InferError, Outcome, Prediction};

/// The chosen camera-frame grasp of a prediction (`predict --json`'s object, or the first of
/// its list); `source` (a file or a request field) prefixes the error when it is not a
/// prediction, has no chosen grasp, or its pose is not rigid.
pub fn chosen_grasp(
    prediction: &serde_json::Value,
    source: &str,
) -> Result<Isometry3<f64>, InferError> {
    let bad = |why: String| InferError::Argument {
        what: "prediction",
        why: format!("{source}: {why}"),
    };
    // A list (several tasks): its first prediction, the only one read.
    let first = match prediction {
        serde_json::Value::Array(v) => v.first().ok_or_else(|| bad("an empty list".into()))?,
        v => v,
    };
    let p = Prediction::deserialize(first).map_err(|e| {
        bad(format!(
            "not a prediction of `graspmolmo predict --json`: {e}"
        ))
    })?;
    match p.outcome {
        Outcome::Chosen { pose, .. } => {
            isometry(&pose, "chosen grasp pose").map_err(|e| bad(e.to_string()))
        }
        Outcome::NoPoint { .. } => Err(bad(
            "no chosen grasp (outcome no_point): nothing to execute".into(),
        )),
    }
}
