//! The request path's one error type, which every adapter maps to its status codes (HTTP in `api`, gRPC in
//! `grpc`).
use crate::ops::auth::Refusal;
use crate::serving::inference::InferenceError;

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("{message}")]
    BadInput { field: String, message: String },
    #[error("{message}")]
    TooLarge { field: String, message: String },
    #[error("the server is overloaded; retry later")]
    Overloaded,
    /// A rate limit (which one: "ingest", "stream message") was reached.
    #[error("{0} rate limit reached; retry later")]
    RateLimited(&'static str),
    #[error("{}", .0.as_str())]
    Unauthenticated(Refusal),
    #[error("{0}")]
    Forbidden(String),
    #[error("inference did not finish within the request deadline")]
    Timeout,
    #[error("{0}")]
    Unavailable(String),
}

impl ServeError {
    pub fn bad(field: impl Into<String>, message: impl Into<String>) -> ServeError {
        ServeError::BadInput {
            field: field.into(),
            message: message.into(),
        }
    }

    /// The same error with its field prefixed (`states[3].` + `lat`).
    pub fn within(self, prefix: &str) -> ServeError {
        match self {
            ServeError::BadInput { field, message } => ServeError::BadInput {
                field: format!("{prefix}.{field}"),
                message,
            },
            other => other,
        }
    }

    pub fn field(&self) -> Option<&str> {
        match self {
            ServeError::BadInput { field, .. } | ServeError::TooLarge { field, .. } => Some(field),
            _ => None,
        }
    }
}

impl From<InferenceError> for ServeError {
    fn from(e: InferenceError) -> ServeError {
        match e {
            InferenceError::Overloaded => ServeError::Overloaded,
            InferenceError::Timeout => ServeError::Timeout,
            InferenceError::Stopped | InferenceError::Failed => {
                ServeError::Unavailable(e.to_string())
            }
        }
    }
}
