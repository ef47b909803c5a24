//! `asolv._asolv.Sim`: TOTO's pouring environment (asolv_sim::PourEnv) and its camera, for the
//! Gymnasium environment in python/asolv/env.py, which adds the spaces, seeding and observation
//! choices. Arrays cross as small lists and bytes; the camera image as (240, 320, 3) uint8.

use std::path::PathBuf;

use asolv_sim::{InitialState, PourEnv, Renderer, Scene};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::errors::{data_to_py, sim_to_py};
use crate::frames::numpy_array;

/// One simulation of the pouring task. Not shared between threads (MuJoCo's data is not).
#[pyclass(name = "Sim", module = "asolv._asolv", unsendable)]
pub struct PySim {
    env: PourEnv,
    /// The task camera, made on the first frame asked for (0.25-0.7 s, and EGL).
    camera: Option<Renderer>,
}

#[pymethods]
impl PySim {
    /// `scene`: "asolv", "toto:DIR" or "toto-as-loaded:DIR", as the CLI's `--scene`.
    #[new]
    fn new(scene: &str) -> PyResult<Self> {
        let env = PourEnv::new(&Scene::parse(scene).map_err(sim_to_py)?).map_err(sim_to_py)?;
        Ok(PySim { env, camera: None })
    }

    /// Resets to a given state. `like_toto`: TOTO's `_reset_with_states` to the letter (the
    /// spheres' bodies moved to the mug, as `asolv replay` does), else asolv's reset (the same
    /// places reached through the spheres' joints, so that a stored state describes the episode).
    #[pyo3(signature = (tank_pos, joints, joint_vel, like_toto = false))]
    fn reset_state(&mut self, tank_pos: [f64; 3], joints: [f64; 7], joint_vel: [f64; 7], like_toto: bool) -> PyResult<[f64; 7]> {
        let s = InitialState { tank_pos, joints, joint_vel };
        if like_toto { self.env.reset_like_toto(&s) } else { self.env.reset_to(&s) }.map_err(sim_to_py)
    }

    /// One action (normalised joint targets, clipped to [-1, 1], 5 physics steps): returns
    /// (joints, reward, steps so far). NaN is a ValueError, an unstable simulation a RuntimeError.
    fn step(&mut self, action: [f64; 7]) -> PyResult<([f64; 7], f64, usize)> {
        let step = self.env.step(&action).map_err(sim_to_py)?;
        Ok((step.joints, step.reward, self.env.steps()))
    }

    /// The task camera's current image, (240, 320, 3) uint8.
    fn render<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let mut camera = match self.camera.take() {
            Some(camera) => camera,
            None => Renderer::task_camera(&self.env).map_err(sim_to_py)?,
        };
        let frame = camera.render(&self.env);
        self.camera = Some(camera);
        let frame = frame.map_err(sim_to_py)?;
        numpy_array(py, &frame.rgb, "uint8", &[frame.height, frame.width, 3])
    }

    #[getter]
    fn joints(&self) -> [f64; 7] {
        self.env.joints()
    }

    /// The container's position (what a privileged policy is given).
    #[getter]
    fn tank_pos(&self) -> [f64; 3] {
        self.env.tank_pos()
    }

    #[getter]
    fn reward(&self) -> f64 {
        self.env.reward()
    }

    /// Simulated seconds since the reset (0.01 s per action in both scenes).
    #[getter]
    fn time(&self) -> f64 {
        self.env.data().time()
    }

    #[getter]
    fn steps(&self) -> usize {
        self.env.steps()
    }
}

/// The initial state asolv draws for episode `seed` (the start of `asolv eval`'s rollout with
/// that seed): (tank_pos, joints, joint_vel).
#[pyfunction]
pub fn initial_state(seed: u64) -> ([f64; 3], [f64; 7], [f64; 7]) {
    let s = InitialState::from_seed(seed);
    (s.tank_pos, s.joints, s.joint_vel)
}

/// TOTO's fixed evaluation starts from `init_positions.pickle`: a list of (tank_pos, joints,
/// joint_vel).
#[pyfunction]
pub fn load_init_positions(path: PathBuf) -> PyResult<Vec<([f64; 3], [f64; 7], [f64; 7])>> {
    if !path.is_file() {
        return Err(pyo3::exceptions::PyFileNotFoundError::new_err(format!("{}: no such file", path.display())));
    }
    let states = asolv_data::toto::load_init_positions(&path).map_err(data_to_py)?;
    if states.is_empty() {
        return Err(PyValueError::new_err(format!("{}: no initial states", path.display())));
    }
    Ok(states.into_iter().map(|s| (s.tank_pos, s.joints, s.joint_vel)).collect())
}
