//! NumPy arrays in and out without a Rust NumPy binding: frames in as a (N, H, W, 3) uint8
//! array (as Gymnasium's `rgb_array` renders and image libraries load them), checked before
//! anything is computed and read through `tobytes()`; results out through `numpy.frombuffer`.
//! A copy either way, small beside a forward pass, and it keeps the limited API (abi3) of
//! Python 3.9, which has no buffer protocol.

use image::RgbImage;
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyBytes};

/// The frames of `array` as RGB images; a clear TypeError or ValueError for anything that is
/// not a non-empty (N, H, W, 3) uint8 array.
pub fn images_of(array: &Bound<'_, PyAny>) -> PyResult<Vec<RgbImage>> {
    let expected = "frames must be a uint8 NumPy array of shape (N, H, W, 3)";
    let (Ok(shape), Ok(dtype)) = (array.getattr("shape"), array.getattr("dtype")) else {
        return Err(PyTypeError::new_err(format!("{expected}, not a {}", type_name(array))));
    };
    let shape: Vec<usize> = shape.extract()?;
    let dtype = dtype.str()?.to_string();
    if dtype != "uint8" {
        return Err(PyTypeError::new_err(format!("{expected}; got dtype {dtype} (convert with .astype(np.uint8) if the values are 0..255)")));
    }
    let &[n, h, w, 3] = shape.as_slice() else {
        return Err(PyValueError::new_err(format!("{expected}; got shape {shape:?}")));
    };
    if n == 0 || h == 0 || w == 0 {
        return Err(PyValueError::new_err(format!("{expected} with at least one pixel; got shape {shape:?}")));
    }
    // C order whatever the array's strides.
    let bytes = array.call_method0("tobytes")?;
    let bytes = bytes.cast::<PyBytes>()?.as_bytes();
    let frame = h * w * 3;
    Ok(bytes.chunks_exact(frame).map(|pixels| RgbImage::from_raw(w as u32, h as u32, pixels.to_vec()).expect("h * w * 3 bytes")).collect())
}

/// `bytes` (values in native byte order) as a writable NumPy array of `dtype` ("float32",
/// "uint8") and `shape`.
pub fn numpy_array<'py>(py: Python<'py>, bytes: &[u8], dtype: &str, shape: &[usize]) -> PyResult<Bound<'py, PyAny>> {
    let flat = py.import("numpy")?.call_method1("frombuffer", (PyByteArray::new(py, bytes), dtype))?;
    flat.call_method1("reshape", (shape.to_vec(),))
}

fn type_name(value: &Bound<'_, PyAny>) -> String {
    value.get_type().name().map(|n| n.to_string()).unwrap_or_else(|_| "value of unknown type".into())
}
