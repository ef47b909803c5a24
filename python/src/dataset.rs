//! `asolv._asolv.Dataset`: an `asolv collect` folder read from Python, each episode's arrays as
//! NumPy arrays, its frames re-rendered from the stored states on request, and the whole set
//! written as TOTO's dataset pickle (`asolv export-toto`).

use std::path::PathBuf;

use asolv_data::{DatasetIndex, Episode};
use asolv_sim::{PourEnv, Renderer, Scene};
use pyo3::exceptions::{PyFileNotFoundError, PyIndexError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::errors::{data_to_py, sim_to_py};
use crate::frames::numpy_array;

#[pyclass(name = "Dataset", module = "asolv._asolv", unsendable)]
pub struct PyDataset {
    path: PathBuf,
    index: DatasetIndex,
    /// The dataset's scene and camera, made on the first frames asked for.
    camera: Option<(PourEnv, Renderer)>,
}

fn f64_bytes(values: impl IntoIterator<Item = f64>) -> Vec<u8> {
    values.into_iter().flat_map(f64::to_ne_bytes).collect()
}

impl PyDataset {
    fn episode(&self, i: usize) -> PyResult<Episode> {
        let record = self
            .index
            .episodes
            .get(i)
            .ok_or_else(|| PyIndexError::new_err(format!("episode {i} of a dataset of {} episodes", self.index.episodes.len())))?;
        Episode::load(&self.path, record).map_err(data_to_py)
    }
}

#[pymethods]
impl PyDataset {
    #[new]
    fn new(path: PathBuf) -> PyResult<Self> {
        if !path.join("dataset.json").is_file() {
            return Err(PyFileNotFoundError::new_err(format!("{}: not an `asolv collect` dataset (no dataset.json)", path.display())));
        }
        let index = DatasetIndex::load(&path).map_err(data_to_py)?;
        Ok(PyDataset { path, index, camera: None })
    }

    fn __len__(&self) -> usize {
        self.index.episodes.len()
    }

    /// The collection's settings and the MuJoCo version it ran on (dataset.json), as a dict.
    #[getter]
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let json = serde_json::to_string(&self.index).map_err(|e| PyValueError::new_err(e.to_string()))?;
        py.import("json")?.call_method1("loads", (json,))
    }

    /// Episode `i`: a dict of its record (seed, noise, initial_state, final_reward, success,
    /// length) and its arrays: actions (T, 7), joints (T + 1, 7), rewards (T,) and states
    /// (T + 1, S) float64, and frames (F, 240, 320, 3) uint8 if the collection stored them.
    fn episode_dict<'py>(&self, py: Python<'py>, i: usize) -> PyResult<Bound<'py, PyDict>> {
        let episode = self.episode(i)?;
        let t = episode.len();
        let record = serde_json::to_string(&episode.record).map_err(|e| PyValueError::new_err(e.to_string()))?;
        let dict = py.import("json")?.call_method1("loads", (record,))?.cast_into::<PyDict>()?;
        dict.set_item("actions", numpy_array(py, &f64_bytes(episode.actions.iter().flatten().copied()), "float64", &[t, 7])?)?;
        dict.set_item("joints", numpy_array(py, &f64_bytes(episode.joints.iter().flatten().copied()), "float64", &[t + 1, 7])?)?;
        dict.set_item("rewards", numpy_array(py, &f64_bytes(episode.rewards.iter().copied()), "float64", &[t])?)?;
        let n = episode.record.state_size;
        dict.set_item("states", numpy_array(py, &f64_bytes(episode.states().iter().copied()), "float64", &[t + 1, n])?)?;
        if let Some(frames) = &episode.frames {
            dict.set_item("frames", numpy_array(py, &frames.rgb, "uint8", &[frames.len(), frames.height, frames.width, 3])?)?;
        }
        Ok(dict)
    }

    /// Episode `i`'s camera frames before the given steps (0..=T; None: all of them),
    /// re-rendered from its stored states exactly as they were seen: (len(steps), 240, 320, 3)
    /// uint8.
    #[pyo3(signature = (i, steps = None))]
    fn render<'py>(&mut self, py: Python<'py>, i: usize, steps: Option<Vec<usize>>) -> PyResult<Bound<'py, PyAny>> {
        let episode = self.episode(i)?;
        let steps = steps.unwrap_or_else(|| (0..=episode.len()).collect());
        if let Some(&bad) = steps.iter().find(|&&t| t > episode.len()) {
            return Err(PyIndexError::new_err(format!("step {bad} of an episode of {} actions (states 0..={})", episode.len(), episode.len())));
        }
        let (mut env, mut renderer) = match self.camera.take() {
            Some(camera) => camera,
            None => {
                let env = PourEnv::new(&Scene::parse(&self.index.config.scene).map_err(sim_to_py)?).map_err(sim_to_py)?;
                let renderer = Renderer::task_camera(&env).map_err(sim_to_py)?;
                (env, renderer)
            }
        };
        let images = episode.render(&mut env, &mut renderer, steps.iter().copied());
        self.camera = Some((env, renderer));
        let images = images.map_err(data_to_py)?;
        numpy_array(py, &images.rgb, "uint8", &[steps.len(), images.height, images.width, 3])
    }

    /// Writes TOTO's dataset pickle (as `asolv export-toto`); `images`: with the re-rendered
    /// frames of every step. Returns the number of episodes written.
    #[pyo3(signature = (out, images = false))]
    fn to_toto(&self, py: Python<'_>, out: PathBuf, images: bool) -> PyResult<usize> {
        let path = self.path.clone();
        py.detach(|| asolv_data::toto::export_dataset(&path, &out, images, |_, _| {})).map_err(data_to_py)
    }
}
