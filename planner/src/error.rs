use std::path::PathBuf;

/// Everything the planner core can fail with. The server maps these to gRPC codes in one place.
#[derive(Debug, thiserror::Error)]
pub enum PlannerError {
    #[error("bundle {path}: {message}")]
    Bundle { path: PathBuf, message: String },
    #[error("invalid {field}: {message}")]
    InvalidInput {
        field: &'static str,
        message: String,
    },
    #[error("numerical failure: {0}")]
    NonFinite(String),
    #[error("PNG encoding of a plan frame failed: {0}")]
    PngEncoding(#[source] image::ImageError),
    #[error("device: {0}")]
    Device(String),
    #[error("model {module}: {source}")]
    Model {
        module: &'static str,
        #[source]
        source: tch::TchError,
    },
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}

impl PlannerError {
    pub fn bundle(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::Bundle {
            path: path.into(),
            message: message.into(),
        }
    }
    pub fn invalid(field: &'static str, message: impl Into<String>) -> Self {
        Self::InvalidInput {
            field,
            message: message.into(),
        }
    }
}

pub type Result<T, E = PlannerError> = std::result::Result<T, E>;
