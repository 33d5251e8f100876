//! The one error type of the library: every failure is a message a user can act on.

/// Everything that can go wrong in smirk, with a message naming the file, key or shape at fault.
#[derive(Debug, thiserror::Error)]
pub enum SmirkError {
    /// A file or byte buffer that is not what it claims (truncated, corrupt, wrong format).
    #[error("{what}: {msg}")]
    Format { what: String, msg: String },
    /// Required entries are absent (keys, arrays, assets), named.
    #[error("{what}: missing {}", .keys.join(", "))]
    Missing { what: String, keys: Vec<String> },
    /// Entries present that nothing reads (strict checkpoint loading), named.
    #[error("{what}: unexpected {}", .keys.join(", "))]
    Unexpected { what: String, keys: Vec<String> },
    /// An array or image whose shape is not the one required.
    #[error("{what}: expected shape {expected}, got {got}")]
    Shape {
        what: String,
        expected: String,
        got: String,
    },
    /// A value out of its valid range (NaN landmarks, huge images, ...).
    #[error("{0}")]
    Invalid(String),
    /// The tensor backend failed (device lost, out of memory, ...).
    #[error("backend: {0}")]
    Backend(String),
    /// File system errors at the edges (CLI, tests).
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

impl SmirkError {
    pub fn format(what: impl Into<String>, msg: impl Into<String>) -> Self {
        SmirkError::Format {
            what: what.into(),
            msg: msg.into(),
        }
    }
    pub fn shape(
        what: impl Into<String>,
        expected: impl Into<String>,
        got: impl Into<String>,
    ) -> Self {
        SmirkError::Shape {
            what: what.into(),
            expected: expected.into(),
            got: got.into(),
        }
    }
    /// The message, when the backend failed (a lost device, a failed draw, readback or
    /// allocation) rather than the input or the call: what the wasm API records as
    /// `gpuFailure` on WebGPU, for the npm package to move the model to the CPU.
    pub fn backend_failure(&self) -> Option<&str> {
        match self {
            SmirkError::Backend(m) => Some(m),
            _ => None,
        }
    }

    pub fn missing(what: impl Into<String>, keys: Vec<String>) -> Self {
        SmirkError::Missing {
            what: what.into(),
            keys,
        }
    }
}

pub type Result<T> = std::result::Result<T, SmirkError>;
