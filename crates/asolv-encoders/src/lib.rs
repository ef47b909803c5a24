//! The A-SOLV encoder and its parts: a DINOv2 backbone, SOLV's slot model (spatial binder,
//! temporal binder, merger, decoder) and the paper's what/where head.

pub mod dinov2;
pub mod head;
pub mod resample;
pub mod slots;
pub mod weights;

pub use burn;
