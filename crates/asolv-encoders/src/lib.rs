//! The A-SOLV encoder and its parts: a DINOv2 backbone, SOLV's slot model (spatial binder,
//! temporal binder, merger, decoder) and the paper's what/where head.

pub mod any;
mod attention;
pub mod baselines;
pub mod conformance;
pub mod cue_input;
pub mod default_encoder;
pub mod device;
pub mod dinov2;
pub mod encoder;
pub mod global;
pub mod head;
mod kernels;
pub mod masks;
pub mod preprocess;
pub mod resample;
pub mod slots;
pub mod training;
pub mod weights;

use std::path::PathBuf;

pub use any::AnyEncoder;
pub use burn;
pub use baselines::{Baseline, BaselineEncoder};
pub use encoder::{AsolvConfig, AsolvEncoder, Encoder, PixelLabels, WeightSource, WeightsInfo};
pub use device::{Compute, DeviceError};
pub use global::BackboneGlobal;
pub use kernels::{Matmul, bf16_hardware, matmul_description, matmul_flops, matmul_mode, set_matmul};

/// Errors of building and running encoders, each saying what was expected and what was found.
#[derive(Debug, thiserror::Error)]
pub enum EncoderError {
    #[error(transparent)]
    Format(#[from] asolv_formats::FormatError),
    #[error("{}: {error}", path.display())]
    Load { path: PathBuf, error: weights::LoadError },
    #[error("{}: {reason}", path.display())]
    Image { path: PathBuf, reason: String },
    #[error("input of shape {found:?} (C, H, W) where {expected:?} was expected")]
    InputShape { expected: [usize; 3], found: [usize; 3] },
    #[error("non-finite values (NaN or infinity) in {0}")]
    NonFinite(String),
    #[error("{0}")]
    Config(String),
    #[error("checkpoint {}: {reason}", path.display())]
    Checkpoint { path: PathBuf, reason: String },
    #[error("training diverged at step {step}: loss {loss} (lower the learning rate, or check the data)")]
    Diverged { step: usize, loss: f32 },
}

/// Err([`EncoderError::NonFinite`]) naming `what` where `t` holds a NaN or an infinity.
pub(crate) fn ensure_finite<const D: usize>(t: &burn::tensor::Tensor<D>, what: impl FnOnce() -> String) -> Result<(), EncoderError> {
    if t.clone().is_finite().all().into_scalar::<bool>() { Ok(()) } else { Err(EncoderError::NonFinite(what())) }
}
