//! The one place where errors become gRPC statuses (and metric outcomes).

use cvp_planner::PlannerError;
use tonic::{Code, Status};

use crate::metrics::Outcome;
use crate::validation::ValidationError;

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error(transparent)]
    Invalid(#[from] ValidationError),
    #[error("server busy: {0}")]
    ResourceExhausted(String),
    #[error("deadline exceeded after {elapsed_ms} ms (client deadline {deadline_ms} ms)")]
    DeadlineExceeded { elapsed_ms: u128, deadline_ms: u128 },
    #[error("unavailable: {0}")]
    Unavailable(String),
    #[error("unauthenticated: {0}")]
    Unauthenticated(String),
    #[error("internal error: {0}")]
    Internal(String),
}

impl ServiceError {
    /// The `outcome` of `cvp_requests_total`.
    pub fn outcome(&self) -> Outcome {
        match self {
            Self::Invalid(_) => Outcome::InvalidArgument,
            Self::ResourceExhausted(_) => Outcome::ResourceExhausted,
            Self::DeadlineExceeded { .. } => Outcome::DeadlineExceeded,
            Self::Unavailable(_) => Outcome::Unavailable,
            Self::Unauthenticated(_) => Outcome::Unauthenticated,
            Self::Internal(_) => Outcome::Internal,
        }
    }

    pub fn code(&self) -> Code {
        match self {
            Self::Invalid(_) => Code::InvalidArgument,
            Self::ResourceExhausted(_) => Code::ResourceExhausted,
            Self::DeadlineExceeded { .. } => Code::DeadlineExceeded,
            Self::Unavailable(_) => Code::Unavailable,
            Self::Unauthenticated(_) => Code::Unauthenticated,
            Self::Internal(_) => Code::Internal,
        }
    }
}

impl From<PlannerError> for ServiceError {
    /// The engine's failures. Requests reach it validated, so an input the planner refuses is
    /// still an INVALID_ARGUMENT naming the planner's field (a defensive check).
    fn from(e: PlannerError) -> Self {
        match e {
            PlannerError::InvalidInput { field, message } => {
                Self::Invalid(ValidationError::Refused { field, message })
            }
            PlannerError::NonFinite(m) => Self::Internal(format!("numerical failure: {m}")),
            other => Self::Internal(other.to_string()),
        }
    }
}

impl From<ServiceError> for Status {
    fn from(e: ServiceError) -> Self {
        Status::new(e.code(), e.to_string())
    }
}
