//! TOTO's simulated pouring task in MuJoCo: a Franka Panda holding a cup of 12 spheres pours
//! them into a container on a table. The scene, the environment (TOTO's action normalisation,
//! reset distribution and reward) and, in later modules, the scripted expert and the renderer.

pub mod checks;
pub mod env;
pub mod expert;
mod mjcf;
pub mod motion;
pub mod render;
pub mod replay;
pub mod scene;

pub use env::{InitialState, PourEnv, SceneObject, SimState, Step};
pub use render::{Frame, Renderer};
pub use scene::Scene;

/// Errors of the simulator, with what was expected and what was found.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("cannot load the scene {what}: {reason}")]
    Load { what: String, reason: String },
    #[error("the scene lacks {0}")]
    Missing(String),
    #[error("the simulation became unstable at t = {time:.3} s: {reason}")]
    Unstable { time: f64, reason: String },
    /// The scripted expert cannot plan (e.g. noise pushed a target out of the arm's reach).
    #[error("the expert cannot plan: {0}")]
    Unreachable(String),
    #[error("rendering failed: {0}")]
    Render(String),
    #[error("{0}")]
    Invalid(String),
}

/// The MuJoCo version linked at run time.
pub fn mujoco_version() -> &'static str {
    mujoco_rs::mujoco_version()
}
