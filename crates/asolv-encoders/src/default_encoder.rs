//! asolv's embedded default encoder. No DINOv2 or SOLV weights can be downloaded where asolv is
//! built and tested, so asolv trains its own, by the paper's recipe: a backbone pretrained on
//! simulator videos, without labels, plays DINOv2's part (a 2-block, 128-wide ViT/8 at 192x256,
//! [`crate::training::backbone::BackboneTrainConfig::sim_default`]), and SOLV's slot model,
//! merger and what/where head learn on its frozen features
//! ([`crate::training::TrainConfig::sim_default`]). The weights are shipped in the repository
//! (`crates/asolv-encoders/default/`) and compiled into the binary, so every command that needs
//! an encoder has one on a fresh machine. They are reproduced from scratch by
//!
//! ```text
//! asolv train-backbone --out bb
//! asolv train-slots --backbone-weights bb/backbone.safetensors --sim-episodes 40 --checkpoint-every 10 --select-frames 20 --pixels moving_colour --out crates/asolv-encoders/default
//! ```
//!
//! The backbone learns what stands above the table in the videos and its colour (geometry, no
//! labels); the slot model's clustering loss groups tokens by the colour its cue head predicts,
//! and its pixels are read with the head's raised mask ([`CUE_HEAD`]).
//! (`default/backbone.json` and `default/train.json` record the two runs that made the shipped
//! files.) The slot model's loss uses no labels; its checkpoint (step 490 of 500) was kept for its
//! score on labelled validation frames, which [`checkpoint_selection`] reports.

use crate::EncoderError;
use crate::training::backbone::Supervision;
use crate::training::selection::CheckpointSelection;

/// DINOv2-format backbone (`backbone_config` metadata).
pub const BACKBONE: &[u8] = include_bytes!("../default/backbone.safetensors");
/// SOLV-format slot model (`slot_config` metadata).
pub const SLOTS: &[u8] = include_bytes!("../default/slots.safetensors");
/// The backbone's cue head ([`crate::training::backbone::CUE_HEAD_FILE`]), trained with it: the
/// slot model clusters by its values, and its per-pixel raised mask is what the slot file's
/// readout (`moving_colour`) reads.
pub const CUE_HEAD: &[u8] = include_bytes!("../default/cue_head.safetensors");

/// What supervised the embedded backbone, from its metadata.
pub fn supervision() -> Result<Option<Supervision>, EncoderError> {
    supervision_in(&asolv_formats::safetensors_io::read_bytes(BACKBONE, "embedded backbone")?)
}

/// The embedded backbone's architecture, from its metadata.
pub fn backbone_config() -> Result<crate::dinov2::DinoV2Config, EncoderError> {
    let dict = asolv_formats::safetensors_io::read_bytes(BACKBONE, "embedded backbone")?;
    crate::dinov2::DinoV2Config::of(&dict).map_err(|reason| EncoderError::Config(format!("<embedded default backbone>: {reason}")))
}

/// [`supervision`] from the embedded backbone already read.
pub(crate) fn supervision_in(backbone: &asolv_formats::StateDict) -> Result<Option<Supervision>, EncoderError> {
    Supervision::of(backbone).map_err(|reason| EncoderError::Config(format!("<embedded default backbone>: {reason}")))
}

/// How the embedded slot model's checkpoint was chosen (None: the run's last), from its metadata.
pub fn checkpoint_selection() -> Result<Option<CheckpointSelection>, EncoderError> {
    selection_in(&asolv_formats::safetensors_io::read_bytes(SLOTS, "embedded slots")?)
}

/// [`checkpoint_selection`] from the embedded slot model already read.
pub(crate) fn selection_in(slots: &asolv_formats::StateDict) -> Result<Option<CheckpointSelection>, EncoderError> {
    CheckpointSelection::of(slots).map_err(|reason| EncoderError::Config(format!("<embedded default slots>: {reason}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::head::HeadConfig;
    use crate::training::TrainConfig;
    use crate::{AsolvEncoder, Encoder};
    use burn::tensor::Device;

    #[test]
    fn the_shipped_weights_are_the_configuration_the_code_trains() {
        let encoder = AsolvEncoder::embedded_default(HeadConfig::default(), &Device::flex()).unwrap();
        let trained = TrainConfig::sim_default();
        assert_eq!(encoder.config().backbone, trained.backbone);
        // Trained and chosen with `--pixels moving_colour`, which its file records.
        assert_eq!(encoder.config().slots, crate::slots::SlotConfig { pixels: crate::slots::PixelReadout::MovingColour, ..trained.slots });
        assert_eq!(encoder.dim(), 4 * (128 + 100), "the paper's 912-d representation");
        assert!(BACKBONE.len() + SLOTS.len() + CUE_HEAD.len() <= 20 << 20, "shipped weights stay under 20 MB");
        let frame = image::RgbImage::from_pixel(320, 240, image::Rgb([90, 120, 150]));
        let out = encoder.encode(&[frame]).unwrap();
        assert!(out.iter().all(|x| x.is_finite()));
    }
}
