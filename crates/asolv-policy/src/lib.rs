//! Policies trained offline on `[7 joint angles, representation]` (the paper's Section III):
//! TOTO's behaviour cloning with H-step action chunks ([`bc`]) and implicit Q-learning
//! ([`iql`]), on samples built by [`samples`] and normalised as TOTO does ([`norm`]).

pub mod bc;
mod checkpoint;
pub mod chunk;
pub mod iql;
pub mod mlp;
pub mod norm;
pub mod samples;

use std::path::{Path, PathBuf};

use burn::tensor::Device;

pub use bc::{BcConfig, BcPolicy, train_bc};
pub use iql::{IqlConfig, IqlPolicy, iql_transitions, train_iql};
pub use samples::{Trajectory, Windows, bc_samples};

/// What evaluation needs from a trained policy: every `horizon()` steps it maps observations
/// `[joints, representation]` (B rows) to B chunks of `horizon()` actions (7 values each).
pub trait Policy {
    fn in_dim(&self) -> usize;
    fn horizon(&self) -> usize;
    /// What the policy was trained on, as its trainer recorded it.
    fn meta(&self) -> &serde_json::Value;
    fn predict(&self, observations: &[f32]) -> Result<Vec<f32>, PolicyError>;
}

/// Loads a BC or IQL policy folder (`policy.json` says which).
pub fn load_policy(dir: &Path, device: &Device) -> Result<Box<dyn Policy>, PolicyError> {
    let path = dir.join("policy.json");
    let text = std::fs::read_to_string(&path).map_err(|e| PolicyError::Checkpoint { path: path.clone(), reason: e.to_string() })?;
    if IqlPolicy::is_format(&text) {
        Ok(Box::new(IqlPolicy::load(dir, &text, device)?))
    } else {
        Ok(Box::new(BcPolicy::load_from(dir, &text, device)?))
    }
}

/// Checks a batch of observation rows and standardises it with the training statistics:
/// (B, in_dim) on `device`.
fn observation_batch(observations: &[f32], stats: &norm::Stats, device: &Device) -> Result<burn::tensor::Tensor<2>, PolicyError> {
    let d = stats.dim();
    if observations.is_empty() || observations.len() % d != 0 {
        return Err(PolicyError::Invalid(format!("{} observation floats is not a batch of {d}-value rows", observations.len())));
    }
    if observations.iter().any(|x| !x.is_finite()) {
        return Err(PolicyError::Invalid("non-finite observation".into()));
    }
    let data = burn::tensor::TensorData::new(bc::normalise(observations, stats), [observations.len() / d, d]);
    Ok(burn::tensor::Tensor::from_data(data, device))
}

/// A tensor's values, row-major.
fn floats<const D: usize>(t: burn::tensor::Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 tensor")
}

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error(transparent)]
    Format(#[from] asolv_formats::FormatError),
    #[error("{}: {error}", path.display())]
    Load { path: PathBuf, error: asolv_encoders::weights::LoadError },
    #[error("{}: {reason}", path.display())]
    Checkpoint { path: PathBuf, reason: String },
    #[error("training diverged: loss {loss} at epoch {epoch}, step {step}")]
    Diverged { epoch: usize, step: usize, loss: f32 },
    #[error("{0}")]
    Invalid(String),
}
