//! asolv's errors as Python exceptions, with the messages the CLI prints: a file that is not
//! there is a `FileNotFoundError`, one that cannot be read another `OSError`, a simulation that
//! became unstable or a renderer that failed a `RuntimeError`, anything else the caller gave
//! (bad weights, wrong sizes, NaN) a `ValueError`.

use asolv_data::DataError;
use asolv_encoders::EncoderError;
use asolv_formats::FormatError;
use asolv_sim::SimError;
use pyo3::PyErr;
use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyRuntimeError, PyValueError};

pub fn to_py(error: EncoderError) -> PyErr {
    match &error {
        EncoderError::Format(format) => format_error(format, &error),
        _ => PyValueError::new_err(with_causes(&error)),
    }
}

pub fn sim_to_py(error: SimError) -> PyErr {
    let message = with_causes(&error);
    match error {
        SimError::Unstable { .. } | SimError::Render(_) => PyRuntimeError::new_err(message),
        _ => PyValueError::new_err(message),
    }
}

pub fn data_to_py(error: DataError) -> PyErr {
    match error {
        DataError::Sim(sim) => sim_to_py(sim),
        DataError::Format(ref format) => format_error(format, &error),
        other => PyValueError::new_err(with_causes(&other)),
    }
}

/// A file format's error: by what the operating system said when it was an I/O error.
fn format_error(format: &FormatError, whole: &dyn std::error::Error) -> PyErr {
    let message = with_causes(whole);
    match format {
        FormatError::Io { reason, .. } if reason.kind() == std::io::ErrorKind::NotFound => PyFileNotFoundError::new_err(message),
        FormatError::Io { .. } => PyOSError::new_err(message),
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
