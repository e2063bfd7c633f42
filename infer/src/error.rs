//! Errors of the inference library; `exit_code` maps them onto the CLI's documented exit codes.

#[derive(Debug, thiserror::Error)]
pub enum InferError {
    #[error(transparent)]
    Data(#[from] graspmolmo_data::DataError),
    #[error(transparent)]
    Model(#[from] graspmolmo_model::ModelError),
    #[error(transparent)]
    Weights(#[from] graspmolmo_weights::WeightsError),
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
            InferError::Model(
                M::Config { .. }
                | M::Weights(_)
                | M::Unsupported { .. }
                | M::FormatMismatch { .. }
                | M::TooLong { .. },
            ) => 2,
            InferError::Model(M::Generation(_) | M::EmptyPrompt) => 2,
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

impl From<graspmolmo_data::grasp_points::CloudError> for InferError {
    fn from(e: graspmolmo_data::grasp_points::CloudError) -> Self {
        InferError::Match(e.into())
    }
}
