//! The encoders as users see them: one interface ([`Encoder`]) over frames -> (B, dim), and the
//! A-SOLV encoder (frozen DINOv2 -> spatial binder -> merge to K -> what/where).

use std::path::{Path, PathBuf};

use asolv_formats::{StateDict, sha256_bytes, sha256_file, tensor_digest};
use burn::tensor::{Device, Tensor};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::cue_input::CueInput;
use crate::{EncoderError, ensure_finite};
use crate::dinov2::{DinoV2, DinoV2Config, from_hf_names};
use crate::head::{HeadConfig, what_where};
use crate::preprocess::{IMAGENET_MEAN, IMAGENET_STD, to_tensor};
use crate::slots::merger::merge_weights;
use crate::slots::solv::Solv;
use crate::slots::{PixelReadout, Segmentation, SlotConfig};
use crate::training::BACKBONE_DIGEST_KEY;
use crate::preprocess::resize_plane;
use crate::training::backbone::{CUE_HEAD_FILE, CueHead, Supervision};
use crate::training::selection::CheckpointSelection;
use crate::weights::ParamLoader;

/// What a frame encoder offers; every encoder (A-SOLV, baselines) implements it.
pub trait Encoder {
    /// Short name for tables and cache keys.
    fn name(&self) -> String;
    /// Floats per frame.
    fn dim(&self) -> usize;
    /// Everything that determines the output (configuration, weight-file hashes), for cache
    /// keys and reports; file locations are left out, so moving a file changes nothing.
    fn identity(&self) -> serde_json::Value;
    /// Encodes a batch of RGB frames: B * dim floats, row-major.
    fn encode(&self, frames: &[RgbImage]) -> Result<Vec<f32>, EncoderError>;
    /// The representation plus, for slot encoders, the first frame's pixel labels (a rollout
    /// GIF follows one rollout of a batch; reading every frame's pixels into slots was 7% of
    /// an evaluation's time).
    fn encode_with_first_labels(&self, frames: &[RgbImage]) -> Result<(Vec<f32>, Option<PixelLabels>), EncoderError> {
        Ok((self.encode(frames)?, None))
    }
}

/// One frame's pixels as slot labels, row-major: 0..k a merged slot, k the background.
#[derive(Debug, Clone, PartialEq)]
pub struct PixelLabels {
    pub labels: Vec<u8>,
    pub k: usize,
}

/// A weight file an encoder was built from, for sidecars and caches.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct WeightsInfo {
    pub role: String,
    pub path: PathBuf,
    pub sha256: String,
}

/// Where an encoder's parameters came from.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(rename_all = "snake_case")]
pub enum WeightSource {
    Files(Vec<WeightsInfo>),
    /// Randomly initialised: for tests and demos only; its features mean nothing.
    RandomInit { seed: u64 },
    /// asolv's default, trained on simulator videos and embedded in the binary, with what
    /// supervised its backbone (from the backbone's metadata) and how its slot model's
    /// checkpoint was chosen, where it is not the run's last (from the slot file's).
    EmbeddedDefault {
        backbone_sha256: String,
        slots_sha256: String,
        supervision: Option<Supervision>,
        #[serde(default)]
        checkpoint_selection: Option<CheckpointSelection>,
    },
}

impl WeightSource {
    /// What of the source determines an encoder's output (hashes, not locations), for
    /// [`Encoder::identity`].
    pub fn identity(&self) -> serde_json::Value {
        match self {
            WeightSource::Files(files) => serde_json::json!(files.iter().map(|f| (f.role.clone(), f.sha256.clone())).collect::<std::collections::BTreeMap<_, _>>()),
            WeightSource::RandomInit { seed } => serde_json::json!({ "random_init": seed }),
            WeightSource::EmbeddedDefault { backbone_sha256, slots_sha256, .. } => {
                serde_json::json!({ "embedded_default": { "backbone": backbone_sha256, "slots": slots_sha256 } })
            }
        }
    }

    /// [`Self::identity`] of the backbone alone (the files' "backbone" role), for encoders
    /// that read the backbone without the slot model.
    pub fn backbone_identity(&self) -> serde_json::Value {
        match self {
            WeightSource::Files(files) => serde_json::json!(files.iter().filter(|f| f.role == "backbone").map(|f| (f.role.clone(), f.sha256.clone())).collect::<std::collections::BTreeMap<_, _>>()),
            WeightSource::RandomInit { .. } => self.identity(),
            WeightSource::EmbeddedDefault { backbone_sha256, .. } => serde_json::json!({ "embedded_default": { "backbone": backbone_sha256 } }),
        }
    }
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct AsolvConfig {
    pub backbone: DinoV2Config,
    pub slots: SlotConfig,
    pub head: HeadConfig,
}

impl AsolvConfig {
    /// Input (H, W) in pixels: the slot model's token grid times the patch size.
    pub fn input_size(&self) -> (usize, usize) {
        let p = self.backbone.patch_size;
        (self.slots.grid.0 * p, self.slots.grid.1 * p)
    }

    pub fn dim(&self) -> usize {
        self.head.dim(self.slots.slot_dim)
    }
}

pub struct AsolvEncoder {
    backbone: DinoV2,
    /// SOLV's slot model: the spatial binder makes the representation; the temporal binder and
    /// decoder only the segmentation ([`Self::segment`]).
    solv: Solv,
    /// What the slot model reads besides the features, where it was trained so.
    cue_input: Option<CueInput>,
    /// The backbone's cue head, for [`PixelReadout::MovingColour`]; or why there is none.
    pixel_cues: Result<CueHead, String>,
    config: AsolvConfig,
    weights: WeightSource,
    device: Device,
}

/// One batch segmented ([`AsolvEncoder::segment`]).
pub struct Segmented {
    pub output: AsolvOutput,
    /// The segmentation into the K merged slots over the token grid, (B, K, N).
    pub masks: Tensor<3>,
    /// Per frame, each pixel's slot at the frame's own size (K for background), read as the
    /// slot configuration says ([`crate::masks::assign_pixels`]).
    pub labels: Vec<Vec<u8>>,
}

/// One batch through the encoder.
pub struct AsolvOutput {
    /// (B, dim)
    pub representation: Tensor<2>,
    /// Merged slot masks over the token grid: (B, K, N), rows sum to 1.
    pub masks: Tensor<3>,
}

impl AsolvEncoder {
    /// Builds the encoder from a DINOv2 weight file (official `.pth`, or safetensors with official
    /// or Hugging Face names) and a SOLV checkpoint (`torch.save` or safetensors). The backbone
    /// size is read from the weights; the slot model's from the checkpoint's `args` when present.
    pub fn from_files(backbone: &Path, slots: &Path, head: HeadConfig, device: &Device) -> Result<Self, EncoderError> {
        let weights = WeightSource::Files(vec![
            WeightsInfo { role: "backbone".into(), path: backbone.to_path_buf(), sha256: sha256_file(backbone)? },
            WeightsInfo { role: "slots".into(), path: slots.to_path_buf(), sha256: sha256_file(slots)? },
        ]);
        let files = (backbone.to_path_buf(), slots.to_path_buf());
        let head_file = backbone.with_file_name(CUE_HEAD_FILE);
        let cue_head = if head_file.exists() { StateDict::load(&head_file).map_err(|e| format!("{}: {e}", head_file.display())) } else { Err(format!("no {} beside {}", CUE_HEAD_FILE, backbone.display())) };
        Self::from_dicts(StateDict::load(backbone)?, StateDict::load(slots)?, cue_head, head, weights, &files, device)
    }

    /// asolv's embedded default (see [`crate::default_encoder`]).
    pub fn embedded_default(head: HeadConfig, device: &Device) -> Result<Self, EncoderError> {
        use crate::default_encoder::{BACKBONE, SLOTS};
        let dict = |bytes: &[u8], name: &str| asolv_formats::safetensors_io::read_bytes(bytes, name);
        let files = (PathBuf::from("<embedded default backbone>"), PathBuf::from("<embedded default slots>"));
        let backbone = dict(BACKBONE, "embedded backbone")?;
        let supervision = crate::default_encoder::supervision_in(&backbone)?;
        let slots = dict(SLOTS, "embedded slots")?;
        let checkpoint_selection = crate::default_encoder::selection_in(&slots)?;
        let weights = WeightSource::EmbeddedDefault { backbone_sha256: sha256_bytes(BACKBONE), slots_sha256: sha256_bytes(SLOTS), supervision, checkpoint_selection };
        let cue_head = dict(crate::default_encoder::CUE_HEAD, "embedded cue head").map_err(|e| e.to_string());
        Self::from_dicts(backbone, slots, cue_head, head, weights, &files, device)
    }

    /// `files` name the two dicts in errors; `cue_head` is the backbone's cue head file
    /// ([`CUE_HEAD_FILE`]), or why there is none.
    fn from_dicts(dino: StateDict, solv: StateDict, cue_head: Result<StateDict, String>, head: HeadConfig, weights: WeightSource, files: &(PathBuf, PathBuf), device: &Device) -> Result<Self, EncoderError> {
        let (backbone, slots) = (&files.0, &files.1);
        let dino = from_hf_names(dino);
        let backbone_config = DinoV2Config::of(&dino).map_err(|reason| EncoderError::Config(format!("{}: {reason}", backbone.display())))?;
        let solv = solv.strip_prefix("module.");
        let cue_input = CueInput::from_slot_dict(&solv, &dino, backbone_config.embed_dim, backbone_config.patch_size, device)
            .map_err(|e| EncoderError::Config(format!("{}: {e}", slots.display())))?;
        let solv = CueInput::without(solv);
        let cue_channels = cue_input.as_ref().map_or(0, CueInput::channels);
        let input_dim = backbone_config.embed_dim + cue_channels;
        let slot_config = match solv.info.get("args") {
            Some(args) => SlotConfig::from_solv_args(args, input_dim)
                .map_err(|reason| EncoderError::Config(format!("{}: {reason}", slots.display())))?,
            None => SlotConfig::solv_for(&solv, input_dim)
                .map_err(|reason| EncoderError::Config(format!("{}: {reason}", slots.display())))?,
        };
        let config = AsolvConfig { backbone: backbone_config, slots: slot_config, head };
        config.validate(cue_channels)?;
        // asolv's slot files name the backbone they were trained on; SOLV's do not.
        if let Some(trained_on) = solv.info.get(BACKBONE_DIGEST_KEY) {
            let digest = tensor_digest(&dino);
            if trained_on.as_str() != Some(digest.as_str()) {
                return Err(EncoderError::Config(format!(
                    "{} was trained on another backbone (digest {trained_on}) than {} (digest {digest:?}): a slot model reads only the features it was trained on",
                    slots.display(),
                    backbone.display()
                )));
            }
        }
        let mut l = ParamLoader::from_dict(&dino, device);
        let backbone_model = DinoV2::load(&mut l, &config.backbone);
        l.finish().map_err(|error| EncoderError::Load { path: backbone.to_path_buf(), error })?;
        let solv_model = Solv::from_state_dict(&solv, &config.slots, device)
            .map_err(|error| EncoderError::Load { path: slots.to_path_buf(), error })?;
        let pixel_cues = cue_head.and_then(|head| CueHead::from_dict(&head, &dino, config.backbone.embed_dim, config.backbone.patch_size, device).map_err(|e| e.to_string()));
        AsolvEncoder { backbone: backbone_model, solv: solv_model, cue_input, pixel_cues, config, weights, device: device.clone() }.checked_readout()
    }

    /// A randomly initialised encoder (deterministic for a seed).
    pub fn random(config: AsolvConfig, seed: u64, device: &Device) -> Result<Self, EncoderError> {
        config.validate(0)?;
        let mut l = ParamLoader::random(seed, device);
        let backbone = DinoV2::load(&mut l, &config.backbone);
        let solv = Solv::load(&mut l, &config.slots);
        let pixel_cues = Err("a randomly initialised encoder has no cue head".to_string());
        AsolvEncoder { backbone, solv, cue_input: None, pixel_cues, config, weights: WeightSource::RandomInit { seed }, device: device.clone() }.checked_readout()
    }

    /// Reads segmentations from other masks or pixels than the model's configuration says (to
    /// compare readouts of the same weights); the representation is unchanged. A readout the
    /// encoder lacks the parts for is an error.
    pub fn with_readout(mut self, segmentation: Option<Segmentation>, pixels: Option<PixelReadout>) -> Result<Self, EncoderError> {
        let slots = &mut self.config.slots;
        slots.segmentation = segmentation.unwrap_or(slots.segmentation);
        slots.pixels = pixels.unwrap_or(slots.pixels);
        self.checked_readout()
    }

    /// Itself, where it has what its pixel readout needs.
    fn checked_readout(self) -> Result<Self, EncoderError> {
        match (&self.config.slots.pixels, &self.pixel_cues) {
            (PixelReadout::MovingColour, Err(why)) => Err(EncoderError::Config(format!("the moving_colour pixel readout needs the backbone's cue head, the per-pixel mask (moving or raised) it predicts ({why})"))),
            (PixelReadout::MovingColour, Ok(head)) if !head.predicts_mask() => Err(EncoderError::Config("the moving_colour pixel readout needs a cue head that predicts the cue \"moving\" or \"raised\"; this one predicts neither".into())),
            _ => Ok(self),
        }
    }

    pub fn config(&self) -> &AsolvConfig {
        &self.config
    }

    pub fn weights(&self) -> &WeightSource {
        &self.weights
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Normalised frames (B, 3, H, W) at the encoder's input size -> representation and masks.
    pub fn forward(&self, images: Tensor<4>) -> Result<AsolvOutput, EncoderError> {
        self.run(images, false).map(|(out, _)| out)
    }

    /// [`Self::forward`] plus the segmentation into the K merged slots, (B, K, N), per token
    /// weights over the K slots summing to 1 (less a background layer's share, if the decoder
    /// has one): SOLV's decoder masks ([`Solv::segment_frames`]), as SOLV evaluates
    /// segmentation (argmax over slots), or the spatial binder's assignment where the model
    /// says so ([`Segmentation::Binder`]). The spatial attention of `masks` is normalised over
    /// tokens, which favours small slots.
    /// Each frame's pixels then go to slots as [`Segmented::labels`] says.
    pub fn segment(&self, frames: &[RgbImage]) -> Result<Segmented, EncoderError> {
        self.segment_first(frames, frames.len())
    }

    /// [`Self::segment`] with [`Segmented::labels`] for the first `labelled` frames only.
    fn segment_first(&self, frames: &[RgbImage], labelled: usize) -> Result<Segmented, EncoderError> {
        let features = self.features_of(self.preprocess(frames)?)?;
        let labelled = labelled.min(frames.len());
        // The readout's mask (raised or moving), for the frames to label only.
        let moving = match (self.config.slots.pixels, &self.pixel_cues) {
            (PixelReadout::MovingColour, Ok(head)) => head.mask_pixels(features.clone().narrow(0, 0, labelled), self.config.slots.grid).map(read_floats).transpose()?,
            _ => None,
        };
        let (output, segments) = self.slots_on(features, true)?;
        let masks = segments.expect("segments were asked for");
        let values = read_floats(masks.clone())?;
        let (k, n) = (self.config.head.k, self.config.slots.tokens());
        let input = self.config.input_size();
        let labels = frames
            .iter()
            .take(labelled)
            .enumerate()
            .map(|(i, frame)| {
                let size = (frame.height() as usize, frame.width() as usize);
                let moving = moving.as_ref().map(|m| resize_plane(&m[i * input.0 * input.1..(i + 1) * input.0 * input.1], input, size));
                crate::masks::assign_pixels(&values[i * k * n..(i + 1) * k * n], k, self.config.slots.grid, frame, self.config.slots.pixels, moving.as_deref())
            })
            .collect();
        Ok(Segmented { output, masks, labels })
    }

    fn run(&self, images: Tensor<4>, segment: bool) -> Result<(AsolvOutput, Option<Tensor<3>>), EncoderError> {
        let features = self.features_of(images)?;
        self.slots_on(features, segment)
    }

    /// Normalised frames (B, 3, H, W) -> the backbone's features (B, N, D), the CLS token
    /// dropped, pre-norm: what SOLV reads.
    fn features_of(&self, images: Tensor<4>) -> Result<Tensor<3>, EncoderError> {
        let [_, c, h, w] = images.dims();
        let expected = self.config.input_size();
        if c != 3 || (h, w) != expected {
            return Err(EncoderError::InputShape { expected: [3, expected.0, expected.1], found: [c, h, w] });
        }
        ensure_finite(&images, || "input images".into())?;
        let tokens = self.backbone.tokens(images, None);
        let t = tokens.dims()[1];
        Ok(tokens.narrow(1, 1, t - 1))
    }

    /// The slot model alone, after the backbone: its features (B, N, D), the pre-norm patch
    /// tokens without the CLS token, N the token grid's size and D the backbone's width ->
    /// representation and masks, as [`Self::forward`] on the frames they came from.
    pub fn forward_features(&self, features: Tensor<3>) -> Result<AsolvOutput, EncoderError> {
        let [_, n, d] = features.dims();
        let (grid, width) = (self.config.slots.grid, self.config.backbone.embed_dim);
        if (n, d) != (grid.0 * grid.1, width) {
            return Err(EncoderError::Config(format!("features of {n} tokens x {d}, but this encoder's slot model takes {} tokens ({}x{}) x {width}", grid.0 * grid.1, grid.0, grid.1)));
        }
        ensure_finite(&features, || "input features".into())?;
        self.slots_on(features, false).map(|(out, _)| out)
    }

    fn slots_on(&self, features: Tensor<3>, segment: bool) -> Result<(AsolvOutput, Option<Tensor<3>>), EncoderError> {
        let inputs = match &self.cue_input {
            Some(cues) => cues.append(features), // (B, N, D + C)
            None => features,
        };
        let s = self.solv.s_bind.forward(inputs, None);
        let out = what_where(s.slots.clone(), s.attn.clone(), self.config.slots.grid, &self.config.head, &self.device);
        ensure_finite(&out.representation, || "the representation".into())?;
        let k = out.masks.dims()[1];
        let segments = segment.then(|| match self.config.slots.segmentation {
            Segmentation::Decoder => self.solv.segment_frames(s.slots, s.attn, &out.labels, k),
            Segmentation::Binder => merge_weights(s.assign, &out.labels, k, &self.device),
        });
        Ok((AsolvOutput { representation: out.representation, masks: out.masks }, segments))
    }

    /// The backbone's features of RGB frames, what the slot model reads: (B, N, D), pre-norm
    /// patch tokens without the CLS token.
    pub fn backbone_features(&self, frames: &[RgbImage]) -> Result<Tensor<3>, EncoderError> {
        self.features_of(self.preprocess(frames)?)
    }

    /// Resizes and normalises RGB frames (DESIGN §2.1), then [`Self::forward`].
    pub fn encode_images(&self, frames: &[RgbImage]) -> Result<AsolvOutput, EncoderError> {
        self.forward(self.preprocess(frames)?)
    }

    fn preprocess(&self, frames: &[RgbImage]) -> Result<Tensor<4>, EncoderError> {
        if frames.is_empty() {
            return Err(EncoderError::Config("no frames to encode".into()));
        }
        Ok(to_tensor(frames, self.config.input_size(), IMAGENET_MEAN, IMAGENET_STD, &self.device))
    }
}

impl Encoder for AsolvEncoder {
    fn name(&self) -> String {
        let h = &self.config.head;
        format!("asolv-k{}{}", h.k, if h.what_only { "-what" } else { "" })
    }

    fn dim(&self) -> usize {
        self.config.dim()
    }

    fn identity(&self) -> serde_json::Value {
        serde_json::json!({ "encoder": self.name(), "config": self.config, "weights": self.weights.identity() })
    }

    fn encode(&self, frames: &[RgbImage]) -> Result<Vec<f32>, EncoderError> {
        let out = self.encode_images(frames)?;
        read_floats(out.representation)
    }

    fn encode_with_first_labels(&self, frames: &[RgbImage]) -> Result<(Vec<f32>, Option<PixelLabels>), EncoderError> {
        let segmented = self.segment_first(frames, 1)?;
        let first = segmented.labels.into_iter().next().map(|labels| PixelLabels { labels, k: self.config.head.k });
        Ok((read_floats(segmented.output.representation)?, first))
    }
}

pub(crate) fn read_floats<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>, EncoderError> {
    t.try_into_vec_as::<f32>().map_err(|e| EncoderError::Config(format!("reading encoder output: {e:?}")))
}

impl AsolvConfig {
    /// Checks that the parts fit, the slot model reading the backbone's features and
    /// `cue_channels` values more per token (its [`CueInput`]).
    fn validate(&self, cue_channels: usize) -> Result<(), EncoderError> {
        let (b, s, h) = (&self.backbone, &self.slots, &self.head);
        let problem = if s.input_dim != b.embed_dim + cue_channels {
            Some(format!("slot model expects {}-d inputs, backbone gives {} features and its cue input {} values", s.input_dim, b.embed_dim, cue_channels))
        } else if h.k == 0 || h.k > s.num_slots {
            Some(format!("cannot merge {} slots into {} (choose 1..={})", s.num_slots, h.k, s.num_slots))
        } else if b.embed_dim % b.num_heads != 0 {
            Some(format!("embed dim {} is not divisible by {} heads", b.embed_dim, b.num_heads))
        } else {
            None
        };
        problem.map_or(Ok(()), |p| Err(EncoderError::Config(p)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    #[test]
    fn a_binder_segmentation_is_the_binders_assignment_merged_and_leaves_the_encoding_alone() {
        let device = Device::flex();
        let backbone = DinoV2Config { embed_dim: 32, depth: 1, num_heads: 2, patch_size: 8, pos_grid: 4, ..DinoV2Config::vit_s14() };
        let slots = SlotConfig { num_slots: 6, slot_dim: 16, iters: 2, grid: (3, 4), input_dim: 32, context_frames: 0, decoder_hidden: 16, target_dim: 192, background_layer: false, segmentation: Segmentation::Binder, pixels: Default::default(), seeded_starts: false };
        let config = AsolvConfig { backbone, slots, head: HeadConfig { k: 3, ..Default::default() } };
        let binder = AsolvEncoder::random(config, 1, &device).unwrap();
        let decoder = AsolvEncoder::random(AsolvConfig { slots: SlotConfig { segmentation: Segmentation::Decoder, ..slots }, ..config }, 1, &device).unwrap();
        let frames: Vec<RgbImage> = (0..2).map(|i| RgbImage::from_fn(32, 24, |x, y| image::Rgb([(x * 8) as u8, (y * 10 + i * 90) as u8, ((x + y) * 5) as u8]))).collect();
        let (b, d) = (binder.segment(&frames).unwrap(), decoder.segment(&frames).unwrap());
        let ((out_b, seg_b), (out_d, seg_d)) = ((b.output, b.masks), (d.output, d.masks));
        let (rb, rd) = (read_floats(out_b.representation).unwrap(), read_floats(out_d.representation).unwrap());
        assert_eq!(rb, rd, "where masks are read does not change the representation");
        assert_eq!(seg_b.dims(), [2, 3, 12]);
        // The binder's assignment sums to 1 over the slots, so its merged form does over K.
        let off = (seg_b.clone().sum_dim(1) - 1.0).abs().max().into_scalar::<f32>();
        assert!(off < 1e-5, "{off}");
        let diff = (seg_b - seg_d).abs().max().into_scalar::<f32>();
        assert!(diff > 1e-3, "the two segmentations are different masks");
        // One label per pixel of each frame at its own size, K for background at most.
        assert_eq!(b.labels.len(), 2);
        assert!(b.labels.iter().all(|l| l.len() == 32 * 24 && l.iter().all(|&s| s <= 3)));
        // A readout that needs a cue head the encoder lacks is refused, saying what it needs.
        let err = binder.with_readout(None, Some(PixelReadout::MovingColour)).err().expect("refused").to_string();
        assert!(err.contains("needs the backbone's cue head") && err.contains("no cue head"), "{err}");
    }

    #[test]
    fn the_slot_model_alone_on_the_backbones_features_gives_the_encoders_output_and_checks_its_input() {
        let device = Device::flex();
        let backbone = DinoV2Config { embed_dim: 32, depth: 1, num_heads: 2, patch_size: 8, pos_grid: 4, ..DinoV2Config::vit_s14() };
        let slots = SlotConfig { num_slots: 6, slot_dim: 16, iters: 2, grid: (3, 4), input_dim: 32, context_frames: 0, decoder_hidden: 16, target_dim: 192, background_layer: false, segmentation: Segmentation::Decoder, pixels: Default::default(), seeded_starts: false };
        let enc = AsolvEncoder::random(AsolvConfig { backbone, slots, head: HeadConfig { k: 3, ..Default::default() } }, 2, &device).unwrap();
        let n = 2 * 3 * 24 * 32;
        let images = Tensor::<4>::from_data(TensorData::new((0..n).map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0).collect::<Vec<f32>>(), [2, 3, 24, 32]), &device);
        let tokens = enc.backbone.tokens(images.clone(), None);
        let whole = enc.forward(images).unwrap();
        let alone = enc.forward_features(tokens.clone().narrow(1, 1, 12)).unwrap();
        assert_eq!(read_floats(alone.representation).unwrap(), read_floats(whole.representation).unwrap());
        assert_eq!(read_floats(alone.masks).unwrap(), read_floats(whole.masks).unwrap());
        // With the CLS token left in: one token too many, named in the error.
        let err = enc.forward_features(tokens.clone()).err().unwrap().to_string();
        assert!(err.contains("13 tokens x 32") && err.contains("12 tokens (3x4) x 32"), "{err}");
        let mut v = read_floats(tokens.narrow(1, 1, 12)).unwrap();
        v[5] = f32::NAN;
        let nan = Tensor::<3>::from_data(TensorData::new(v, [2, 12, 32]), &device);
        assert!(matches!(enc.forward_features(nan), Err(EncoderError::NonFinite(_))));
    }
}
