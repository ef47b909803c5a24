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
//! asolv train-slots --backbone-weights bb/backbone.safetensors --sim-episodes 40 --checkpoint-every 10 --select-frames 20 --out crates/asolv-encoders/default
//! ```
//!
//! and, for the pixel readout [`PIXELS`], its cue head alone on the frozen backbone (a full
//! `train-backbone` run writes one beside its backbone, which `train-slots` copies to its out
//! folder; the shipped backbone's was not kept, so it was retrained so):
//!
//! ```text
//! asolv train-backbone --frozen-backbone crates/asolv-encoders/default/backbone.safetensors --sim-episodes 20 --steps 600 --out head
//! ```
//!
//! (`default/train.json` records the run that made the shipped slot model, `default/backbone.json`
//! the backbone's, `default/cue_head.json` the head's.) The slot model's loss uses no labels; its checkpoint (step 100 of 200) was
//! kept for its score on labelled validation frames, which [`checkpoint_selection`] reports.

use crate::EncoderError;
use crate::slots::PixelReadout;
use crate::training::backbone::Supervision;
use crate::training::selection::CheckpointSelection;

/// DINOv2-format backbone (`backbone_config` metadata).
pub const BACKBONE: &[u8] = include_bytes!("../default/backbone.safetensors");
/// SOLV-format slot model (`slot_config` metadata).
pub const SLOTS: &[u8] = include_bytes!("../default/slots.safetensors");
/// The backbone's cue head ([`crate::training::backbone::CUE_HEAD_FILE`]), trained alone on the
/// frozen backbone after the slot model (`asolv train-backbone --frozen-backbone`,
/// `default/cue_head.json`): its per-pixel moving mask is what [`PIXELS`] reads.
pub const CUE_HEAD: &[u8] = include_bytes!("../default/cue_head.safetensors");
/// How the embedded default reads each pixel's slot: by the colour of what moves, not the
/// chromaticity readout its slot file records (chosen after training, on the validation
/// frames: docs/experiments.md). `--pixels chromaticity` reads it as trained.
pub const PIXELS: PixelReadout = PixelReadout::MovingColour;

/// What supervised the embedded backbone, from its metadata.
pub fn supervision() -> Result<Option<Supervision>, EncoderError> {
    supervision_in(&asolv_formats::safetensors_io::read_bytes(BACKBONE, "embedded backbone")?)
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
        // Read with the moving mask of its cue head, not the chromaticity its file records.
        assert_eq!(encoder.config().slots, crate::slots::SlotConfig { pixels: PIXELS, ..trained.slots });
        assert_eq!(encoder.dim(), 4 * (128 + 100), "the paper's 912-d representation");
        assert!(BACKBONE.len() + SLOTS.len() + CUE_HEAD.len() <= 20 << 20, "shipped weights stay under 20 MB");
        let frame = image::RgbImage::from_pixel(320, 240, image::Rgb([90, 120, 150]));
        let out = encoder.encode(&[frame]).unwrap();
        assert!(out.iter().all(|x| x.is_finite()));
    }
}
