//! The paper's Table I baselines (DESIGN §4): global image embeddings from ImageNet-style
//! encoders, each loading its published weight file by the official parameter names.
//!
//! | name     | model                                   | dim  | weight file                     |
//! |----------|-----------------------------------------|------|---------------------------------|
//! | resnet50 | torchvision ResNet-50, pooled           | 2048 | `resnet50-19c8e357.pth`         |
//! | moco     | MoCo v2 ResNet-50 (`module.encoder_q.`) | 2048 | `moco_v2_800ep_pretrain.pth.tar`|
//! | byol     | TOTO's BYOL ResNet-18                   | 512  | `BYOL_18_pour_100.pt`           |
//! | clip     | CLIP ViT-B/32 image tower, projected    | 512  | `ViT-B-32.pt` (TorchScript)     |
//! | dinov2   | DINOv2 ViT-B/14 CLS after the norm      | 768  | `dinov2_vitb14_pretrain.pth`    |
//!
//! Every frame is resized to the model's input as a whole (TOTO's sim path: no crop) and
//! normalised with the statistics the model was trained with.

pub mod clip;
pub mod resnet;

use std::path::Path;

use asolv_formats::{StateDict, sha256_file};
use burn::tensor::{Device, Tensor};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::dinov2::{DinoV2, DinoV2Config, from_hf_names};
use crate::preprocess::{IMAGENET_MEAN, IMAGENET_STD, to_tensor};
use crate::weights::ParamLoader;
use crate::encoder::read_floats;
use crate::{Encoder, EncoderError, WeightSource, WeightsInfo};
use clip::{ClipVisual, ClipVisualConfig};
use resnet::{BlockKind, ResNet, ResNetConfig};

/// OpenAI CLIP's normalisation statistics.
pub const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
pub const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_6, 0.275_777_1];

/// Input side of every baseline but CLIP (whose is its own grid times patch: 224 for B/32).
const INPUT_SIDE: usize = 224;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Baseline {
    Resnet50,
    Moco,
    Byol,
    Clip,
    Dinov2,
}

impl Baseline {
    pub const ALL: [Baseline; 5] = [Baseline::Resnet50, Baseline::Moco, Baseline::Byol, Baseline::Clip, Baseline::Dinov2];

    pub fn name(self) -> &'static str {
        match self {
            Baseline::Resnet50 => "resnet50",
            Baseline::Moco => "moco",
            Baseline::Byol => "byol",
            Baseline::Clip => "clip",
            Baseline::Dinov2 => "dinov2",
        }
    }

    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|b| b.name() == name)
    }

    /// Floats per frame with the official weights.
    pub fn dim(self) -> usize {
        ModelConfig::official(self).dim()
    }

    /// The weight file it expects and where users get it.
    pub fn weights(self) -> &'static str {
        match self {
            Baseline::Resnet50 => "resnet50-19c8e357.pth (torchvision ResNet50_Weights.IMAGENET1K_V1: https://download.pytorch.org/models/resnet50-19c8e357.pth)",
            Baseline::Moco => "moco_v2_800ep_pretrain.pth.tar (facebookresearch/moco, MoCo v2 800 epochs: https://dl.fbaipublicfiles.com/moco/moco_checkpoints/moco_v2_800ep/moco_v2_800ep_pretrain.pth.tar)",
            Baseline::Byol => "BYOL_18_pour_100.pt (TOTO's BYOL ResNet-18, assets/ of the toto_benchmark release); any {'model_state_dict': torchvision resnet} file works",
            Baseline::Clip => "ViT-B-32.pt (OpenAI CLIP, the URL in clip/clip.py _MODELS['ViT-B/32']), or an open_clip state dict with visual.* names",
            Baseline::Dinov2 => "dinov2_vitb14_pretrain.pth (facebookresearch/dinov2: https://dl.fbaipublicfiles.com/dinov2/dinov2_vitb14/dinov2_vitb14_pretrain.pth)",
        }
    }

    fn normalisation(self) -> ([f32; 3], [f32; 3]) {
        match self {
            Baseline::Clip => (CLIP_MEAN, CLIP_STD),
            _ => (IMAGENET_MEAN, IMAGENET_STD),
        }
    }

    /// Which tensors of a weight file are the encoder's, under the names its model asks for.
    fn encoder_part(self, dict: StateDict) -> StateDict {
        match self {
            // The classifier (torchvision, BYOL) or projection MLP (MoCo) is not the encoder.
            Baseline::Resnet50 | Baseline::Byol => without(dict, "fc."),
            Baseline::Moco => without(dict.sub("module.encoder_q."), "fc."),
            Baseline::Clip => dict.sub("visual."),
            Baseline::Dinov2 => from_hf_names(dict),
        }
    }
}

fn without(mut dict: StateDict, prefix: &str) -> StateDict {
    dict.tensors.retain(|k, _| !k.starts_with(prefix));
    dict
}

/// The network behind a baseline.
#[derive(Debug)]
enum Model {
    ResNet(ResNet),
    Clip(ClipVisual),
    Dino(DinoV2),
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelConfig {
    ResNet(ResNetConfig),
    Clip(ClipVisualConfig),
    Dinov2(DinoV2Config),
}

impl ModelConfig {
    /// The official architecture of a baseline.
    pub fn official(kind: Baseline) -> Self {
        match kind {
            Baseline::Resnet50 | Baseline::Moco => ModelConfig::ResNet(ResNetConfig::resnet50()),
            Baseline::Byol => ModelConfig::ResNet(ResNetConfig::resnet18()),
            Baseline::Clip => ModelConfig::Clip(ClipVisualConfig::vit_b32()),
            Baseline::Dinov2 => ModelConfig::Dinov2(DinoV2Config::vit_b14()),
        }
    }

    /// The architecture a weight file holds; depths and widths are read from the tensors, but
    /// the ResNet-50 baseline must hold Bottleneck blocks. BYOL may be a ResNet-18 or a
    /// ResNet-50, and so may MoCo: the official file is a ResNet-50, `train-baseline moco`'s a
    /// ResNet-18, which the row's identity (its config) names.
    fn infer(kind: Baseline, dict: &StateDict) -> Result<Self, String> {
        Ok(match kind {
            Baseline::Resnet50 => {
                let c = ResNetConfig::infer(dict)?;
                if c.block != BlockKind::Bottleneck {
                    return Err(format!("{} is a ResNet-50 but the file holds BasicBlocks (a ResNet-18/34: no layer1.0.conv3.weight)", kind.name()));
                }
                ModelConfig::ResNet(c)
            }
            Baseline::Moco | Baseline::Byol => ModelConfig::ResNet(ResNetConfig::infer(dict)?),
            Baseline::Clip => ModelConfig::Clip(ClipVisualConfig::infer(dict)?),
            Baseline::Dinov2 => ModelConfig::Dinov2(DinoV2Config::of(dict)?),
        })
    }

    fn build(&self, l: &mut ParamLoader) -> Model {
        match self {
            ModelConfig::ResNet(c) => Model::ResNet(ResNet::load(l, c)),
            ModelConfig::Clip(c) => Model::Clip(ClipVisual::load(l, c)),
            ModelConfig::Dinov2(c) => Model::Dino(DinoV2::load(l, c)),
        }
    }

    /// Input (H, W).
    pub fn input_size(&self) -> (usize, usize) {
        match self {
            ModelConfig::Clip(c) => (c.image_size(), c.image_size()),
            _ => (INPUT_SIDE, INPUT_SIDE),
        }
    }

    pub fn dim(&self) -> usize {
        match self {
            ModelConfig::ResNet(c) => c.dim(),
            ModelConfig::Clip(c) => c.output_dim,
            ModelConfig::Dinov2(c) => c.embed_dim,
        }
    }
}

/// The metadata key of a weight file that names the input size (H, W) a convolutional
/// baseline was trained at, as `[H, W]` (asolv's `train-baseline` writes it); without it, 224x224.
pub const INPUT_SIZE_KEY: &str = "input_size";

/// A baseline as an [`Encoder`]: frames -> (B, dim) global embeddings.
#[derive(Debug)]
pub struct BaselineEncoder {
    kind: Baseline,
    model: Model,
    config: ModelConfig,
    /// Frames are resized to this (H, W).
    input: (usize, usize),
    weights: WeightSource,
    device: Device,
}

impl BaselineEncoder {
    /// Loads a weight file in the baseline's official format (see [`Baseline::weights`]); the
    /// architecture's sizes are read from the tensors.
    pub fn from_file(kind: Baseline, path: &Path, device: &Device) -> Result<Self, EncoderError> {
        let dict = kind.encoder_part(StateDict::load(path)?);
        let config = ModelConfig::infer(kind, &dict).map_err(|reason| EncoderError::Config(format!("{}: {reason}", path.display())))?;
        let input = match (dict.info.get(INPUT_SIZE_KEY), config) {
            (None, _) => config.input_size(),
            (Some(v), ModelConfig::ResNet(_)) => match serde_json::from_value::<(usize, usize)>(v.clone()) {
                Ok((h, w)) if h >= 32 && w >= 32 => (h, w),
                _ => return Err(EncoderError::Config(format!("{}: metadata {INPUT_SIZE_KEY} {v} is not [H, W] of at least 32 each", path.display()))),
            },
            (Some(v), _) => return Err(EncoderError::Config(format!("{}: metadata {INPUT_SIZE_KEY} {v}: only the ResNet baselines take another input size", path.display()))),
        };
        let mut l = ParamLoader::from_dict(&dict, device);
        let model = config.build(&mut l);
        l.finish().map_err(|error| EncoderError::Load { path: path.to_path_buf(), error })?;
        let weights = WeightSource::Files(vec![WeightsInfo { role: kind.name().into(), path: path.to_path_buf(), sha256: sha256_file(path)? }]);
        Ok(BaselineEncoder { kind, model, config, input, weights, device: device.clone() })
    }

    /// The official architecture with random weights (deterministic for a seed): for runs
    /// where the published weights are not at hand; its features mean nothing.
    pub fn random(kind: Baseline, seed: u64, device: &Device) -> Self {
        let config = ModelConfig::official(kind);
        let model = config.build(&mut ParamLoader::random(seed, device));
        BaselineEncoder { kind, model, config, input: config.input_size(), weights: WeightSource::RandomInit { seed }, device: device.clone() }
    }

    pub fn kind(&self) -> Baseline {
        self.kind
    }

    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    pub fn weights(&self) -> &WeightSource {
        &self.weights
    }

    /// Frames are resized to this (H, W): [`ModelConfig::input_size`], or the size a ResNet
    /// file's metadata names ([`INPUT_SIZE_KEY`]).
    pub fn input_size(&self) -> (usize, usize) {
        self.input
    }

    /// Normalised images (B, 3, H, W) at [`Self::input_size`] -> embeddings (B, dim).
    pub fn forward(&self, images: Tensor<4>) -> Result<Tensor<2>, EncoderError> {
        let [_, c, h, w] = images.dims();
        let expected = self.config.input_size();
        let fits = match self.config {
            // Convolutions and DINOv2's interpolated positions take any size; CLIP does not.
            ModelConfig::Clip(_) => (h, w) == expected,
            ModelConfig::Dinov2(d) => h % d.patch_size == 0 && w % d.patch_size == 0,
            ModelConfig::ResNet(_) => h >= 32 && w >= 32,
        };
        if c != 3 || !fits {
            return Err(EncoderError::InputShape { expected: [3, expected.0, expected.1], found: [c, h, w] });
        }
        let out = match &self.model {
            Model::ResNet(m) => m.forward(images),
            Model::Clip(m) => m.forward(images),
            Model::Dino(m) => m.forward(images).cls_postnorm,
        };
        crate::ensure_finite(&out, || format!("the {} embedding", self.kind.name()))?;
        Ok(out)
    }
}

impl Encoder for BaselineEncoder {
    fn name(&self) -> String {
        match self.weights {
            WeightSource::RandomInit { .. } => format!("{} (random init)", self.kind.name()),
            _ => self.kind.name().to_string(),
        }
    }

    fn dim(&self) -> usize {
        self.config.dim()
    }

    fn identity(&self) -> serde_json::Value {
        serde_json::json!({ "encoder": self.name(), "config": self.config, "input_size": self.input, "weights": self.weights.identity() })
    }

    fn encode(&self, frames: &[RgbImage]) -> Result<Vec<f32>, EncoderError> {
        if frames.is_empty() {
            return Err(EncoderError::Config("no frames to encode".into()));
        }
        let (mean, std) = self.kind.normalisation();
        let images = to_tensor(frames, self.input, mean, std, &self.device);
        read_floats(self.forward(images)?)
    }
}
