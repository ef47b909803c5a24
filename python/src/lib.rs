//! `asolv._asolv`: the native part of the `asolv` Python package (python/asolv/ wraps and
//! re-exports it): the encoders, the pouring simulation and the datasets. The workspace's own
//! build makes it too (`target/release/lib_asolv.so`, what CI tests); maturin packs it.

mod dataset;
mod encoder;
mod errors;
mod frames;
mod sim;

use pyo3::prelude::*;

#[pymodule]
fn _asolv(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("MUJOCO_VERSION", asolv_sim::mujoco_version())?;
    m.add_class::<encoder::PyEncoder>()?;
    m.add_class::<sim::PySim>()?;
    m.add_class::<dataset::PyDataset>()?;
    m.add_function(wrap_pyfunction!(encoder::set_matmul, m)?)?;
    m.add_function(wrap_pyfunction!(encoder::matmul, m)?)?;
    m.add_function(wrap_pyfunction!(sim::load_init_positions, m)?)?;
    m.add_function(wrap_pyfunction!(sim::initial_state, m)?)?;
    Ok(())
}
