//! asolv's errors as Python exceptions, with the messages the CLI prints: a file that is not
//! there is a `FileNotFoundError`, one that cannot be read another `OSError`, anything else the
//! caller gave (bad weights, wrong sizes, NaN) a `ValueError`.

use asolv_encoders::EncoderError;
use asolv_formats::FormatError;
use pyo3::PyErr;
use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyValueError};

pub fn to_py(error: EncoderError) -> PyErr {
    let message = with_causes(&error);
    match &error {
        EncoderError::Format(FormatError::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => PyFileNotFoundError::new_err(message),
        EncoderError::Format(FormatError::Io { .. }) => PyOSError::new_err(message),
        _ => PyValueError::new_err(message),
    }
}

/// The error and its sources, "outer: inner", as anyhow's `{:#}` prints them for the CLI.
fn with_causes(error: &dyn std::error::Error) -> String {
    let mut message = error.to_string();
    let mut source = error.source();
    while let Some(cause) = source {
        let text = cause.to_string();
        if !message.contains(&text) {
            message = format!("{message}: {text}");
        }
        source = cause.source();
    }
    message
}
