//! `asolv.Encoder`: an encoder of the CLI's `asolv encode`, frames in as NumPy arrays and
//! representations out as NumPy arrays, with the GIL released while it computes.

use std::ffi::CString;
use std::path::PathBuf;
use std::time::Instant;

use asolv_encoders::burn::tensor::Device;
use asolv_encoders::head::HeadConfig;
use asolv_encoders::{AnyEncoder, AsolvEncoder, BackboneGlobal, Baseline, BaselineEncoder, EncoderError, Matmul, global};
use pyo3::exceptions::{PyUserWarning, PyValueError};
use pyo3::prelude::*;

use crate::errors::to_py;
use crate::frames::{images_of, numpy_array};

/// A frozen visual encoder: the A-SOLV encoder (the embedded default, or DINOv2 and SOLV weight
/// files) or a baseline of the paper's Table I. `encode(frames)` maps (N, H, W, 3) uint8 frames
/// to (N, dim) float32 representations, `batch` frames per forward pass.
#[pyclass(name = "Encoder", module = "asolv", frozen)]
pub struct PyEncoder {
    encoder: AnyEncoder,
    batch: usize,
}

fn head(k: usize, what_only: bool, where_scale: Option<f32>) -> HeadConfig {
    HeadConfig { k, what_only, where_scale, ..Default::default() }
}

/// `batch`, checked before any weights are loaded.
fn checked_batch(batch: usize) -> PyResult<usize> {
    if batch == 0 { Err(PyValueError::new_err("batch must be at least 1")) } else { Ok(batch) }
}

impl PyEncoder {

    /// The A-SOLV encoder, for what only it gives (slot masks).
    fn slots(&self) -> PyResult<&AsolvEncoder> {
        self.encoder
            .slots()
            .ok_or_else(|| PyValueError::new_err(format!("{} gives one global embedding per frame, not slot masks", self.encoder.get().name())))
    }
}

#[pymethods]
impl PyEncoder {
    /// asolv's embedded default A-SOLV encoder: K merged slots, each a 128-d "what" and a
    /// 10x10 "where" (912 floats per frame at K = 4; 512 with `what_only`).
    #[new]
    #[pyo3(signature = (k = 4, what_only = false, where_scale = None, batch = 8))]
    fn new(k: usize, what_only: bool, where_scale: Option<f32>, batch: usize) -> PyResult<Self> {
        let batch = checked_batch(batch)?;
        let encoder = AsolvEncoder::embedded_default(head(k, what_only, where_scale), &Device::flex()).map_err(to_py)?;
        Ok(PyEncoder { encoder: AnyEncoder::Asolv(encoder), batch })
    }

    /// The A-SOLV encoder from a DINOv2 weight file (the official `.pth`, or safetensors) and a
    /// SOLV checkpoint, as `asolv encode --backbone-weights B --slot-weights S`.
    #[staticmethod]
    #[pyo3(signature = (backbone, slots, k = 4, what_only = false, where_scale = None, batch = 8))]
    fn from_files(backbone: PathBuf, slots: PathBuf, k: usize, what_only: bool, where_scale: Option<f32>, batch: usize) -> PyResult<Self> {
        let batch = checked_batch(batch)?;
        let encoder = AsolvEncoder::from_files(&backbone, &slots, head(k, what_only, where_scale), &Device::flex()).map_err(to_py)?;
        Ok(PyEncoder { encoder: AnyEncoder::Asolv(encoder), batch })
    }

    /// A baseline of Table I by name (resnet50, moco, byol, clip, dinov2) from its weight file,
    /// or `backbone-global` (the embedded default's backbone, its patch tokens averaged). A
    /// baseline given no weights is randomly initialised with `seed`, and says so in a warning.
    #[staticmethod]
    #[pyo3(signature = (name, weights = None, seed = 0, batch = 8))]
    fn baseline(py: Python<'_>, name: &str, weights: Option<PathBuf>, seed: u64, batch: usize) -> PyResult<Self> {
        let batch = checked_batch(batch)?;
        let device = Device::flex();
        let encoder = if name == global::NAME {
            if weights.is_some() {
                return Err(PyValueError::new_err(format!(
                    "{} pools an A-SOLV encoder's backbone: build it from the embedded default (no weights), or pool Encoder.from_files(...)'s",
                    global::NAME
                )));
            }
            AnyEncoder::Global(BackboneGlobal::new(AsolvEncoder::embedded_default(HeadConfig::default(), &device).map_err(to_py)?))
        } else {
            let names: Vec<&str> = Baseline::ALL.iter().map(|b| b.name()).chain([global::NAME]).collect();
            let kind = Baseline::parse(name).ok_or_else(|| PyValueError::new_err(format!("unknown baseline {name:?}: the baselines are {}", names.join(", "))))?;
            match weights {
                Some(path) => AnyEncoder::Baseline(BaselineEncoder::from_file(kind, &path, &device).map_err(to_py)?),
                None => {
                    let warning = format!("{name}: no weights given, so its weights are RANDOM (seed {seed}): its features carry no learned meaning");
                    PyErr::warn(py, &py.get_type::<PyUserWarning>(), &CString::new(warning).expect("no NUL in the message"), 1)?;
                    AnyEncoder::Baseline(BaselineEncoder::random(kind, seed, &device))
                }
            }
        };
        Ok(PyEncoder { encoder, batch })
    }

    /// (N, H, W, 3) uint8 frames -> (N, dim) float32, as `asolv encode` writes them.
    fn encode<'py>(&self, py: Python<'py>, frames: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        Ok(self._encode_timed(py, frames)?.0)
    }

    /// `encode`, and the seconds its forward passes took: the rest of the call is what Python
    /// costs (scripts/bench_python.py measures it).
    fn _encode_timed<'py>(&self, py: Python<'py>, frames: &Bound<'py, PyAny>) -> PyResult<(Bound<'py, PyAny>, f64)> {
        let images = images_of(frames)?;
        let dim = self.encoder.get().dim();
        let (floats, seconds) = py
            .detach(|| -> Result<(Vec<f32>, f64), EncoderError> {
                let started = Instant::now();
                let mut all = Vec::with_capacity(images.len() * dim);
                for chunk in images.chunks(self.batch) {
                    all.extend(self.encoder.get().encode(chunk)?);
                }
                Ok((all, started.elapsed().as_secs_f64()))
            })
            .map_err(to_py)?;
        let bytes: Vec<u8> = floats.iter().flat_map(|v| v.to_ne_bytes()).collect();
        Ok((numpy_array(py, &bytes, "float32", &[images.len(), dim])?, seconds))
    }

    /// (N, H, W, 3) uint8 frames -> (N, H, W) uint8: each pixel's merged slot (0..K), or K
    /// where the slot model leaves it to the background, as `asolv encode --save-masks` draws.
    fn masks<'py>(&self, py: Python<'py>, frames: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        let encoder = self.slots()?;
        let images = images_of(frames)?;
        let (h, w) = (images[0].height() as usize, images[0].width() as usize);
        let labels = py
            .detach(|| -> Result<Vec<u8>, EncoderError> {
                let mut all = Vec::with_capacity(images.len() * h * w);
                for chunk in images.chunks(self.batch) {
                    all.extend(encoder.segment(chunk)?.labels.into_iter().flatten());
                }
                Ok(all)
            })
            .map_err(to_py)?;
        numpy_array(py, &labels, "uint8", &[images.len(), h, w])
    }

    /// Floats per frame.
    #[getter]
    fn dim(&self) -> usize {
        self.encoder.get().dim()
    }

    /// The encoder's name in tables: "asolv-k4", "asolv-k4-what", "byol", ...
    #[getter]
    fn name(&self) -> String {
        self.encoder.get().name()
    }

    /// What each frame's vector holds: "4 slots x [what(128), where(10x10)]".
    #[getter]
    fn layout(&self) -> String {
        self.encoder.layout()
    }

    /// The configuration, as a dict (the encode sidecar's `config`).
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        json_to_python(py, &self.encoder.config_json())
    }

    /// Where the weights came from (file hashes, the embedded default's supervision, or a
    /// random seed), as a dict (the encode sidecar's `weights`).
    #[getter]
    fn weights<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        json_to_python(py, &serde_json::to_value(self.encoder.weights()).expect("weight records serialise"))
    }

    fn __repr__(&self) -> String {
        format!("Encoder({}: {}, {} floats per frame)", self.encoder.get().name(), self.encoder.layout(), self.encoder.get().dim())
    }
}

/// A JSON value as Python's `json.loads` makes it (dicts, lists, str, int, float, bool, None).
fn json_to_python<'py>(py: Python<'py>, value: &serde_json::Value) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (value.to_string(),))
}

/// set_matmul(mode) -> str
///
/// How every encoder's matrix products are computed in this process, as the CLI's `--matmul`:
/// "f32" (the default) or "bf16" (inputs rounded to bf16, sums in f32, as PyTorch's bf16
/// autocast: faster on AMX or AVX-512 BF16, slower than f32 on CPUs with neither). Returns what
/// this CPU runs, as `matmul()` does. Slot encoders' discrete decisions (merges, slot order) can
/// flip under bf16 on some frames: compare with f32 before training on bf16 representations.
#[pyfunction]
pub fn set_matmul(mode: &str) -> PyResult<&'static str> {
    let mode: Matmul = mode.parse().map_err(|e| PyValueError::new_err(format!("matmul {e}")))?;
    asolv_encoders::set_matmul(mode);
    Ok(asolv_encoders::matmul_description())
}

/// matmul() -> str
///
/// What the encoders' matrix products run on now: "f32 (FMA)", "bf16 (AMX)", "bf16 (AVX-512
/// BF16)" or "bf16 (FMA on rounded inputs)", as the CLI's sidecar records it.
#[pyfunction]
pub fn matmul() -> &'static str {
    asolv_encoders::matmul_description()
}
