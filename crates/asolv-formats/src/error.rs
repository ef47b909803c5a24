use std::path::PathBuf;

/// Everything that can go wrong reading or writing a file. Messages say what was expected and
/// what was found, so a user can tell a truncated download from a wrong file.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    /// The reason is in the message and not also a `source`, so that a chain printed with
    /// `{:#}` does not say it twice.
    #[error("cannot {action} {path}: {reason}")]
    Io { path: PathBuf, action: &'static str, reason: std::io::Error },
    #[error("{path}: not a PyTorch archive or safetensors file (first bytes {magic:02x?})")]
    UnknownFormat { path: PathBuf, magic: Vec<u8> },
    #[error("malformed pickle at byte {offset}: {reason}")]
    Pickle { offset: usize, reason: String },
    /// A pickle that holds a call, or another value, where an array was expected (see
    /// `pickle::Value::unexpected`).
    #[error("{0}")]
    Unexpected(String),
    #[error("malformed PyTorch archive: {0}")]
    Torch(String),
    #[error("malformed safetensors file: {0}")]
    Safetensors(String),
    #[error("malformed .npy file: {0}")]
    Npy(String),
    #[error("tensor {name}: {reason}")]
    Tensor { name: String, reason: String },
}

impl FormatError {
    pub(crate) fn io(path: impl Into<PathBuf>, reason: std::io::Error) -> Self {
        FormatError::Io { path: path.into(), action: "read", reason }
    }

    pub(crate) fn io_write(path: impl Into<PathBuf>, reason: std::io::Error) -> Self {
        FormatError::Io { path: path.into(), action: "write", reason }
    }
}
