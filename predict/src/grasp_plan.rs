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
    #[derive(serde::Deserialize)]
    #[serde(untagged)]
    enum Predictions {
        Many(Vec<Prediction>),
        One(Box<Prediction>),
    }
    let bad = |why: String| InferError::Argument {
        what: "prediction",
        why: format!("{source}: {why}"),
    };
    let read = Predictions::deserialize(prediction).map_err(|e| {
        bad(format!(
            "not a prediction of `graspmolmo predict --json`: {e}"
        ))
    })?;
    let p = match read {
        Predictions::Many(v) => v
            .into_iter()
            .next()
            .ok_or_else(|| bad("an empty list".into()))?,
        Predictions::One(p) => *p,
    };
    match p.outcome {
        Outcome::Chosen { pose, .. } => {
            isometry(&pose, "chosen grasp pose").map_err(|e| bad(e.to_string()))
        }
        Outcome::NoPoint { .. } => Err(bad(
            "no chosen grasp (outcome no_point): nothing to execute".into(),
        )),
    }
}
