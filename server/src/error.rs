//! The one place where errors become gRPC statuses (and metric outcomes).

use cvp_planner::observation::ImageError;
use cvp_planner::PlannerError;
use tonic::{Code, Status};

use crate::metrics::Outcome;

/// Why a request is refused (INVALID_ARGUMENT); every variant names its field and the limit.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ValidationError {
    #[error("invalid {field}: unknown value {value}")]
    UnknownValue { field: &'static str, value: i32 },
    #[error("invalid {field}: {value} is outside {min}..={max}{why}")]
    OutOfRange {
        field: &'static str,
        value: u32,
        min: u32,
        max: u32,
        /// Where the limit comes from (" (the bundle's train_steps)"), or empty.
        why: &'static str,
    },
    #[error("invalid {field}: {value} is outside {range}")]
    RealOutOfRange {
        field: &'static str,
        value: f32,
        range: &'static str,
    },
    #[error("invalid {field}: {value} is larger than sampling_steps {sampling_steps}")]
    PeriodTooLong {
        field: &'static str,
        value: u32,
        sampling_steps: u32,
    },
    #[error("invalid {field}: {reason}")]
    NeedsTokenizer {
        field: &'static str,
        reason: &'static str,
    },
    #[error("invalid {field}: {chars} characters, limit {limit}")]
    TooLong {
        field: &'static str,
        chars: usize,
        limit: usize,
    },
    #[error("invalid {field}: control character {character:?} not allowed")]
    ControlCharacter {
        field: &'static str,
        character: char,
    },
    #[error("invalid {field}: missing (give an encoded image, a raw image or a latent)")]
    MissingObservation { field: &'static str },
    #[error("invalid {field}: latent shape {shape:?}, expected {expected:?}")]
    LatentShape {
        field: &'static str,
        shape: Vec<i64>,
        expected: [i64; 3],
    },
    #[error("invalid {field}: latent has {values} values, expected {expected}")]
    LatentLength {
        field: &'static str,
        values: usize,
        expected: i64,
    },
    #[error("invalid {field}: latent contains NaN, Inf or a value beyond ±{limit}")]
    LatentValue { field: &'static str, limit: f32 },
    #[error("invalid {field}: {source}")]
    Image {
        field: &'static str,
        #[source]
        source: ImageError,
    },
    #[error("invalid {field}: unknown {value:?} (known: {known})")]
    UnknownName {
        field: &'static str,
        value: String,
        known: String,
    },
    #[error("invalid {field}: {values} values, expected {expected} (the bundle's action_layout)")]
    PoseLength {
        field: &'static str,
        values: usize,
        expected: usize,
    },
    #[error("invalid {field}: contains NaN or Inf")]
    NotFinite { field: &'static str },
    #[error("invalid {field}: its quaternion (qx, qy, qz, qw) has norm {norm:e}, below {min:e}: no orientation")]
    ZeroQuaternion {
        field: &'static str,
        norm: f64,
        min: f64,
    },
    #[error("invalid {field}: {reason}")]
    Replan { field: &'static str, reason: String },
    #[error("invalid {field}: {reason}")]
    Clock { field: &'static str, reason: String },
    /// An input the planner refused (its own defensive checks).
    #[error("invalid {field}: {message}")]
    Refused {
        field: &'static str,
        message: String,
    },
}

impl ValidationError {
    /// The request field at fault.
    pub fn field(&self) -> &'static str {
        match self {
            Self::UnknownValue { field, .. }
            | Self::OutOfRange { field, .. }
            | Self::RealOutOfRange { field, .. }
            | Self::PeriodTooLong { field, .. }
            | Self::NeedsTokenizer { field, .. }
            | Self::TooLong { field, .. }
            | Self::ControlCharacter { field, .. }
            | Self::MissingObservation { field }
            | Self::LatentShape { field, .. }
            | Self::LatentLength { field, .. }
            | Self::LatentValue { field, .. }
            | Self::Image { field, .. }
            | Self::UnknownName { field, .. }
            | Self::PoseLength { field, .. }
            | Self::NotFinite { field }
            | Self::ZeroQuaternion { field, .. }
            | Self::Replan { field, .. }
            | Self::Clock { field, .. }
            | Self::Refused { field, .. } => field,
        }
    }
}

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
    /// The safety gate rejected the finished plan (FAILED_PRECONDITION, the verdict in the
    /// status details).
    #[error("{}", .0.summary())]
    Unsafe(Box<cvp_safety::Verdict>),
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
            Self::Unsafe(_) => Outcome::FailedPrecondition,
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
            Self::Unsafe(_) => Code::FailedPrecondition,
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

/// tonic's own answer to request bytes that are not a valid message (truncated, wrong wire type,
/// a string that is not UTF-8...), before any handler runs: INTERNAL, by the prost codec.
const DECODE_FAILURE: &str = "failed to decode Protobuf message";

/// The request encodings the Planner accepts (`lib.rs` enables them).
pub const ACCEPTED_ENCODINGS: &str = "gzip,zstd";

/// Every response of the server's HTTP service passes here (`lib.rs`). It advertises
/// `ACCEPTED_ENCODINGS` in `grpc-accept-encoding` (tonic says so only when it refuses an
/// encoding; cvp-client compresses once it reads them), and turns tonic's answer to a malformed
/// request into INVALID_ARGUMENT (it is the client's input, not our failure), counted in
/// `cvp_requests_total` (method `unknown`: the body never decoded). Nothing else changes.
pub fn edge_response<B>(mut response: http::Response<B>) -> http::Response<B> {
    let headers = response.headers_mut();
    if !headers.contains_key("grpc-accept-encoding") {
        let accepted = http::HeaderValue::from_static(ACCEPTED_ENCODINGS);
        headers.insert("grpc-accept-encoding", accepted);
    }
    let internal = headers.get("grpc-status").is_some_and(|v| v == "13");
    // `grpc-message` is percent-encoded (tonic encodes spaces too).
    let message = (headers.get("grpc-message"))
        .and_then(|v| v.to_str().ok())
        .map(|m| {
            percent_encoding::percent_decode_str(m)
                .decode_utf8_lossy()
                .into_owned()
        })
        .filter(|m| m.starts_with(DECODE_FAILURE));
    if let (true, Some(message)) = (internal, message) {
        let message = format!("invalid request: malformed protobuf message ({message})");
        // Encoded as gRPC says: bytes outside printable ASCII, and `%` itself.
        const GRPC_MESSAGE: &percent_encoding::AsciiSet = &percent_encoding::CONTROLS.add(b'%');
        let encoded = percent_encoding::utf8_percent_encode(&message, GRPC_MESSAGE).to_string();
        if let Ok(value) = http::HeaderValue::from_str(&encoded) {
            headers.insert("grpc-message", value);
        }
        headers.insert("grpc-status", http::HeaderValue::from_static("3"));
        crate::metrics::count_request("unknown", Outcome::InvalidArgument);
    }
    response
}

impl From<ServiceError> for Status {
    fn from(e: ServiceError) -> Self {
        match e {
            ServiceError::Unsafe(verdict) => cvp_safety::rejection_status("server", &verdict),
            e => Status::new(e.code(), e.to_string()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn response(status: &str, message: &str) -> http::Response<()> {
        http::Response::builder()
            .header("grpc-status", status)
            .header("grpc-message", message)
            .body(())
            .unwrap()
    }

    #[test]
    fn a_request_that_does_not_decode_is_invalid_argument() {
        // As tonic answers it (its `grpc-message` percent-encoded).
        let r = edge_response(
            Status::internal("failed to decode Protobuf message: invalid wire type value: 7")
                .into_http::<()>(),
        );
        assert_eq!(r.headers()["grpc-status"], "3");
        let m = r.headers()["grpc-message"].to_str().unwrap();
        assert!(
            m.starts_with("invalid request: malformed protobuf message"),
            "{m}"
        );
        assert!(m.contains("invalid wire type value: 7"), "{m}");
        // Our own INTERNAL errors, and everything else, pass unchanged.
        for (status, message) in [
            ("13", "internal error: boom"),
            ("3", "invalid options.factors"),
        ] {
            let r = edge_response(response(status, message));
            assert_eq!(r.headers()["grpc-status"], status);
            assert_eq!(r.headers()["grpc-message"], message);
            assert_eq!(r.headers()["grpc-accept-encoding"], ACCEPTED_ENCODINGS);
        }
    }
}
