//! Policies trained offline on `[7 joint angles, representation]` (the paper's Section III):
//! TOTO's behaviour cloning with H-step action chunks ([`bc`]), on samples built by
//! [`samples`] and normalised as TOTO does ([`norm`]).

pub mod bc;
pub mod chunk;
pub mod mlp;
pub mod norm;
pub mod samples;

use std::path::PathBuf;

pub use bc::{BcConfig, BcPolicy, train_bc};
pub use samples::{Trajectory, bc_samples};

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
