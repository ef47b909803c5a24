//! `backbone-global`: the A-SOLV encoder's own frozen backbone without the slots, its patch
//! tokens averaged into one vector per frame (issue 23). It is the DINOv2 row's analogue for
//! a backbone asolv trained itself, and the cleanest test of the paper's claim: the same
//! features, the same frames, with and without the object-centric grouping.
//!
//! The mean of the pre-norm patch tokens, the features SOLV reads, is the pooled vector: the
//! embedded default's backbone learnt from per-token cues only, so its CLS token was never
//! trained by its objective. (For the official DINOv2 the `dinov2` baseline is the CLS row.)

use burn::tensor::Tensor;
use image::RgbImage;

use crate::encoder::read_floats;
use crate::{AsolvEncoder, Encoder, EncoderError, WeightSource, ensure_finite};

/// The name tables and caches know it by.
pub const NAME: &str = "backbone-global";

pub struct BackboneGlobal {
    encoder: AsolvEncoder,
}

impl BackboneGlobal {
    /// The backbone of `encoder`, at its input size; its slot model is not used.
    pub fn new(encoder: AsolvEncoder) -> Self {
        BackboneGlobal { encoder }
    }

    /// The weights it was built from (the slot file's too, though only the backbone is read).
    pub fn weights(&self) -> &WeightSource {
        self.encoder.weights()
    }

    /// Backbone features (B, N, D) -> their mean over the N tokens, (B, D).
    pub fn pool(features: Tensor<3>) -> Tensor<2> {
        let [b, _, d] = features.dims();
        features.mean_dim(1).reshape([b, d])
    }
}

impl Encoder for BackboneGlobal {
    fn name(&self) -> String {
        NAME.into()
    }

    fn dim(&self) -> usize {
        self.encoder.config().backbone.embed_dim
    }

    /// The backbone's configuration, input size and weights only: the slot model does not
    /// change the output.
    fn identity(&self) -> serde_json::Value {
        let config = self.encoder.config();
        serde_json::json!({
            "encoder": NAME,
            "config": { "backbone": config.backbone, "input_size": config.input_size(), "pooling": "mean of the pre-norm patch tokens" },
            "weights": self.encoder.weights().backbone_identity(),
        })
    }

    fn encode(&self, frames: &[RgbImage]) -> Result<Vec<f32>, EncoderError> {
        let pooled = Self::pool(self.encoder.backbone_features(frames)?); // (B, D)
        ensure_finite(&pooled, || "the pooled backbone features".into())?;
        read_floats(pooled)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::head::HeadConfig;
    use burn::tensor::{Device, TensorData};

    #[test]
    fn the_global_vector_is_each_channels_mean_over_the_tokens() {
        let device = Device::flex();
        // Two frames, three tokens, two channels, by hand.
        let features = Tensor::<3>::from_data(TensorData::new(vec![1.0f32, 2.0, 3.0, 4.0, 5.0, 9.0, -1.0, 0.0, 1.0, 0.0, 0.0, 3.0], [2, 3, 2]), &device);
        assert_eq!(read_floats(BackboneGlobal::pool(features)).unwrap(), vec![3.0, 5.0, 0.0, 1.0]);
    }

    #[test]
    fn the_embedded_defaults_backbone_pooled_is_its_width_and_ignores_the_slots() {
        let device = Device::flex();
        let encoder = AsolvEncoder::embedded_default(HeadConfig::default(), &device).unwrap();
        let frames: Vec<RgbImage> = (0..2).map(|i| RgbImage::from_fn(320, 240, |x, y| image::Rgb([(x / 2) as u8, (y + 40 * i) as u8, 128]))).collect();
        let features = read_floats(encoder.backbone_features(&frames).unwrap()).unwrap();
        let global = BackboneGlobal::new(encoder);
        assert_eq!(global.dim(), 128);
        let out = global.encode(&frames).unwrap();
        assert_eq!(out.len(), 2 * 128);
        // The first frame's first channel is that channel's mean over its tokens.
        let n = features.len() / (2 * 128);
        let mean = (0..n).map(|t| features[t * 128]).sum::<f32>() / n as f32;
        assert!((out[0] - mean).abs() < 1e-5 * mean.abs().max(1.0), "{} vs {mean}", out[0]);
        assert_ne!(out[..128], out[128..], "two different frames, two vectors");
        let id = global.identity();
        assert_eq!(id["encoder"], NAME);
        assert!(id["weights"]["embedded_default"]["backbone"].is_string() && id["weights"]["embedded_default"].get("slots").is_none(), "{id}");
    }
}
