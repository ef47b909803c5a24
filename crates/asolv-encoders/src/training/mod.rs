//! SOLV training (DESIGN §3): per sample a 5-frame window, 50% of each frame's tokens dropped
//! before the ViT blocks, the spatial binder on every frame, the temporal binder, the merger
//! on the middle frame (skipped at random early in training), the decoder, and MSE against the
//! middle frame's targets. Adam with linear warm-up and exponential decay, global-norm
//! gradient clipping.
//!
//! Two targets: SOLV's frozen backbone features (pre-training on DINOv2, or fine-tuning from a
//! SOLV checkpoint), and the middle frame's normalised pixel patches, which train a small
//! backbone from scratch together with the slot model (asolv's embedded default: no DINOv2 can
//! be downloaded here, and a pixel target cannot collapse).
//!
//! Training is deterministic for a seed: step `s` draws its windows, token subsets and merge
//! skips from a generator seeded by (seed, s) alone, and seeds the backend's generator (SOLV's
//! dropout 0.1 in the slot MLP and the temporal transformer) from them too, so a run resumed
//! from its last checkpoint after a kill ends with exactly the weights of an uninterrupted one.
//! (The backend's generator is global: nothing else in the process may draw from it meanwhile.) Checkpoints
//! (`step_NNNNNNN.safetensors` + `.optim` + `progress.json`, the last written last) go to
//! `DIR/checkpoint` every `checkpoint_every` steps, atomically; the trained model is written as
//! `DIR/backbone.safetensors` (DINOv2 names) and `DIR/slots.safetensors` (SOLV names), which
//! [`crate::AsolvEncoder::from_files`] loads.
//!
//! Not reproduced: PyTorch's dropout on the temporal transformer's attention weights.

pub mod adam;
pub mod augment;
pub mod backbone;
pub mod byol;
pub mod moco;
pub mod resnet_train;
mod checkpoint;
pub mod schedule;
pub mod selection;
pub mod two_view;
pub mod videos;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use asolv_formats::{StateDict, safetensors_io, tensor_digest};
use checkpoint::{checkpoint_err, load_checkpoint, read_progress, save_checkpoint};
use burn::module::Module;
use adam::adam;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use rand::seq::index::sample;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::EncoderError;
use crate::cue_input::CueInput;
use crate::dinov2::{DinoV2, DinoV2Config, patchify};
use crate::preprocess::{IMAGENET_MEAN, IMAGENET_STD, normalised};
use crate::slots::{PixelReadout, Segmentation, SlotConfig, standardised_tokens};
use crate::slots::solv::{MergeMode, Solv, reconstruction_loss};
use crate::weights::{ParamLoader, ParamRecord, export_state_dict};
use schedule::{clip_global_norm, learning_rate, merge_skip_probability};
use videos::{VideoSource, Window, sample_windows};

/// What the decoder reconstructs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Target {
    /// The middle frame's backbone features (all tokens, pre-norm); the backbone is frozen.
    BackboneFeatures,
    /// The middle frame's normalised pixel patches (3 * p * p per token); the backbone trains.
    PixelPatches,
    /// The pixel patches and the same patches of the middle frame's depth map, standardised
    /// per frame (4 * p * p per token); the backbone trains on colour input alone. Depth, as
    /// SAVi++ found, tells the slots where one surface ends and another begins, which colour
    /// cannot on a pale robot before a pale table; only training needs it (the simulator's
    /// depth camera), encoding does not.
    PixelPatchesAndDepth,
    /// The pixel patches minus those of the videos' background, the per-pixel median of their
    /// frames (3 * p * p per token). Under a fixed camera the static scene then reconstructs to
    /// zero from any slot, and the loss is all in what moves or differs between episodes (the
    /// robot, cup, spheres, container), so slots cannot pay off by tiling the static table.
    ForegroundPatches,
}

impl Target {
    /// Values per token for patches of `p` pixels and a backbone `features` wide.
    pub fn dim(self, p: usize, features: usize) -> usize {
        match self {
            Target::BackboneFeatures => features,
            Target::PixelPatches | Target::ForegroundPatches => 3 * p * p,
            Target::PixelPatchesAndDepth => 4 * p * p,
        }
    }

    pub fn needs_depth(self) -> bool {
        self == Target::PixelPatchesAndDepth
    }
}

/// The values the clustering loss groups tokens by.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClusterValues {
    #[default]
    Chromaticity,
    BackboneFeatures,
    /// The cues a backbone from `asolv train-backbone` predicts for each token from its frozen
    /// features (its cue head, [`backbone::CueHead`]): what it was taught tells objects apart,
    /// without the rest of the features (position, shading).
    BackboneCues,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub backbone: DinoV2Config,
    pub slots: SlotConfig,
    pub target: Target,
    /// Whether backbone tokens get the ViT's learned position embedding (DINOv2: yes). Off, it
    /// is zero and untrained: from scratch, position-laden tokens make slot attention cut the
    /// frame into stripes instead of objects.
    pub backbone_positions: bool,
    /// Whether the decoder adds SOLV's learned per-position code `pos_dec` (SOLV: yes). Off, it
    /// is zero and untrained (see [`Solv::without_decoder_positions`]).
    pub decoder_positions: bool,
    /// Whether the spatial binder learns where each slot starts (SOLV: yes). Off, every slot
    /// starts at the grid's centre with its whole spread ([`Solv::with_centred_start`]).
    #[serde(default = "yes")]
    pub learned_slot_starts: bool,
    pub batch_size: usize,
    pub epochs: usize,
    /// Optimizer steps per epoch (the merge-skip schedule counts epochs).
    pub steps_per_epoch: usize,
    pub lr: f64,
    /// Fraction of all steps spent warming up linearly (SOLV: 5%).
    pub warmup_fraction: f64,
    /// Global gradient-norm bound (SOLV: 1.0).
    pub grad_clip: f32,
    /// Fraction of each frame's tokens kept before the ViT blocks (SOLV: 0.5).
    pub token_keep: f64,
    /// The merger's cosine-distance cut in training (SOLV: 0.12; 0: no merging in training;
    /// negative is refused).
    pub merge_distance: f64,
    /// Weight of the motion-mask loss, with the decoder's background layer (0: none): the
    /// binary cross-entropy between each token's share of slots (1 less the background's
    /// alpha) and the share of its pixels that differ from the videos' median frame, as Bao et
    /// al. (2022) supervise slot masks with motion segments. Without it the background layer
    /// learns to explain every pixel and the slots none (the frame differs from the median on
    /// a few percent of it).
    #[serde(default)]
    pub motion_mask_weight: f64,
    /// Weight of the chromaticity clustering loss (0: none): soft k-means of the middle
    /// frame's kept tokens by their pixels' chromaticity (colour without brightness) under the
    /// spatial binder's assignment of tokens to slots, the centroids the assignment's weighted
    /// means. Colour without shading tells apart the scene's objects (the grey robot, the
    /// yellow container, the red cup) where brightness does not, so the binder is taught to
    /// group tokens by object; such a model segments by that assignment
    /// ([`crate::slots::Segmentation::Binder`]).
    #[serde(default)]
    pub cluster_weight: f64,
    /// What the clustering loss clusters: the pixels' chromaticity, or the frozen backbone's
    /// features (each token's standardised over its channels), which on a pretrained backbone
    /// carry more than colour (e.g. motion).
    #[serde(default)]
    pub cluster_on: ClusterValues,
    /// Whether the clustering loss weighs each token by the inverse of how many of its frame's
    /// tokens share its values ([`balancing_weights`]), so that every thing in a frame counts
    /// alike. It needs clustering on the colour of what stands out ([`ClusterValues::BackboneCues`]
    /// from a cue head with the moving or the raised cues), on whose scale [`backbone::AFFINITY_SCALE`] is
    /// set (a patch of 64 pixels' chromaticities is not: within one object it differs by
    /// more than that).
    #[serde(default)]
    pub cluster_balanced: bool,
    /// Weight of the slot-value loss (0: none; needs the clustering loss's values): each
    /// middle-frame slot of the spatial binder carries in its first V channels the clustering
    /// values of the tokens it is assigned ([`slot_value_loss`]). Without it the
    /// slots of a frame take two vectors, one for the background and one for whatever moves, and
    /// the binder tells objects apart by position alone, so the merger, which compares the
    /// vectors, cannot.
    #[serde(default)]
    pub slot_value_weight: f64,
    /// How many times the values the slots carry under the slot-value loss (the loss itself
    /// divided by its square, so that its pull on the assignment is the scale's alone). The
    /// merger compares whole slot vectors, in which 3 colour channels of about 0.3 apart weigh
    /// little beside the other 125; carried larger, they tell the merger the objects apart.
    #[serde(default = "unit_scale")]
    pub slot_value_scale: f64,
    /// Whether the spatial binder reads the backbone's cue values beside its features, and how
    /// many times them (0: it reads the features alone, as SOLV's): see [`crate::cue_input`].
    /// The slot model's input is then `slots.input_dim` = the backbone's width + the cue
    /// head's value channels.
    #[serde(default)]
    pub cue_input_scale: f64,
    pub seed: u64,
    pub checkpoint_every: usize,
    /// What supervised a pretrained backbone (from its file's metadata); None when the backbone
    /// trains here, or for DINOv2's files, which record none.
    #[serde(default)]
    pub backbone_supervision: Option<backbone::Supervision>,
}

/// Epochs of 100 steps the default's slot model trains: with 12 balanced slots its validation
/// mIoU still rises at step 490 (0.785); over 300 steps one seed of two plateaued at 0.49
/// (docs/experiments.md).
const SIM_DEFAULT_EPOCHS: usize = 5;
/// Slots the default's binder starts from, before the head merges them to K: 12 gave the cup
/// its own slot (8 left it 0.15 at best, docs/experiments.md).
const SIM_DEFAULT_SLOTS: usize = 12;

impl TrainConfig {
    /// SOLV's YouTube-VIS recipe on DINOv2 ViT-B/14 features at 336x504.
    pub fn solv(steps_per_epoch: usize) -> Self {
        TrainConfig {
            backbone: DinoV2Config::vit_b14(),
            slots: SlotConfig::solv(),
            target: Target::BackboneFeatures,
            backbone_positions: true,
            decoder_positions: true,
            learned_slot_starts: true,
            batch_size: 48,
            epochs: 180,
            steps_per_epoch,
            lr: 4e-4,
            warmup_fraction: 0.05,
            grad_clip: 1.0,
            token_keep: 0.5,
            merge_distance: 0.12,
            motion_mask_weight: 0.0,
            cluster_weight: 0.0,
            cluster_on: ClusterValues::Chromaticity,
            cluster_balanced: false,
            slot_value_weight: 0.0,
            slot_value_scale: 1.0,
            cue_input_scale: 0.0,
            seed: 0,
            checkpoint_every: 500,
            backbone_supervision: None,
        }
    }

    /// asolv's first embedded default (to 0.2): a 2-block, 128-wide ViT/8 at 96x128 trained from
    /// scratch with SOLV's slot model (8 slots of 128, so the head still gives 4 x (128 + 100) =
    /// 912) on pixel patches of simulator videos, sized to train in under half an hour on 2
    /// cores: single-frame windows, a 128-wide decoder, and neither the backbone's nor the
    /// decoder's absolute position codes (both zero and untrained), without which slots
    /// partition the static scene by position rather than by content; and the chromaticity
    /// clustering loss (weight 1), which makes the segments follow colour (not objects: the
    /// robot with the table, the cup and the container with the floor).
    pub fn sim_scratch() -> Self {
        let backbone = DinoV2Config { embed_dim: 128, depth: 2, num_heads: 2, patch_size: 8, pos_grid: 16, ..DinoV2Config::vit_s14() };
        let slots = SlotConfig {
            num_slots: 8,
            slot_dim: 128,
            iters: 3,
            grid: (12, 16),
            input_dim: 128,
            context_frames: 0,
            decoder_hidden: 128,
            target_dim: 3 * 8 * 8,
            background_layer: false,
            segmentation: Default::default(),
            pixels: Default::default(),
            seeded_starts: false,
        };
        let mut config = TrainConfig {
            backbone,
            slots,
            target: Target::PixelPatches,
            backbone_positions: false,
            decoder_positions: false,
            batch_size: 16,
            epochs: 12,
            checkpoint_every: 100,
            ..Self::solv(100)
        };
        config.set_cluster_weight(1.0);
        config
    }

    /// asolv's embedded default, SOLV's recipe on a stand-in for DINOv2: the slot model of
    /// [`Self::sim_scratch`] on the frozen features of a backbone pretrained by `asolv
    /// train-backbone` ([`backbone::BackboneTrainConfig::sim_default`]: a 2-block, 128-wide
    /// ViT/8 at 192x256, a 24x32 token grid), which it reconstructs (SOLV's target). On top of
    /// SOLV's objective, which alone gives one segment or position stripes here: the clustering
    /// loss on the colour of what stands above the table that the backbone's cue head predicts
    /// (of what moves, with a backbone trained on the moving cues), the slot-value
    /// loss (each slot carries that colour at scale 1, so the merger tells objects apart by it;
    /// 10 gave the container 0.02 against 0.38 at 100 steps, docs/experiments.md) and slots
    /// seeded at each frame's most distinct tokens ([`SlotConfig::seeded_starts`]). 12 slots and
    /// the balanced clustering loss ([`Self::cluster_balanced`]: the cup, a few dozen tokens,
    /// counts as much as the robot), 500 steps, no merging in training (the embedded default
    /// keeps the run's step-490 checkpoint, the best on validation frames: `train-slots
    /// --select-frames`). The file's metadata fills in the backbone
    /// (`use_pretrained_backbone` in the CLI), including what supervised it.
    pub fn sim_default() -> Self {
        let pretrained = backbone::BackboneTrainConfig::sim_default();
        let (p, d) = (pretrained.backbone.patch_size, pretrained.backbone.embed_dim);
        let mut config = Self::sim_scratch();
        config.slots.grid = (pretrained.input.0 / p, pretrained.input.1 / p);
        config.slots.input_dim = d;
        config.slots.target_dim = d;
        config.slots.seeded_starts = true;
        config.backbone = pretrained.backbone;
        config.target = Target::BackboneFeatures;
        config.backbone_positions = true;
        config.cluster_on = ClusterValues::BackboneCues;
        config.slot_value_weight = 1.0;
        config.slots.num_slots = SIM_DEFAULT_SLOTS;
        config.cluster_balanced = true;
        config.epochs = SIM_DEFAULT_EPOCHS;
        // Merging in training (SOLV's, from the second epoch on) took the container from 0.74
        // at 100 steps to 0.01-0.34 after (docs/experiments.md); the head still merges to K.
        config.merge_distance = 0.0;
        config
    }

    /// Sets the clustering loss's weight and with it where the trained model's segmentation is
    /// read: a binder trained to cluster segments by its assignment, each pixel read by the same
    /// clustering; otherwise SOLV's decoder masks, upsampled.
    pub fn set_cluster_weight(&mut self, weight: f64) {
        self.cluster_weight = weight;
        let clustered = weight > 0.0;
        self.slots.segmentation = if clustered { Segmentation::Binder } else { Segmentation::Decoder };
        self.slots.pixels = if clustered { PixelReadout::Chromaticity } else { PixelReadout::Upsampled };
    }

    /// Whether training needs the videos' background (their median frame).
    pub fn needs_background(&self) -> bool {
        self.target == Target::ForegroundPatches || self.slots.background_layer
    }

    pub fn steps(&self) -> usize {
        self.epochs * self.steps_per_epoch
    }

    /// Input (H, W) in pixels.
    pub fn input_size(&self) -> (usize, usize) {
        let p = self.backbone.patch_size;
        (self.slots.grid.0 * p, self.slots.grid.1 * p)
    }

    fn validate(&self) -> Result<(), EncoderError> {
        let (b, s) = (&self.backbone, &self.slots);
        let target_dim = self.target.dim(b.patch_size, b.embed_dim);
        let problem = if !(self.cue_input_scale >= 0.0 && self.cue_input_scale.is_finite()) {
            Some(format!("cue input scale {} must be a finite number, at least 0", self.cue_input_scale))
        } else if self.cue_input_scale > 0.0 && self.target != Target::BackboneFeatures {
            Some(format!("the cue input reads a frozen backbone's cue head (target backbone_features), not {:?}", self.target))
        } else if self.cue_input_scale == 0.0 && s.input_dim != b.embed_dim {
            Some(format!("slot model expects {}-d features, backbone gives {}", s.input_dim, b.embed_dim))
        } else if s.target_dim != target_dim {
            Some(format!("decoder reconstructs {} values per token, the target has {target_dim}", s.target_dim))
        } else if self.batch_size == 0 || self.steps() == 0 || self.checkpoint_every == 0 {
            Some("batch size, epochs, steps per epoch and checkpoint interval must be positive".into())
        } else if !(self.token_keep > 0.0 && self.token_keep <= 1.0) {
            Some(format!("token keep fraction {} is not in (0, 1]", self.token_keep))
        } else if s.num_slots == 0 {
            Some("the spatial binder needs at least one slot".into())
        } else if !(self.grad_clip > 0.0) || !(0.0..1.0).contains(&self.warmup_fraction) {
            Some(format!("gradient clip {} must be positive and warm-up fraction {} in [0, 1)", self.grad_clip, self.warmup_fraction))
        } else if s.background_layer && self.target != Target::PixelPatches {
            Some(format!("the decoder's background layer paints the videos' median frame, so it needs the pixel_patches target, not {:?}", self.target))
        } else if self.cluster_balanced && (self.cluster_weight == 0.0 || self.cluster_on != ClusterValues::BackboneCues) {
            Some(format!("a balanced clustering loss needs clustering (weight {}) on the backbone's cues (the colour of what moves), not on {:?}", self.cluster_weight, self.cluster_on))
        } else if self.merge_distance.is_nan() || self.merge_distance < 0.0 {
            Some(format!("merge distance {} must be at least 0 (0: no merging in training)", self.merge_distance))
        } else if !(self.cluster_weight >= 0.0) {
            Some(format!("clustering weight {} must be at least 0", self.cluster_weight))
        } else if !(self.slot_value_weight >= 0.0) || (self.slot_value_weight > 0.0 && self.cluster_weight == 0.0) {
            Some(format!("slot-value weight {} must be at least 0, and above 0 only with the clustering loss, whose values it reads", self.slot_value_weight))
        } else if !(self.slot_value_scale > 0.0 && self.slot_value_scale.is_finite()) {
            Some(format!("slot-value scale {} must be a finite number above 0", self.slot_value_scale))
        } else if matches!(self.cluster_on, ClusterValues::BackboneFeatures | ClusterValues::BackboneCues) && self.target != Target::BackboneFeatures {
            Some(format!("clustering on the backbone's {:?} needs it frozen (target backbone_features), not {:?}", self.cluster_on, self.target))
        } else if !(self.motion_mask_weight >= 0.0) || (self.motion_mask_weight > 0.0 && !s.background_layer) {
            Some(format!("motion-mask weight {} must be at least 0, and above 0 only with the decoder's background layer", self.motion_mask_weight))
        } else if s.slot_dim % 8 != 0 {
            Some(format!("slot width {} is not divisible by the temporal binder's 8 heads", s.slot_dim))
        } else {
            None
        };
        problem.map_or(Ok(()), |p| Err(EncoderError::Config(p)))
    }
}

/// Where a run starts from: random initialisation, or weight files (a DINOv2 backbone for
/// SOLV pre-training; a SOLV checkpoint to fine-tune, model only, fresh optimizer).
#[derive(Default)]
pub struct ModelInit {
    pub backbone: Option<StateDict>,
    pub slots: Option<StateDict>,
    /// The backbone's cue head ([`backbone::CUE_HEAD_FILE`]), for clustering on its cues.
    pub cue_head: Option<StateDict>,
}

/// The trained parts: backbone and SOLV's slot model.
#[derive(Module, Debug)]
pub struct SlotModel {
    pub backbone: DinoV2,
    pub solv: Solv,
}

/// A model plus how its parameters are named in the weight files.
pub struct Built {
    pub model: SlotModel,
    device: Device,
    backbone_records: Vec<ParamRecord>,
    slot_records: Vec<ParamRecord>,
    /// Frozen, not saved: what the clustering groups by with [`ClusterValues::BackboneCues`].
    cue_head: Option<backbone::CueHead>,
    /// Frozen, saved in the slot file: what the binder reads besides the features (with the
    /// head's file, which the slot file carries).
    cue_input: Option<(CueInput, StateDict)>,
}

impl Built {
    /// Builds the model from `init` (random with `config.seed` where a part has no file).
    pub fn new(config: &TrainConfig, init: &ModelInit, device: &Device) -> Result<Self, EncoderError> {
        config.validate()?;
        let load_err = |part: &str, error| EncoderError::Load { path: PathBuf::from(part), error };
        let mut l = match &init.backbone {
            Some(d) => ParamLoader::from_dict(d, device),
            None => ParamLoader::random(config.seed, device),
        };
        let backbone = DinoV2::load(&mut l, &config.backbone);
        let backbone_records = l.records().to_vec();
        l.finish().map_err(|e| load_err("backbone weights", e))?;
        let head = |what: &str| match (&init.cue_head, &init.backbone) {
            (Some(head), Some(backbone)) => backbone::CueHead::from_dict(head, backbone, config.backbone.embed_dim, config.backbone.patch_size, device),
            _ => Err(EncoderError::Config(format!("{what} needs a pretrained backbone and its cue head (asolv train-backbone writes both)"))),
        };
        let cue_head = (config.cluster_on == ClusterValues::BackboneCues).then(|| head("clustering on the backbone's cues")).transpose()?;
        let cue_input = (config.cue_input_scale > 0.0).then(|| head("the cue input")).transpose()?;
        let cue_input = cue_input.map(|h| (CueInput::new(h, config.cue_input_scale as f32), init.cue_head.clone().expect("read by head()")));
        let expected_input = config.backbone.embed_dim + cue_input.as_ref().map_or(0, |(c, _)| c.channels());
        if config.slots.input_dim != expected_input {
            return Err(EncoderError::Config(format!("slot model expects {}-d inputs, the backbone gives {} features and the cue input {} values", config.slots.input_dim, config.backbone.embed_dim, expected_input - config.backbone.embed_dim)));
        }
        if config.cluster_balanced && cue_head.as_ref().is_some_and(|h| !h.gives_colours()) {
            return Err(EncoderError::Config("a balanced clustering loss needs colours: this cue head does not predict the cues moving and moving_chromaticity, or raised and raised_chromaticity".into()));
        }
        let slots = init.slots.as_ref().map(|d| d.clone().strip_prefix("module."));
        let mut l = match &slots {
            Some(d) => ParamLoader::from_dict(d, device),
            None => ParamLoader::random(config.seed.wrapping_add(1), device),
        };
        let solv = Solv::load(&mut l, &config.slots);
        let solv = if config.decoder_positions { solv } else { solv.without_decoder_positions() };
        let solv = if config.learned_slot_starts { solv } else { solv.with_centred_start() };
        let slot_records = l.records().to_vec();
        // SOLV checkpoints hold nothing else under `module.`; anything more is reported.
        l.finish().map_err(|e| load_err("slot weights", e))?;
        let backbone = if config.backbone_positions { backbone } else { backbone.without_position_embedding() };
        let backbone = match config.target {
            Target::BackboneFeatures => backbone.no_grad(),
            Target::PixelPatches | Target::PixelPatchesAndDepth | Target::ForegroundPatches => backbone,
        };
        Ok(Built { model: SlotModel { backbone, solv }, device: device.clone(), backbone_records, slot_records, cue_head, cue_input })
    }

    /// The backbone under DINOv2's names and the slot model under SOLV's.
    pub fn state_dicts(&self) -> (StateDict, StateDict) {
        (export_state_dict(&self.model.backbone, &self.backbone_records), export_state_dict(&self.model.solv, &self.slot_records))
    }

    /// Every parameter with its file name and layout: the backbone's (DINOv2 names), then the
    /// slot model's (SOLV names).
    pub fn records(&self) -> (&[ParamRecord], &[ParamRecord]) {
        (&self.backbone_records, &self.slot_records)
    }

    /// Both parts in one dict, `backbone.*` and `slots.*` (training checkpoints).
    fn combined(&self) -> StateDict {
        let (b, s) = self.state_dicts();
        let mut all = StateDict::default();
        for (prefix, d) in [("backbone.", b), ("slots.", s)] {
            for (k, v) in d.tensors {
                all.insert(format!("{prefix}{k}"), v);
            }
        }
        all
    }

    /// The loss of one batch: (B*F) frames of B windows, the kept token indices (B*F, N'),
    /// which frames are real (B, F), and which samples skip the merger.
    pub fn loss(&self, config: &TrainConfig, batch: &Batch) -> Tensor<1> {
        let device = &self.device;
        let (b, f) = (batch.present.len() / batch.frames_per_window, batch.frames_per_window);
        let (h, w) = config.input_size();
        let images = Tensor::<4>::from_data(TensorData::new(batch.pixels.clone(), [b * f, 3, h, w]), device);
        let n_keep = batch.keep.len() / (b * f);
        let keep = Tensor::<2, Int>::from_data(TensorData::new(batch.keep.clone(), [b * f, n_keep]), device);
        let present = Tensor::<2, Bool>::from_data(TensorData::new(batch.present.clone(), [b, f]), device);
        let middle = images.clone().reshape([b, f, 3, h, w]).narrow(1, f / 2, 1).reshape([b, 3, h, w]);
        // The frozen backbone's features of the middle frame: the target, and what the
        // clustering may group by (`validate` allows that only with this target).
        let features = matches!(config.target, Target::BackboneFeatures).then(|| {
            let t = self.model.backbone.tokens(middle.clone(), None);
            let n = t.dims()[1];
            t.narrow(1, 1, n - 1).detach()
        });
        let cluster_values = match config.cluster_on {
            _ if config.cluster_weight == 0.0 => None,
            ClusterValues::Chromaticity => Some(chromaticity_patches(middle.clone(), config.backbone.patch_size)),
            ClusterValues::BackboneFeatures => features.clone().map(standardised_tokens),
            ClusterValues::BackboneCues => features.clone().zip(self.cue_head.as_ref()).map(|(f, head)| head.clustering_values(f)),
        };
        let target = match config.target {
            Target::BackboneFeatures => features.expect("computed for this target"),
            Target::PixelPatches => patchify(middle, config.backbone.patch_size),
            Target::PixelPatchesAndDepth => {
                let depth = Tensor::<4>::from_data(TensorData::new(batch.depth.clone(), [b, 1, h, w]), device);
                let p = config.backbone.patch_size;
                Tensor::cat(vec![patchify(middle, p), patchify(depth, p)], 2)
            }
            Target::ForegroundPatches => {
                let background = Tensor::<4>::from_data(TensorData::new(batch.background.clone(), [1, 3, h, w]), device);
                patchify(middle - background, config.backbone.patch_size)
            }
        };
        let tokens = self.model.backbone.tokens(images, Some(keep.clone()));
        let features = tokens.narrow(1, 1, n_keep);
        let features = match &self.cue_input {
            Some((cues, _)) => cues.append(features.detach()), // (B*F, N', D + C)
            None => features,
        };
        let mode = if config.merge_distance > 0.0 { MergeMode::Threshold { distance: config.merge_distance, skip: batch.skip.clone() } } else { MergeMode::Off };
        let background = config.slots.background_layer.then(|| {
            let image = Tensor::<4>::from_data(TensorData::new(batch.background.clone(), [1, 3, h, w]), device);
            patchify(image, config.backbone.patch_size)
        });
        let kept_mid = keep.clone().reshape([b, f, n_keep]).narrow(1, f / 2, 1).reshape([b, n_keep]);
        let out = self.model.solv.forward(features, keep, present, &mode, background);
        let mut loss = reconstruction_loss(out.reconstruction, target);
        if let Some(values) = cluster_values {
            let d = values.dims()[2];
            let kept = values.gather(1, kept_mid.unsqueeze_dim::<3>(2).expand([b, n_keep, d]));
            if config.slot_value_weight > 0.0 {
                let s = config.slots.num_slots;
                let slots_mid = out.spatial_slots.clone().reshape([b, f, s, config.slots.slot_dim]).narrow(1, f / 2, 1).reshape([b, s, config.slots.slot_dim]);
                let c = config.slot_value_scale;
                loss = loss + slot_value_loss(slots_mid, out.spatial_assign_mid.clone(), kept.clone() * c) * (config.slot_value_weight / (c * c));
            }
            let weights = config.cluster_balanced.then(|| balancing_weights(kept.clone()));
            loss = loss + clustering_loss(out.spatial_assign_mid, kept, weights) * config.cluster_weight;
        }
        if config.motion_mask_weight > 0.0 {
            let moving = Tensor::<2>::from_data(TensorData::new(batch.moving.clone(), [b, config.slots.tokens()]), device);
            loss = loss + motion_mask_loss(out.masks, moving) * config.motion_mask_weight;
        }
        loss
    }
}

/// One training batch on the host.
#[derive(Debug, Clone)]
pub struct Batch {
    pub frames_per_window: usize,
    /// (B*F, 3, H, W) normalised pixels, zeros for padding frames.
    pub pixels: Vec<f32>,
    /// (B*F, N') sorted kept token indices per frame.
    pub keep: Vec<i64>,
    /// (B, F)
    pub present: Vec<bool>,
    /// (B): samples whose middle-frame slots are not merged.
    pub skip: Vec<bool>,
    /// (B, H, W) the middle frames' depth maps, each standardised, for a depth target; else
    /// empty.
    pub depth: Vec<f32>,
    /// (3, H, W) the videos' normalised background, for the foreground target or the
    /// decoder's background layer; else empty.
    pub background: Vec<f32>,
    /// (B, N) per token of each middle frame, the share of its pixels that differ from the
    /// background (for the motion-mask loss; else empty).
    pub moving: Vec<f32>,
}

impl Batch {
    /// Step `step`'s batch, drawn from (seed, step) alone.
    pub fn draw(source: &dyn VideoSource, config: &TrainConfig, step: usize) -> Result<Self, EncoderError> {
        let mut rng = step_rng(config.seed, step);
        let windows = sample_windows(source, config.batch_size, config.slots.context_frames, &mut rng);
        let skip_p = merge_skip_probability(step / config.steps_per_epoch, config.epochs);
        let n = config.slots.tokens();
        let n_keep = ((n as f64 * config.token_keep).floor() as usize).clamp(1, n);
        let mut keep = Vec::with_capacity(windows.len() * windows[0].len() * n_keep);
        for _ in 0..windows.len() * windows[0].len() {
            let mut idx: Vec<i64> = sample(&mut rng, n, n_keep).into_iter().map(|i| i as i64).collect();
            idx.sort_unstable();
            keep.extend(idx);
        }
        let skip = (0..windows.len()).map(|_| rng.random::<f64>() < skip_p).collect();
        Self::from_windows(source, config, &windows, keep, skip)
    }

    fn from_windows(source: &dyn VideoSource, config: &TrainConfig, windows: &[Window], keep: Vec<i64>, skip: Vec<bool>) -> Result<Self, EncoderError> {
        let size = config.input_size();
        let per_frame = 3 * size.0 * size.1;
        let mut pixels = Vec::with_capacity(windows.len() * windows[0].len() * per_frame);
        let mut present = Vec::new();
        for w in windows {
            for slot in w {
                match slot {
                    Some((v, t)) => pixels.extend(normalised(&source.frame(*v, *t)?, size, IMAGENET_MEAN, IMAGENET_STD)),
                    None => pixels.extend(std::iter::repeat_n(0.0, per_frame)),
                }
                present.push(slot.is_some());
            }
        }
        let mut depth = Vec::new();
        if config.target.needs_depth() {
            let context = config.slots.context_frames;
            for (v, t) in windows.iter().filter_map(|w| w[context]) {
                let map = source.depth(v, t).ok_or_else(|| EncoderError::Config(format!("the {:?} target needs depth maps; video {v} frame {t} has none (simulator videos have them, recorded ones do not)", config.target)))?;
                if map.len() != size.0 * size.1 {
                    return Err(EncoderError::Config(format!("video {v} frame {t}: depth map of {} values, expected {}x{}", map.len(), size.0, size.1)));
                }
                depth.extend(standardised(map));
            }
        }
        let background = match (config.needs_background(), source.background()) {
            (true, Some(image)) => normalised(image, size, IMAGENET_MEAN, IMAGENET_STD),
            (true, None) => {
                return Err(EncoderError::Config("the foreground target and the background layer need the videos' background (a fixed camera's median frame; simulator videos have one)".into()));
            }
            (false, _) => Vec::new(),
        };
        let moving = if config.motion_mask_weight > 0.0 {
            let (f, per_frame) = (windows[0].len(), 3 * size.0 * size.1);
            let middle = |i: usize| &pixels[(i * f + config.slots.context_frames) * per_frame..][..per_frame];
            (0..windows.len()).flat_map(|i| moving_share(middle(i), &background, size, config.backbone.patch_size)).collect()
        } else {
            Vec::new()
        };
        Ok(Batch { frames_per_window: windows[0].len(), pixels, keep, present, skip, depth, background, moving })
    }
}

fn yes() -> bool {
    true
}

fn unit_scale() -> f64 {
    1.0
}

/// ImageNet-normalised frames (B, 3, H, W) -> each pixel's chromaticity, its colour over its
/// brightness scaled so that grey is (1, 1, 1), in patches of `p`: (B, N, 3 p^2).
fn chromaticity_patches(frames: Tensor<4>, p: usize) -> Tensor<3> {
    let device = frames.device();
    let channel = |v: [f32; 3]| Tensor::<4>::from_data(TensorData::new(v.to_vec(), [1, 3, 1, 1]), &device);
    let rgb = frames * channel(IMAGENET_STD) + channel(IMAGENET_MEAN);
    let chroma = rgb.clone() * 3.0 / (rgb.sum_dim(1) + crate::masks::CHROMATICITY_FLOOR);
    patchify(chroma, p).detach()
}

/// Binary cross-entropy between each token's share of slots, from the decoder's alpha masks
/// (B, S, N) next to a background layer, and the share of its pixels that move (B, N).
fn motion_mask_loss(masks: Tensor<3>, moving: Tensor<2>) -> Tensor<1> {
    let [b, _, n] = masks.dims();
    let slot_share = masks.sum_dim(1).reshape([b, n]).clamp(1e-6, 1.0 - 1e-6);
    (moving.clone() * slot_share.clone().log() + (moving.neg() + 1.0) * (slot_share.neg() + 1.0).log()).mean().neg()
}

/// Soft k-means cost of tokens' values (B, N', D) under an assignment to slots (B, S, N')
/// that sums to 1 over slots: each slot's centroid is its assignment-weighted mean, each
/// token's estimate its assignment-weighted mix of centroids; the mean squared error. With
/// `weights` (B, N', 1), each token counts by its weight, in the centroids and in the mean.
pub fn clustering_loss(assign: Tensor<3>, values: Tensor<3>, weights: Option<Tensor<3>>) -> Tensor<1> {
    let d = values.dims()[2];
    let weighted = match &weights {
        Some(w) => assign.clone() * w.clone().swap_dims(1, 2),
        None => assign.clone(),
    };
    let centroids = weighted.clone().matmul(values.clone()) / (weighted.sum_dim(2) + 1e-6); // (B, S, D)
    let estimate = assign.swap_dims(1, 2).matmul(centroids); // (B, N', D)
    let errors = (values - estimate).powi_scalar(2);
    match weights {
        Some(w) => (errors * w.clone()).sum() / (w.sum() * d as f32),
        None => errors.mean(),
    }
}

/// Per token of each frame (values (B, N', V)), the inverse of how many of the frame's tokens
/// share its values ([`backbone::value_affinity`] summed): (B, N', 1). Under these weights
/// each thing in a frame counts alike in the clustering loss, a container of 5 tokens as much
/// as a floor of 500, where the plain mean lets a slot take both at the cost of 5 tokens.
pub fn balancing_weights(values: Tensor<3>) -> Tensor<3> {
    backbone::value_affinity(values).sum_dim(2).recip()
}

/// The slot-value loss: slots (B, S, D) whose first V channels should hold the values (B, N',
/// V) of the tokens assigned to them (B, S, N', summing to 1 over slots): each token's squared
/// error from its slots' channels, weighted by its assignment, per channel. A slot's channels
/// are best at its tokens' mean, and a token is cheapest in the slot whose channels hold its
/// values, so slots carry what they cover and tokens go to the slot that carries theirs. (The
/// sum is expanded so that no slot's mean, undefined for an empty slot, is divided out.)
pub fn slot_value_loss(slots: Tensor<3>, assign: Tensor<3>, values: Tensor<3>) -> Tensor<1> {
    let [b, _, n] = assign.dims();
    let v = values.dims()[2];
    let carried = slots.narrow(2, 0, v); // (B, S, V)
    let mass = assign.clone().sum_dim(2); // (B, S, 1)
    let sums = assign.clone().matmul(values.clone()); // (B, S, V)
    let squares = assign.matmul(values.powi_scalar(2).sum_dim(2)); // (B, S, 1)
    // sum_t a_st |c_s - v_t|^2 = m_s |c_s|^2 - 2 c_s . (A V)_s + sum_t a_st |v_t|^2
    let per_slot = carried.clone().powi_scalar(2).sum_dim(2) * mass - (carried * sums).sum_dim(2) * 2.0 + squares;
    per_slot.sum() / (b * n * v) as f64
}

/// A pixel moves when one of its colour channels is this far from the background's, in 0..1
/// (10/255: above the renderer's noise-free shading, below any object's contrast).
const MOVING_THRESHOLD: f32 = 10.0 / 255.0;

/// Whether a pixel differs from the background: `differences` are its three channels' in 0..1.
/// The motion-mask loss and the backbone's foreground cues share this rule.
pub(crate) fn differs_from_background(differences: [f32; 3]) -> bool {
    differences.iter().any(|d| d.abs() > MOVING_THRESHOLD)
}

/// Per token (patches of `p` pixels, row-major), the share of its pixels in `frame` that
/// differ from `background`: both (3, H, W) ImageNet-normalised.
fn moving_share(frame: &[f32], background: &[f32], (h, w): (usize, usize), p: usize) -> Vec<f32> {
    let plane = h * w;
    let (rows, cols) = (h / p, w / p);
    let mut share = vec![0.0f32; rows * cols];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let moved = differs_from_background([0, 1, 2].map(|c| (frame[c * plane + i] - background[c * plane + i]) * IMAGENET_STD[c]));
            if moved {
                share[(y / p) * cols + x / p] += 1.0 / (p * p) as f32;
            }
        }
    }
    share
}

/// Zero mean and unit variance over the map (a constant map becomes zeros): the target then
/// carries the scene's shape, not its distance from the camera.
pub fn standardised(map: &[f32]) -> impl Iterator<Item = f32> + '_ {
    let n = map.len() as f64;
    let mean = map.iter().map(|&d| d as f64).sum::<f64>() / n;
    let var = map.iter().map(|&d| (d as f64 - mean).powi(2)).sum::<f64>() / n;
    let scale = if var > 1e-12 { 1.0 / var.sqrt() } else { 0.0 };
    map.iter().map(move |&d| ((d as f64 - mean) * scale) as f32)
}

fn step_rng(seed: u64, step: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(step as u64 + 1);
    rng
}

/// `DIR/checkpoint/progress.json`: where a run stands.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainProgress {
    pub config: TrainConfig,
    pub data: String,
    pub steps_done: usize,
    /// Loss of every finished step.
    pub losses: Vec<f32>,
    /// Gradient norm before clipping, every finished step.
    pub grad_norms: Vec<f32>,
    /// Training wall time so far (all sessions).
    pub seconds: f64,
}

/// The steps done by the run in `dir` at its last checkpoint; None before its first.
pub fn checkpointed_steps(dir: &Path) -> Result<Option<usize>, EncoderError> {
    Ok(read_progress::<TrainProgress>(&dir.join("checkpoint"))?.map(|p| p.steps_done).filter(|&s| s > 0))
}

/// What training reports after each step.
pub struct StepReport {
    pub step: usize,
    pub steps: usize,
    pub loss: f32,
    pub lr: f64,
    pub frames_per_second: f64,
    /// Whether this step wrote a checkpoint (and `DIR/slots.safetensors` is its model).
    pub checkpointed: bool,
}

/// Trains a slot model on `source` into `dir` (see the module docs). With `resume`, a run
/// already in `dir` with the same settings and data continues from its last checkpoint;
/// without it, such a run is an error rather than overwritten.
pub fn train_slots(
    source: &dyn VideoSource,
    config: &TrainConfig,
    init: &ModelInit,
    dir: &Path,
    resume: bool,
    device: &Device,
    mut on_step: impl FnMut(&StepReport),
) -> Result<TrainProgress, EncoderError> {
    config.validate()?;
    if source.total_frames() == 0 {
        return Err(EncoderError::Config("no training frames".into()));
    }
    let ad = device.clone().autodiff();
    let ckpt = dir.join("checkpoint");
    std::fs::create_dir_all(&ckpt).map_err(|e| checkpoint_err(&ckpt, e))?;
    let mut progress = TrainProgress { config: config.clone(), data: source.fingerprint(), steps_done: 0, losses: vec![], grad_norms: vec![], seconds: 0.0 };
    let mut built = Built::new(config, init, &ad)?;
    let mut optim: ModuleOptimizer = adam();
    if let Some(found) = read_progress::<TrainProgress>(&ckpt)? {
        if !resume {
            return Err(checkpoint_err(&ckpt, format!("already holds a run ({} of {} steps); pass --resume to continue it, or use another folder", found.steps_done, found.config.steps())));
        }
        if found.config != *config || found.data != progress.data {
            return Err(checkpoint_err(&ckpt, format!("holds a run with other settings or data ({}); use another folder", found.data)));
        }
        if found.steps_done > 0 {
            let (all, opt) = load_checkpoint(&ckpt, found.steps_done)?;
            let resumed = ModelInit { backbone: Some(all.sub("backbone.")), slots: Some(all.sub("slots.")), cue_head: init.cue_head.clone() };
            built = Built::new(config, &resumed, &ad)?;
            optim = optim.load(&opt).map_err(|e| checkpoint_err(&opt, format!("{e:?}")))?;
        }
        progress = found;
    }

    let total = config.steps();
    let warmup = ((total as f64 * config.warmup_fraction).round() as usize).max(1);
    let started = Instant::now();
    let seconds_before = progress.seconds;
    for step in progress.steps_done..total {
        let t0 = Instant::now();
        let batch = Batch::draw(source, config, step)?;
        ad.seed(step_rng(config.seed, step).random());
        let loss = built.loss(config, &batch);
        let value: f32 = loss.clone().into_scalar();
        if !value.is_finite() {
            return Err(EncoderError::Diverged { step, loss: value });
        }
        let mut grads = GradientsParams::from_grads(loss.backward(), &built.model);
        let norm = clip_global_norm(&built.model, &mut grads, config.grad_clip);
        let lr = learning_rate(config.lr, step, total, warmup);
        built.model = optim.step(lr, built.model, grads);
        progress.steps_done = step + 1;
        progress.losses.push(value);
        progress.grad_norms.push(norm);
        progress.seconds = seconds_before + started.elapsed().as_secs_f64();
        let checkpointed = progress.steps_done % config.checkpoint_every == 0 || progress.steps_done == total;
        if checkpointed {
            save_checkpoint(&ckpt, progress.steps_done, &built.combined(), &optim, &progress)?;
            // The model so far, loadable as an encoder while training goes on.
            save_model(dir, &built, &progress)?;
        }
        let frames = (config.batch_size * config.slots.window()) as f64;
        on_step(&StepReport { step: step + 1, steps: total, loss: value, lr, frames_per_second: frames / t0.elapsed().as_secs_f64(), checkpointed });
    }
    Ok(progress)
}

/// Writes `backbone.safetensors` and `slots.safetensors` with their configurations: the
/// backbone's training size and what supervised it, and the slot model's backbone (its
/// [`tensor_digest`]), so that a slot file is not run on another backbone.
pub fn save_model(dir: &Path, built: &Built, progress: &TrainProgress) -> Result<(), EncoderError> {
    let config = &progress.config;
    let (backbone, slots) = built.state_dicts();
    let supervision = config.backbone_supervision.clone().unwrap_or_else(|| backbone::Supervision {
        method: format!("trained with the slot model, reconstructing {}", json(&config.target)),
        cues: vec![],
        labels: false,
        data: progress.data.clone(),
        steps: progress.steps_done,
    });
    let meta_b = HashMap::from([
        ("format".to_string(), "\"asolv-dinov2\"".to_string()),
        ("backbone_config".to_string(), json(&config.backbone)),
        ("input".to_string(), json(&config.input_size())),
        (backbone::Supervision::KEY.to_string(), json(&supervision)),
    ]);
    let meta_s = HashMap::from([
        ("format".to_string(), "\"asolv-solv\"".to_string()),
        ("slot_config".to_string(), json(&config.slots)),
        ("grid".to_string(), json(&config.slots.grid)),
        ("target".to_string(), json(&config.target)),
        (BACKBONE_DIGEST_KEY.to_string(), json(&tensor_digest(&backbone))),
    ]);
    let (mut slots, mut meta_s) = (slots, meta_s);
    if let Some((_, head)) = &built.cue_input {
        CueInput::embed(head, config.cue_input_scale as f32, &mut slots, &mut meta_s);
    }
    safetensors_io::write(&dir.join("backbone.safetensors"), &backbone, meta_b)?;
    safetensors_io::write(&dir.join("slots.safetensors"), &slots, meta_s)?;
    Ok(())
}

/// The slot file's metadata key for the [`tensor_digest`] of the backbone it was trained on.
pub const BACKBONE_DIGEST_KEY: &str = "backbone_digest";

/// A configuration as the JSON string safetensors metadata holds.
fn json<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tensor3(values: Vec<f32>, shape: [usize; 3]) -> Tensor<3> {
        Tensor::<3>::from_data(TensorData::new(values, shape), &Device::flex())
    }

    #[test]
    fn the_clustering_loss_is_the_soft_k_means_cost() {
        // Four tokens with values 0, 0, 2, 4 (one feature) and two slots.
        let values = tensor3(vec![0.0, 0.0, 2.0, 4.0], [1, 4, 1]);
        let cost = |assign: Vec<f32>| clustering_loss(tensor3(assign, [1, 2, 4]), values.clone(), None).into_scalar::<f32>();
        // Tokens {0, 1} and {2, 4}: centroids 0 and 3, squared errors 0, 0, 1, 1.
        assert!((cost(vec![1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0]) - 0.5).abs() < 1e-5);
        // One cluster of all: centroid 1.5, errors 2.25, 2.25, 0.25, 6.25.
        assert!((cost(vec![1.0; 4].into_iter().chain([0.0; 4]).collect()) - 2.75).abs() < 1e-5);
        // Half to each slot everywhere: both centroids 1.5, the same cost as one cluster.
        assert!((cost(vec![0.5; 8]) - 2.75).abs() < 1e-5);
        // Tokens {0, 1, 2} and {4}: centroids 2/3 and 4, errors 4/9, 4/9, 16/9, 0.
        assert!((cost(vec![1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]) - 2.0 / 3.0).abs() < 1e-5);
    }

    #[test]
    fn the_balanced_clustering_loss_counts_every_thing_in_a_frame_alike() {
        // Three tokens of value 0 and one of 2 (far apart on the affinity's scale): weights
        // 1/3, 1/3, 1/3 and 1.
        let values = tensor3(vec![0.0, 0.0, 0.0, 2.0], [1, 4, 1]);
        let weights = balancing_weights(values.clone());
        let w: Vec<f32> = weights.clone().try_into_vec_as::<f32>().unwrap();
        assert!(w.iter().zip([1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0, 1.0]).all(|(g, e)| (g - e).abs() < 1e-5), "{w:?}");
        // One slot takes all: the centroid is the weighted mean 1; errors 1 for each token,
        // weighted 1/3 x 3 + 1, over a total weight of 2: 1 (the plain mean: centroid 1/2,
        // (3/4 + 9/4) / 4 = 3/4).
        let one = tensor3(vec![1.0; 4].into_iter().chain([0.0; 4]).collect(), [1, 2, 4]);
        let balanced: f32 = clustering_loss(one.clone(), values.clone(), Some(weights.clone())).into_scalar();
        assert!((balanced - 1.0).abs() < 1e-5, "{balanced}");
        let plain: f32 = clustering_loss(one, values.clone(), None).into_scalar();
        assert!((plain - 0.75).abs() < 1e-5, "{plain}");
        // The lone token in a slot of its own: no error either way.
        let apart = tensor3(vec![1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0], [1, 2, 4]);
        assert!(clustering_loss(apart, values, Some(weights)).into_scalar::<f32>() < 1e-6);
    }

    #[test]
    fn tokens_are_standardised_over_their_channels() {
        // Token (1, 2, 3, 6): mean 3, variance (4 + 1 + 0 + 9) / 4 = 3.5.
        let out: Vec<f32> = standardised_tokens(tensor3(vec![1.0, 2.0, 3.0, 6.0, 5.0, 5.0, 5.0, 5.0], [1, 2, 4])).try_into_vec_as::<f32>().unwrap();
        let s = 3.5f32.sqrt();
        for (got, want) in out[..4].iter().zip([-2.0 / s, -1.0 / s, 0.0, 3.0 / s]) {
            assert!((got - want).abs() < 1e-5, "{out:?}");
        }
        assert!(out[4..].iter().all(|v| v.abs() < 1e-6), "a constant token becomes zeros: {out:?}");
    }

    #[test]
    fn the_slot_value_loss_is_each_tokens_error_from_its_slots_channels_weighted_by_assignment() {
        let d = Device::flex();
        // Tokens' values 0, 2 (slot 0) and 4 (slot 1); V = 1, D = 2.
        let values = tensor3(vec![0.0, 2.0, 4.0], [1, 3, 1]);
        let assign = tensor3(vec![1.0, 1.0, 0.0, 0.0, 0.0, 1.0], [1, 2, 3]);
        let slots = Tensor::<3>::from_data(TensorData::new(vec![1.5f32, 9.0, 3.0, -9.0], [1, 2, 2]), &d);
        // Slot 0 carries 1.5 for tokens 0 and 2: 1.5^2 + 0.5^2; slot 1 carries 3 for token 4:
        // 1; over 3 tokens and 1 channel. The second channel is free.
        let loss: f32 = slot_value_loss(slots.clone(), assign.clone(), values.clone()).into_scalar();
        assert!((loss - (2.25 + 0.25 + 1.0) / 3.0).abs() < 1e-5, "{loss}");
        // Token 2 half in each slot: half its error from each.
        let half = tensor3(vec![1.0, 1.0, 0.5, 0.0, 0.0, 0.5], [1, 2, 3]);
        let loss: f32 = slot_value_loss(slots, half, values).into_scalar();
        assert!((loss - (2.25 + 0.25 + 0.5 * 6.25 + 0.5 * 1.0) / 3.0).abs() < 1e-5, "{loss}");
    }

    #[test]
    fn a_slot_value_scale_must_be_finite_and_positive() {
        let base = TrainConfig::sim_default();
        base.validate().unwrap();
        for scale in [0.0, -2.0, f64::NAN, f64::INFINITY] {
            let err = TrainConfig { slot_value_scale: scale, ..base.clone() }.validate().unwrap_err().to_string();
            assert!(err.contains("slot-value scale") && err.contains("above 0"), "{err}");
        }
        TrainConfig { slot_value_scale: 10.0, ..base }.validate().unwrap();
    }

    #[test]
    fn a_balanced_clustering_loss_needs_clustering_on_colours() {
        let base = TrainConfig::sim_default();
        for on in [ClusterValues::BackboneFeatures, ClusterValues::Chromaticity] {
            let err = TrainConfig { cluster_balanced: true, cluster_on: on, ..base.clone() }.validate().unwrap_err().to_string();
            assert!(err.contains(&format!("needs clustering (weight 1) on the backbone's cues (the colour of what moves), not on {on:?}")), "{err}");
        }
        TrainConfig { cluster_balanced: true, cluster_on: ClusterValues::BackboneCues, ..base }.validate().unwrap();
    }

    #[test]
    fn a_negative_merge_distance_is_refused() {
        let config = TrainConfig { merge_distance: -0.1, ..TrainConfig::sim_default() };
        let err = config.validate().unwrap_err().to_string();
        assert!(err.contains("merge distance -0.1 must be at least 0"), "{err}");
        TrainConfig { merge_distance: 0.0, ..TrainConfig::sim_default() }.validate().unwrap();
    }

    #[test]
    fn clustering_backbone_features_needs_a_frozen_backbone() {
        let mut config = TrainConfig::sim_scratch();
        config.cluster_on = ClusterValues::BackboneFeatures;
        let err = config.validate().unwrap_err().to_string();
        assert!(err.contains("needs it frozen (target backbone_features)"), "{err}");
        config.target = Target::BackboneFeatures;
        config.slots.target_dim = config.backbone.embed_dim;
        config.validate().unwrap();
    }

    #[test]
    fn chromaticity_is_colour_without_brightness() {
        // A 1x2 image (patch 1): a dark and a bright pixel of the same orange, in 0..1.
        let (dark, bright) = ([0.2f32, 0.1, 0.0], [0.8f32, 0.4, 0.0]);
        let normalised: Vec<f32> = (0..3).flat_map(|c| [dark[c], bright[c]].map(|v| (v - IMAGENET_MEAN[c]) / IMAGENET_STD[c])).collect();
        let frames = Tensor::<4>::from_data(TensorData::new(normalised, [1, 3, 1, 2]), &Device::flex());
        let chroma: Vec<f32> = chromaticity_patches(frames, 1).try_into_vec_as::<f32>().unwrap();
        // (B, N, 3): the two tokens' three channels sum to 3 (but for the small floor) and agree.
        let (a, b) = (&chroma[0..3], &chroma[3..6]);
        assert!((a.iter().sum::<f32>() - 3.0 * 0.3 / 0.31).abs() < 1e-3 && (b.iter().sum::<f32>() - 3.0 * 1.2 / 1.21).abs() < 1e-3);
        assert!(a.iter().zip(b).all(|(x, y)| (x - y).abs() < 0.1), "{a:?} vs {b:?}");
        assert!((b[0] - 2.0 * b[1]).abs() < 1e-3 && b[2].abs() < 1e-4);
    }
}
