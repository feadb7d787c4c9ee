//! The one place where errors become gRPC statuses (and metric outcome labels).

use cvp_planner::PlannerError;
use tonic::{Code, Status};

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("invalid {field}: {message}")]
    InvalidArgument {
        field: &'static str,
        message: String,
    },
    #[error("server busy: {0}")]
    ResourceExhausted(String),
    #[error("deadline exceeded after {elapsed_ms} ms (client deadline {deadline_ms} ms)")]
    DeadlineExceeded { elapsed_ms: u128, deadline_ms: u128 },
    #[error("request cancelled")]
    Cancelled,
    #[error("unavailable: {0}")]
    Unavailable(String),
    #[error("unauthenticated: {0}")]
    Unauthenticated(String),
    #[error("internal error: {0}")]
    Internal(String),
}

impl ServiceError {
    /// Stable snake-case label, used as the `outcome` of `cvp_requests_total`.
    pub fn error_type(&self) -> &'static str {
        match self {
            Self::InvalidArgument { .. } => "invalid_argument",
            Self::ResourceExhausted(_) => "resource_exhausted",
            Self::DeadlineExceeded { .. } => "deadline_exceeded",
            Self::Cancelled => "cancelled",
            Self::Unavailable(_) => "unavailable",
            Self::Unauthenticated(_) => "unauthenticated",
            Self::Internal(_) => "internal",
        }
    }

    pub fn code(&self) -> Code {
        match self {
            Self::InvalidArgument { .. } => Code::InvalidArgument,
            Self::ResourceExhausted(_) => Code::ResourceExhausted,
            Self::DeadlineExceeded { .. } => Code::DeadlineExceeded,
            Self::Cancelled => Code::Cancelled,
            Self::Unavailable(_) => Code::Unavailable,
            Self::Unauthenticated(_) => Code::Unauthenticated,
            Self::Internal(_) => Code::Internal,
        }
    }
}

impl From<PlannerError> for ServiceError {
    fn from(e: PlannerError) -> Self {
        match e {
            PlannerError::InvalidInput { field, message } => {
                Self::InvalidArgument { field, message }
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
