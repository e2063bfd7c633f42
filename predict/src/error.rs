//! Errors of the inference library; `exit_code` maps them onto the CLI's documented exit codes.

#[derive(Debug, thiserror::Error)]
pub enum InferError {
    #[error(transparent)]
    Data(#[from] graspmolmo_core::DataError),
    /// Boxed, as `Weights` and `Propose` are: the three are the large variants, and an error
    /// of a few words keeps every `Result` of the pipeline small.
    #[error(transparent)]
    Model(Box<graspmolmo_model::ModelError>),
    #[error(transparent)]
    Weights(Box<graspmolmo_weights::WeightsError>),
    #[error("tensor computation failed: {0}")]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Match(#[from] crate::matcher::MatchError),
    #[error(transparent)]
    Propose(Box<crate::proposer::ProposeError>),
    #[error("invalid argument {what}: {why}")]
    Argument { what: &'static str, why: String },
}

impl InferError {
    /// 2 for bad input or a missing resource, 1 for any other failure.
    pub fn exit_code(&self) -> i32 {
        use graspmolmo_model::ModelError as M;
        match self {
            InferError::Data(_)
            | InferError::Weights(_)
            | InferError::Argument { .. }
            | InferError::Match(_) => 2,
            InferError::Model(m) => match m.as_ref() {
                M::Config { .. }
                | M::Weights(_)
                | M::Unsupported { .. }
                | M::FormatMismatch { .. }
                | M::TooLong { .. }
                | M::Generation(_)
                | M::EmptyPrompt => 2,
                _ => 1,
            },
            InferError::Propose(p) => {
                use crate::proposer::ProposeError as P;
                match p.as_ref() {
                    P::Model(
                        M::Weights(_)
                        | M::TooFewPoints { .. }
                        | M::NonFinitePoint { .. }
                        | M::Sampling(_),
                    ) => 2,
                    P::Model(_) => 1,
                    _ => 2,
                }
            }
            _ => 1,
        }
    }
}

impl From<crate::proposer::ProposeError> for InferError {
    fn from(e: crate::proposer::ProposeError) -> Self {
        InferError::Propose(Box::new(e))
    }
}

impl From<graspmolmo_core::grasp_points::CloudError> for InferError {
    fn from(e: graspmolmo_core::grasp_points::CloudError) -> Self {
        InferError::Match(e.into())
    }
}

impl From<graspmolmo_model::ModelError> for InferError {
    fn from(e: graspmolmo_model::ModelError) -> Self {
        InferError::Model(Box::new(e))
    }
}

impl From<graspmolmo_weights::WeightsError> for InferError {
    fn from(e: graspmolmo_weights::WeightsError) -> Self {
        InferError::Weights(Box::new(e))
    }
}
