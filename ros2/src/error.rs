//! The node's errors: bad input on a topic (published as a diagnostic, the node goes on), no
//! complete frame for a task, names and DDS entities that cannot be made (the node does not
//! start), and the predictor's own errors.

use graspmolmo_predict::InferError;

#[derive(Debug, thiserror::Error)]
pub enum Ros2Error {
    /// A message that cannot be used, and why; `topic` is the (remapped) topic it came on.
    #[error("{topic}: {why}")]
    Input { topic: String, why: String },
    /// No frame is complete (or fresh) enough to answer a task.
    #[error("no frame to answer on: {0}")]
    NoFrame(String),
    /// A node, topic or remapping name ROS 2 does not accept.
    #[error("bad name {name:?}: {why}")]
    Name { name: String, why: String },
    /// A DDS entity (context, node, topic, publisher, subscription) could not be created.
    #[error("cannot create the {what}: {why}")]
    Create { what: String, why: String },
    /// The model answered without a usable point (the reason, and the answer).
    #[error("the model's answer has no point: {reason} (answer: {answer:?})")]
    NoPoint { reason: String, answer: String },
    #[error(transparent)]
    Predict(#[from] InferError),
}

impl Ros2Error {
    pub(crate) fn input(topic: &str, why: impl Into<String>) -> Self {
        Self::Input {
            topic: topic.to_string(),
            why: why.into(),
        }
    }
}

pub type Result<T> = std::result::Result<T, Ros2Error>;
