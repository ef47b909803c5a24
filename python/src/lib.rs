//! `asolv._asolv`: the native part of the `asolv` Python package (python/asolv/ wraps and
//! re-exports it). Built by maturin with the `python` feature; without it this crate is empty.
#![cfg(feature = "python")]

mod encoder;
mod errors;
mod frames;

use pyo3::prelude::*;

#[pymodule]
fn _asolv(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<encoder::PyEncoder>()?;
    Ok(())
}
