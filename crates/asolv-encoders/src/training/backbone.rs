//! Pretraining a backbone to play DINOv2's part on simulator videos (issue 22): a small ViT
//! learns to predict, from one frame, dense cues that the renderer and the simulator give
//! without a person's labels, each pixel's
//! - chromaticity (its colour without brightness: what sets the cup and the container apart),
//! - optical flow to a later frame and how far its surface point travels over the rest of the
//!   video (from the simulator's states: what sets the moving robot apart from the table of the
//!   same grey),
//! - depth (from the depth buffer, standardised per frame).
//!
//! A linear head maps each token's features (pre-norm, what SOLV reads) to its patch of cues;
//! the loss is their mean squared error, each cue channel standardised over the training set.
//! Features that predict these cues differ between objects and agree within one, which is what
//! SOLV's slots then group by reconstructing them. The head is dropped afterwards: the backbone
//! is saved under DINOv2's names with what supervised it in its metadata
//! ([`Supervision`]).
//!
//! Deterministic for a seed and resumable after a kill, as [`super::train_slots`] is.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use asolv_formats::{StateDict, safetensors_io, tensor_digest};
use burn::module::Module;
use burn::nn::Linear;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::adam::adam;
use super::checkpoint::{Resume, checkpoint_err, resume_point, save_checkpoint};
use super::schedule::{clip_global_norm, learning_rate};
use crate::EncoderError;
use crate::kernels::linear;
use crate::dinov2::{DinoV2, DinoV2Config, patchify};
use crate::preprocess::{IMAGENET_MEAN, IMAGENET_STD, normalised};
use crate::weights::{ParamLoader, ParamRecord, export_state_dict};

/// A dense cue the backbone learns to predict, per pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Cue {
    /// Colour over brightness (3 channels), from the frame itself.
    Chromaticity,
    /// Optical flow to a later frame (2 channels: right, down), from the simulator's states.
    Flow,
    /// The log of how far the pixel's surface point travels over the rest of its video
    /// (1 channel), from the simulator's states.
    Travel,
    /// Depth along the viewing axis, standardised per frame (1 channel), from the depth buffer.
    Depth,
    /// Whether the pixel differs from the fixed camera's background, the per-pixel median of
    /// the videos' frames (1 channel, 0 or 1): what varies between or within episodes (robot,
    /// cup, container, spheres) against the static table and floor, from the frames alone.
    Foreground,
    /// Chromaticity where the pixel differs from the background, 0 elsewhere (3 channels): the
    /// colour of what is not background, so that the floor and the table, static in every
    /// episode, are one thing to predict whatever their colours.
    ForegroundChromaticity,
    /// Whether the pixel's surface point moves anywhere in the training videos (1 channel, 0 or
    /// 1), from the simulator's states: the robot's moving links, the cup and the container
    /// (placed anew each episode) against the table and floor, which never move. Unlike
    /// [`Cue::Foreground`] it needs no background image, which on these videos holds the robot
    /// in its most frequent pose.
    Moving,
    /// Chromaticity where the pixel's surface point moves ([`Cue::Moving`]), 0 elsewhere (3
    /// channels): the colour of what moves, the static stage one thing whatever its colours.
    MovingChromaticity,
    /// Whether the pixel's surface point stands above the table top (1 channel, 0 or 1), from
    /// the points' heights alone (`Surface::raised`: geometry, as the depth buffer gives it):
    /// the robot with its fixed base, the cup and the container against the table and the
    /// floor. Unlike [`Cue::Moving`] it keeps the robot's base, which never moves, with the arm.
    Raised,
    /// Chromaticity where the pixel is [`Cue::Raised`], 0 elsewhere (3 channels): the colour of
    /// what stands above the table.
    RaisedChromaticity,
    /// Which object the pixel shows, one-hot (4 channels: robot, cup, container, spheres; 0 on
    /// the stage), from the simulator's ray-cast object ids: **labels**, the last
    /// resort, recorded as such in the backbone's `supervision`.
    Objects,
}

/// [`Cue::Objects`]'s channels: the scene's objects but the stage.
pub const OBJECT_CHANNELS: usize = 4;

impl Cue {
    pub fn channels(self) -> usize {
        match self {
            Cue::Chromaticity | Cue::ForegroundChromaticity | Cue::MovingChromaticity | Cue::RaisedChromaticity => 3,
            Cue::Objects => OBJECT_CHANNELS,
            Cue::Flow => 2,
            Cue::Travel | Cue::Depth | Cue::Foreground | Cue::Moving | Cue::Raised => 1,
        }
    }

    /// Channels of the simulator's map it is made from ([`CueFrames::maps`]): 0 for the cues
    /// the frames give; the moving mask for both moving cues, the raised mask for both raised
    /// ones.
    pub fn map_channels(self) -> usize {
        match self {
            Cue::Chromaticity | Cue::Foreground | Cue::ForegroundChromaticity => 0,
            Cue::Flow | Cue::Travel | Cue::Depth | Cue::Objects => self.channels(),
            Cue::Moving | Cue::MovingChromaticity | Cue::Raised | Cue::RaisedChromaticity => 1,
        }
    }

    /// Whether labels went into it: the object ids of [`Cue::Objects`]. The others use none
    /// (flow and travel follow each point on whatever body it is, `moving` only whether it
    /// moves, `raised` only its height).
    pub fn uses_labels(self) -> bool {
        self == Cue::Objects
    }

    /// Whether the frames alone give it (no simulator map).
    pub fn from_frames(self) -> bool {
        self.map_channels() == 0
    }
}

/// What supervised a backbone, as its weight file's metadata records it (`supervision`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Supervision {
    /// How it was trained: "dense cue regression on simulator videos", with "and feature
    /// affinity by the colour of what moves" where [`affinity_loss`] went in.
    pub method: String,
    pub cues: Vec<Cue>,
    /// Whether any labels (object ids, masks) went in.
    pub labels: bool,
    /// The training data's fingerprint.
    pub data: String,
    pub steps: usize,
}

impl Supervision {
    /// The metadata key that holds it.
    pub const KEY: &'static str = "supervision";

    /// The supervision recorded in a weight file's metadata ([`StateDict::info`]), or None
    /// where it has none.
    pub fn of(dict: &StateDict) -> Result<Option<Self>, String> {
        let found = dict.info.get(Self::KEY);
        found.map(|v| serde_json::from_value(v.clone()).map_err(|e| format!("metadata {:?} is not a supervision record ({e}): {v}", Self::KEY))).transpose()
    }

    /// One line for people: "label-free: chromaticity, flow, travel (1500 steps)".
    pub fn summary(&self) -> String {
        let cues: Vec<String> = self.cues.iter().map(|c| serde_json::to_value(c).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default()).collect();
        format!("{}: {} ({} steps)", if self.labels { "with labels" } else { "label-free" }, cues.join(", "), self.steps)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BackboneTrainConfig {
    pub backbone: DinoV2Config,
    /// Input (H, W) in pixels, multiples of the patch size.
    pub input: (usize, usize),
    /// Whether tokens get the ViT's learned position embedding (DINOv2: yes). Off, it is zero
    /// and untrained, and a token knows its neighbours only by their content.
    pub positions: bool,
    pub cues: Vec<Cue>,
    pub batch_size: usize,
    pub steps: usize,
    pub lr: f64,
    pub warmup_fraction: f64,
    pub grad_clip: f32,
    pub seed: u64,
    pub checkpoint_every: usize,
    /// Weight of the feature-affinity loss ([`affinity_loss`]; 0: none). It needs values to
    /// group tokens by ([`grouping_values`]): [`Cue::Objects`], or the [`Cue::Moving`] and
    /// [`Cue::MovingChromaticity`] cues, whose per-token colour of what moves
    /// ([`moving_colour`]) then sets which tokens' features should agree.
    #[serde(default)]
    pub affinity_weight: f64,
    /// Train the cue head alone, on a frozen backbone with this [`tensor_digest`]
    /// ([`train_cue_head`]): a linear probe of an existing backbone for the cues, which leaves
    /// its weights, and so every slot model trained on them, as they are. None: the backbone
    /// trains with its head.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frozen_backbone: Option<String>,
}

impl BackboneTrainConfig {
    /// asolv's stand-in for DINOv2: a 2-block, 128-wide ViT/8 at 192 x 256 (a 24 x 32 token
    /// grid, on which the container covers about 5 tokens and the cup 2), with positions,
    /// trained to predict what stands above the table and its colour, its features' affinities
    /// following that colour (the embedded default's backbone; docs/experiments.md has the
    /// others tried).
    pub fn sim_default() -> Self {
        BackboneTrainConfig {
            backbone: DinoV2Config { embed_dim: 128, depth: 2, num_heads: 2, patch_size: 8, pos_grid: 16, ..DinoV2Config::vit_s14() },
            input: (192, 256),
            positions: true,
            cues: vec![Cue::Raised, Cue::RaisedChromaticity],
            batch_size: 8,
            steps: 1200,
            lr: 1e-3,
            warmup_fraction: 0.05,
            grad_clip: 1.0,
            seed: 0,
            checkpoint_every: 100,
            affinity_weight: 1.0,
            frozen_backbone: None,
        }
    }

    /// Cue channels per pixel, in the order of `cues`.
    pub fn channels(&self) -> usize {
        self.cues.iter().map(|c| c.channels()).sum()
    }

    fn validate(&self) -> Result<(), EncoderError> {
        let p = self.backbone.patch_size;
        let (h, w) = self.input;
        let problem = if p == 0 || h == 0 || w == 0 || h % p != 0 || w % p != 0 {
            Some(format!("input {h}x{w} is not a positive multiple of the patch size {p}"))
        } else if self.cues.is_empty() {
            Some("no cues to learn".into())
        } else if self.batch_size == 0 || self.steps == 0 || self.checkpoint_every == 0 {
            Some("batch size, steps and checkpoint interval must be positive".into())
        } else if !self.affinity_weight.is_finite() || self.affinity_weight < 0.0 {
            Some(format!("affinity weight {} must be finite and at least 0", self.affinity_weight))
        } else if self.affinity_weight > 0.0 && self.frozen_backbone.is_some() {
            Some("the feature-affinity loss trains the backbone's features; a frozen backbone has none to train".into())
        } else if self.affinity_weight > 0.0 && Grouping::of(&self.cues).is_none() {
            Some("the feature-affinity loss needs the cues moving and moving_chromaticity, or raised and raised_chromaticity (the colour of what stands out sets which tokens agree), or objects".into())
        } else if !(self.grad_clip > 0.0) || !(0.0..1.0).contains(&self.warmup_fraction) || !(self.lr > 0.0) {
            Some(format!("learning rate {} and gradient clip {} must be positive and warm-up fraction {} in [0, 1)", self.lr, self.grad_clip, self.warmup_fraction))
        } else {
            None
        };
        problem.map_or(Ok(()), |p| Err(EncoderError::Config(p)))
    }
}

/// Training frames with their cues, all at the configuration's input size.
pub struct CueFrames {
    pub images: Vec<RgbImage>,
    /// Per frame, the simulator's maps the cues are made from ([`Cue::map_channels`]), in the
    /// configuration's order, each (H, W) row-major, channels one after another.
    pub maps: Vec<Vec<f32>>,
    /// The fixed camera's background (e.g. [`super::videos::median_frame`]), for the
    /// foreground cues.
    pub background: Option<RgbImage>,
    /// What the frames are, for the fingerprint.
    pub label: String,
}

impl CueFrames {
    pub fn fingerprint(&self) -> String {
        format!("cues:{}:{} frames", self.label, self.images.len())
    }

    /// Frame `i`'s cues in the configuration's order: (C, H, W).
    pub fn cues(&self, config: &BackboneTrainConfig, i: usize) -> Result<Vec<f32>, EncoderError> {
        let (h, w) = config.input;
        let image = &self.images[i];
        if (image.height() as usize, image.width() as usize) != (h, w) {
            return Err(EncoderError::Config(format!("frame {i} is {}x{}, the backbone trains at {h}x{w}", image.height(), image.width())));
        }
        let sim_channels: usize = config.cues.iter().map(|c| c.map_channels()).sum();
        let maps = &self.maps[i];
        if maps.len() != sim_channels * h * w {
            return Err(EncoderError::Config(format!("frame {i} has {} cue values, {sim_channels} maps of {h}x{w} expected", maps.len())));
        }
        let foreground = || -> Result<Vec<f32>, EncoderError> {
            let background = self.background.as_ref().filter(|b| b.dimensions() == image.dimensions());
            let background = background.ok_or_else(|| EncoderError::Config(format!("the foreground cues need the videos' background at {h}x{w}")))?;
            let differs = |p: &image::Rgb<u8>, q: &image::Rgb<u8>| super::differs_from_background([0, 1, 2].map(|c| (p.0[c] as f32 - q.0[c] as f32) / 255.0));
            Ok(image.pixels().zip(background.pixels()).map(|(p, q)| f32::from(u8::from(differs(p, q)))).collect())
        };
        let chroma = || -> Vec<[f32; 3]> { image.pixels().map(|p| crate::masks::chromaticity(p.0)).collect() };
        let mut out = Vec::with_capacity(config.channels() * h * w);
        let mut at = 0;
        for &cue in &config.cues {
            match cue {
                Cue::Chromaticity => {
                    let chroma = chroma();
                    (0..3).for_each(|c| out.extend(chroma.iter().map(|v| v[c])));
                }
                Cue::Foreground => out.extend(foreground()?),
                Cue::ForegroundChromaticity => {
                    let (chroma, fg) = (chroma(), foreground()?);
                    (0..3).for_each(|c| out.extend(chroma.iter().zip(&fg).map(|(v, f)| v[c] * f)));
                }
                Cue::Flow | Cue::Travel | Cue::Depth | Cue::Moving | Cue::Raised | Cue::Objects => {
                    let n = cue.channels() * h * w;
                    out.extend_from_slice(&maps[at..at + n]);
                    at += n;
                }
                Cue::MovingChromaticity | Cue::RaisedChromaticity => {
                    let (chroma, mask) = (chroma(), &maps[at..at + h * w]);
                    (0..3).for_each(|c| out.extend(chroma.iter().zip(mask).map(|(v, m)| v[c] * m)));
                    at += h * w;
                }
            }
        }
        Ok(out)
    }
}

/// The backbone and its cue head (dropped after training).
#[derive(Module, Debug)]
pub struct CueModel {
    pub backbone: DinoV2,
    head: Linear,
}

impl CueModel {
    /// Normalised images (B, 3, H, W) -> the patch tokens' features (B, N, D), pre-norm as SOLV
    /// reads them, and their predicted cues (B, N, C p^2).
    fn forward(&self, images: Tensor<4>) -> (Tensor<3>, Tensor<3>) {
        let tokens = self.backbone.tokens(images, None);
        let n = tokens.dims()[1];
        let patches = tokens.narrow(1, 1, n - 1);
        (patches.clone(), linear(&self.head, patches))
    }
}

/// `DIR/checkpoint/progress.json` of a backbone run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BackboneProgress {
    pub config: BackboneTrainConfig,
    pub data: String,
    /// Per cue channel, its mean and standard deviation over the training frames.
    pub cue_mean: Vec<f32>,
    pub cue_std: Vec<f32>,
    pub steps_done: usize,
    pub losses: Vec<f32>,
    pub seconds: f64,
}

/// A cue model plus how its parameters are named in the files.
pub struct CueBuilt {
    pub model: CueModel,
    backbone_records: Vec<ParamRecord>,
    head_records: Vec<ParamRecord>,
}

impl CueBuilt {
    /// Builds the model from a checkpoint's dict (`backbone.*` and `cue_head.*`), or at random
    /// from the configuration's seed.
    pub fn new(config: &BackboneTrainConfig, init: Option<&StateDict>, device: &Device) -> Result<Self, EncoderError> {
        let backbone_dict = init.map(|d| d.sub("backbone."));
        let head_dict = init.map(|d| StateDict { tensors: d.tensors.iter().filter(|(k, _)| k.starts_with("cue_head.")).map(|(k, v)| (k.clone(), v.clone())).collect(), ..Default::default() });
        Self::from_parts(config, backbone_dict.as_ref(), head_dict.as_ref(), device)
    }

    /// Builds the model from a backbone's dict (DINOv2 names) and a head's (`cue_head.*`), each
    /// at random from the configuration's seed where not given.
    pub fn from_parts(config: &BackboneTrainConfig, backbone_dict: Option<&StateDict>, head_dict: Option<&StateDict>, device: &Device) -> Result<Self, EncoderError> {
        let load_err = |part: &str, error| EncoderError::Load { path: PathBuf::from(part), error };
        let mut l = backbone_dict.map_or_else(|| ParamLoader::random(config.seed, device), |d| ParamLoader::from_dict(d, device));
        let backbone = DinoV2::load(&mut l, &config.backbone);
        let backbone_records = l.records().to_vec();
        l.finish().map_err(|e| load_err("backbone weights", e))?;
        let backbone = if config.positions { backbone } else { backbone.without_position_embedding() };
        // A frozen backbone's parameters take no gradient, so its forward pass records no graph
        // (one that its detached output would leave behind every step).
        let backbone = if config.frozen_backbone.is_some() { backbone.no_grad() } else { backbone };
        let mut l = head_dict.map_or_else(|| ParamLoader::random(config.seed.wrapping_add(1), device), |d| ParamLoader::from_dict(d, device));
        let p = config.backbone.patch_size;
        let head = l.linear("cue_head", config.backbone.embed_dim, config.channels() * p * p, true);
        let head_records = l.records().to_vec();
        l.finish().map_err(|e| load_err("cue head weights", e))?;
        Ok(CueBuilt { model: CueModel { backbone, head }, backbone_records, head_records })
    }

    pub fn backbone_dict(&self) -> StateDict {
        export_state_dict(&self.model.backbone, &self.backbone_records)
    }

    /// Every parameter with its file name: the backbone's (DINOv2 names), then the head's.
    pub fn records(&self) -> impl Iterator<Item = &ParamRecord> {
        self.backbone_records.iter().chain(&self.head_records)
    }

    /// Both parts in one dict, `backbone.*` and `cue_head.*` (checkpoints).
    pub fn combined(&self) -> StateDict {
        let mut all = StateDict::default();
        for (k, v) in self.backbone_dict().tensors {
            all.insert(format!("backbone.{k}"), v);
        }
        for (k, v) in export_state_dict(&self.model.head, &self.head_records).tensors {
            all.insert(k, v);
        }
        all
    }
}

/// Per channel, mean and standard deviation of every frame's cues (C, H, W).
pub fn cue_statistics(frames: &CueFrames, config: &BackboneTrainConfig) -> Result<(Vec<f32>, Vec<f32>), EncoderError> {
    let c = config.channels();
    let plane = config.input.0 * config.input.1;
    let (mut sum, mut sq) = (vec![0.0f64; c], vec![0.0f64; c]);
    for i in 0..frames.images.len() {
        let cues = frames.cues(config, i)?;
        for (ch, values) in cues.chunks_exact(plane).enumerate() {
            for &v in values {
                if !v.is_finite() {
                    return Err(EncoderError::NonFinite(format!("frame {i}'s cue channel {ch}")));
                }
                sum[ch] += v as f64;
                sq[ch] += (v as f64).powi(2);
            }
        }
    }
    let n = (frames.images.len() * plane) as f64;
    let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
    // A constant channel (e.g. no flow at all) is left unscaled rather than divided by zero.
    let std = sq.iter().zip(&mean).map(|(s, m)| (s / n - m * m).max(0.0).sqrt()).map(|s| if s > 1e-6 { s as f32 } else { 1.0 }).collect();
    Ok((mean.into_iter().map(|m| m as f32).collect(), std))
}

fn step_rng(seed: u64, step: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xb4c6_b0e5);
    rng.set_stream(step as u64 + 1);
    rng
}

/// The loss of step `step`'s batch (drawn from (seed, step) alone), the cues standardised by
/// the progress's statistics.
pub fn step_loss(built: &CueBuilt, frames: &CueFrames, progress: &BackboneProgress, step: usize, device: &Device) -> Result<Tensor<1>, EncoderError> {
    let config = &progress.config;
    let mut rng = step_rng(config.seed, step);
    let (h, w) = config.input;
    let (c, plane) = (config.channels(), h * w);
    let mut pixels = Vec::with_capacity(config.batch_size * 3 * plane);
    let mut targets = Vec::with_capacity(config.batch_size * c * plane);
    for _ in 0..config.batch_size {
        let i = rng.random_range(0..frames.images.len());
        pixels.extend(normalised(&frames.images[i], config.input, IMAGENET_MEAN, IMAGENET_STD));
        let cues = frames.cues(config, i)?;
        for (ch, values) in cues.chunks_exact(plane).enumerate() {
            targets.extend(values.iter().map(|v| (v - progress.cue_mean[ch]) / progress.cue_std[ch]));
        }
    }
    let b = config.batch_size;
    let p = config.backbone.patch_size;
    let images = Tensor::<4>::from_data(TensorData::new(pixels, [b, 3, h, w]), device);
    let target = patchify(Tensor::<4>::from_data(TensorData::new(targets, [b, c, h, w]), device), p);
    let (features, predicted) = built.model.forward(images);
    let loss = (predicted - target.clone()).powi_scalar(2).mean();
    if config.affinity_weight == 0.0 {
        return Ok(loss);
    }
    // The colour of what moves in each token, from its true cues; AFFINITY_TOKENS of the
    // batch's tokens, drawn after the frames.
    let [_, n, _] = target.dims();
    let token_cues = target.reshape([b, n, c, p * p]).mean_dim(3).reshape([b, n, c]);
    let values = grouping_values(&config.cues, &progress.cue_mean, &progress.cue_std, token_cues).expect("validated: the grouping cues are there");
    let v = values.dims()[2];
    let count = AFFINITY_TOKENS.min(b * n);
    let picked: Vec<i64> = rand::seq::index::sample(&mut rng, b * n, count).into_iter().map(|i| i as i64).collect();
    let picked = Tensor::<1, burn::tensor::Int>::from_data(TensorData::new(picked, [count]), device);
    let d = features.dims()[2];
    let features = features.reshape([b * n, d]).select(0, picked.clone());
    let values = values.reshape([b * n, v]).select(0, picked);
    Ok(loss + affinity_loss(features, values) * config.affinity_weight)
}

/// Tokens drawn per step for the feature-affinity loss (its cost is their number squared).
const AFFINITY_TOKENS: usize = 1024;

/// The distance between two tokens' values at which their target affinity is 1/e: within one
/// object, chromaticity varies by a few hundredths under shading; between the stage (0), the
/// robot's grey (1, 1, 1), the container's yellow and the cup's red it differs by 1 or more.
pub const AFFINITY_SCALE: f32 = 0.3;

/// How alike tokens' values (B, M, V) are, pair by pair within each of the B sets:
/// exp(-|v_i - v_j|^2 / AFFINITY_SCALE^2), (B, M, M), no gradient.
pub fn value_affinity(values: Tensor<3>) -> Tensor<3> {
    let squares = values.clone().powi_scalar(2).sum_dim(2); // (B, M, 1)
    let distances = (squares.clone() + squares.swap_dims(1, 2) - values.clone().matmul(values.swap_dims(1, 2)) * 2.0).clamp_min(0.0);
    (distances / -(AFFINITY_SCALE * AFFINITY_SCALE)).exp().detach()
}

/// The feature-affinity loss: features (M, D) of M tokens should correlate (Pearson, over
/// their D channels) as their values (M, V) agree, exp(-|v_i - v_j|^2 / AFFINITY_SCALE^2):
/// 1 for tokens of one thing, 0 between things. The weighted mean squared error over all M^2
/// pairs, each token weighted by the inverse of its affinities' sum (the number of tokens of
/// its thing): every pair of things then weighs alike, so that a container of 5 tokens counts
/// as much as a floor of 500, which an unweighted mean all but ignores.
///
/// Cue regression only asks that the cues can be read off the features linearly; this asks
/// that the features' own geometry separate what moves by its colour, as DINOv2's does its
/// objects, so that slots reconstructing them take one object each.
pub fn affinity_loss(features: Tensor<2>, values: Tensor<2>) -> Tensor<1> {
    let [m, d] = features.dims();
    let unit = crate::slots::standardised_tokens(features.reshape([1, m, d])).reshape([m, d]);
    let correlation = unit.clone().matmul(unit.transpose()) / d as f32;
    let target = value_affinity(values.unsqueeze_dim::<3>(0)).reshape([m, m]);
    let weight = target.clone().sum_dim(1).recip(); // (M, 1), at most 1: A_ii = 1
    let pairs = weight.clone().matmul(weight.clone().transpose()); // (M, M)
    ((correlation - target).powi_scalar(2) * pairs).sum() / weight.sum().powi_scalar(2)
}

/// What the backbone run reports after each step.
pub struct BackboneStep {
    pub step: usize,
    pub steps: usize,
    pub loss: f32,
    pub lr: f64,
}

/// Pretrains a backbone on `frames` into `dir` (see the module docs): `DIR/backbone.safetensors`
/// with its configuration and supervision in the metadata, checkpoints in `DIR/checkpoint`.
/// With `resume`, a run already in `dir` with the same settings and data continues from its
/// last checkpoint; without it, such a run is an error rather than overwritten.
pub fn train_backbone(frames: &CueFrames, config: &BackboneTrainConfig, dir: &Path, resume: bool, device: &Device, on_step: impl FnMut(&BackboneStep)) -> Result<BackboneProgress, EncoderError> {
    if config.frozen_backbone.is_some() {
        return Err(EncoderError::Config("a run with a frozen backbone trains its cue head alone: use train_cue_head".into()));
    }
    train(frames, config, None, dir, resume, device, on_step)
}

/// Trains a cue head alone on the frozen `backbone` (DINOv2 names; `config.backbone` must be
/// its configuration) into `dir`: `DIR/cue_head.safetensors` ([`CUE_HEAD_FILE`]) for that
/// backbone, checkpoints in `DIR/checkpoint`, resumable as [`train_backbone`] is. The
/// backbone's weights are left as they are, so a slot model trained on them keeps reading the
/// features it was trained on, and gains the head's per-pixel cues (e.g. for
/// [`crate::slots::PixelReadout::MovingColour`]).
pub fn train_cue_head(frames: &CueFrames, config: &BackboneTrainConfig, backbone: &StateDict, dir: &Path, resume: bool, device: &Device, on_step: impl FnMut(&BackboneStep)) -> Result<BackboneProgress, EncoderError> {
    let config = BackboneTrainConfig { frozen_backbone: Some(tensor_digest(backbone)), ..config.clone() };
    train(frames, &config, Some(backbone), dir, resume, device, on_step)
}

fn train(frames: &CueFrames, config: &BackboneTrainConfig, frozen: Option<&StateDict>, dir: &Path, resume: bool, device: &Device, mut on_step: impl FnMut(&BackboneStep)) -> Result<BackboneProgress, EncoderError> {
    config.validate()?;
    if frames.images.is_empty() || frames.images.len() != frames.maps.len() {
        return Err(EncoderError::Config(format!("{} frames with {} cue maps: need at least one frame, each with its maps", frames.images.len(), frames.maps.len())));
    }
    let ad = device.clone().autodiff();
    let ckpt = dir.join("checkpoint");
    std::fs::create_dir_all(&ckpt).map_err(|e| checkpoint_err(&ckpt, e))?;
    let data = frames.fingerprint();
    let same_run = |found: &BackboneProgress| if found.config == *config && found.data == data { Ok(()) } else { Err(found.data.clone()) };
    let (mut built, mut optim, mut progress): (CueBuilt, ModuleOptimizer, BackboneProgress) = match resume_point(&ckpt, resume, same_run, |p: &BackboneProgress| p.steps_done, adam())? {
        Resume::At(found, all, optim) => (CueBuilt::new(config, Some(&all), &ad)?, optim, found),
        Resume::Started(found) => (CueBuilt::from_parts(config, frozen, None, &ad)?, adam(), found),
        Resume::Fresh => {
            let (cue_mean, cue_std) = cue_statistics(frames, config)?;
            let progress = BackboneProgress { config: config.clone(), data, cue_mean, cue_std, steps_done: 0, losses: vec![], seconds: 0.0 };
            (CueBuilt::from_parts(config, frozen, None, &ad)?, adam(), progress)
        }
    };
    let warmup = ((config.steps as f64 * config.warmup_fraction).round() as usize).max(1);
    let (started, seconds_before) = (Instant::now(), progress.seconds);
    for step in progress.steps_done..config.steps {
        let loss = step_loss(&built, frames, &progress, step, &ad)?;
        let value: f32 = loss.clone().into_scalar();
        if !value.is_finite() {
            return Err(EncoderError::Diverged { step, loss: value });
        }
        let mut grads = GradientsParams::from_grads(loss.backward(), &built.model);
        clip_global_norm(&built.model, &mut grads, config.grad_clip);
        let lr = learning_rate(config.lr, step, config.steps, warmup);
        built.model = optim.step(lr, built.model, grads);
        progress.steps_done = step + 1;
        progress.losses.push(value);
        progress.seconds = seconds_before + started.elapsed().as_secs_f64();
        if progress.steps_done % config.checkpoint_every == 0 || progress.steps_done == config.steps {
            save_checkpoint(&ckpt, progress.steps_done, &built.combined(), &optim, &progress)?;
            if frozen.is_none() {
                save_backbone(dir, &built, &progress)?;
            }
            save_cue_head(dir, &built, &progress)?;
        }
        on_step(&BackboneStep { step: step + 1, steps: config.steps, loss: value, lr });
    }
    Ok(progress)
}

/// Writes `backbone.safetensors`: DINOv2's names, its configuration, whether it uses its
/// position embedding, and what supervised it.
fn save_backbone(dir: &Path, built: &CueBuilt, progress: &BackboneProgress) -> Result<(), EncoderError> {
    let config = &progress.config;
    let supervision = Supervision {
        method: match (config.affinity_weight > 0.0).then(|| Grouping::of(&config.cues)).flatten() {
            Some(Grouping::Objects) => "dense cue regression and feature affinity by the ray-cast object ids, on simulator videos",
            Some(Grouping::Colour(Standout::Moving)) => "dense cue regression and feature affinity by the colour of what moves, on simulator videos",
            Some(Grouping::Colour(Standout::Raised)) => "dense cue regression and feature affinity by the colour of what stands above the table, on simulator videos",
            None => "dense cue regression on simulator videos",
        }
        .into(),
        cues: config.cues.clone(),
        labels: config.cues.iter().any(|c| c.uses_labels()),
        data: progress.data.clone(),
        steps: progress.steps_done,
    };
    let meta = HashMap::from([
        ("format".to_string(), "\"asolv-dinov2\"".to_string()),
        ("backbone_config".to_string(), serde_json::to_string(&config.backbone).unwrap_or_default()),
        ("positions".to_string(), config.positions.to_string()),
        ("input".to_string(), serde_json::to_string(&config.input).unwrap_or_default()),
        (Supervision::KEY.to_string(), serde_json::to_string(&supervision).unwrap_or_default()),
    ]);
    safetensors_io::write(&dir.join("backbone.safetensors"), &built.backbone_dict(), meta)?;
    Ok(())
}

/// Writes `cue_head.safetensors` ([`CUE_HEAD_FILE`]): the head, its cues and their statistics,
/// and the digest of the backbone it reads.
fn save_cue_head(dir: &Path, built: &CueBuilt, progress: &BackboneProgress) -> Result<(), EncoderError> {
    let config = &progress.config;
    let backbone = built.backbone_dict();
    let head_meta = HashMap::from([
        ("format".to_string(), "\"asolv-cue-head\"".to_string()),
        ("cues".to_string(), serde_json::to_string(&config.cues).unwrap_or_default()),
        ("cue_mean".to_string(), serde_json::to_string(&progress.cue_mean).unwrap_or_default()),
        ("cue_std".to_string(), serde_json::to_string(&progress.cue_std).unwrap_or_default()),
        (CUE_HEAD_BACKBONE_KEY.to_string(), serde_json::to_string(&tensor_digest(&backbone)).unwrap_or_default()),
    ]);
    safetensors_io::write(&dir.join(CUE_HEAD_FILE), &export_state_dict(&built.model.head, &built.head_records), head_meta)?;
    Ok(())
}

/// The cue head's file beside `backbone.safetensors`: `cue_head.weight` (C p^2, D) and
/// `cue_head.bias`, mapping a token's features to its patch of standardised cues, channel-major
/// in the order of the metadata's `cues`, each channel's training mean and deviation in
/// `cue_mean` and `cue_std`. Kept for what reads the backbone's cues, such as the
/// slot model's clustering on them ([`super::ClusterValues::BackboneCues`]).
pub const CUE_HEAD_FILE: &str = "cue_head.safetensors";

/// The cue head's metadata key for the [`tensor_digest`] of its backbone.
pub const CUE_HEAD_BACKBONE_KEY: &str = "backbone_digest";

/// A trained cue head, frozen: each token's predicted cues, averaged over its patch.
pub struct CueHead {
    linear: Linear,
    cues: Vec<Cue>,
    mean: Vec<f32>,
    std: Vec<f32>,
    patch: usize,
}

/// A token is moving, for [`moving_colour`], when most of its pixels are.
const MOVING_MAJORITY: f32 = 0.5;

/// The colour of what moves in each token: from its mean moving mask (B, N, 1) and mean moving
/// chromaticity (B, N, 3), raw, the mean chromaticity of its moving pixels where most of them
/// move, and 0 elsewhere (B, N, 3): an object's colour whether the token covers it wholly or at
/// an edge, the static stage one value.
pub fn moving_colour(moving: Tensor<3>, moving_chromaticity: Tensor<3>) -> Tensor<3> {
    let majority = moving.clone().greater_equal_elem(MOVING_MAJORITY).float();
    moving_chromaticity / moving.clamp_min(MOVING_MAJORITY) * majority
}

/// The mask that sets the objects apart from the stage, with the cue of its colour: what moves
/// ([`Cue::Moving`]) or what stands above the table ([`Cue::Raised`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Standout {
    Moving,
    Raised,
}

impl Standout {
    /// The masks in the order they are preferred where a head predicts both: the raised one
    /// keeps the robot's fixed base, which never moves.
    const PREFERRED: [Standout; 2] = [Standout::Raised, Standout::Moving];

    /// (the mask's cue, its colour's cue)
    fn cues(self) -> (Cue, Cue) {
        match self {
            Standout::Moving => (Cue::Moving, Cue::MovingChromaticity),
            Standout::Raised => (Cue::Raised, Cue::RaisedChromaticity),
        }
    }

    /// The mask `cues` predict, the first of [`Self::PREFERRED`] they have.
    fn mask_in(cues: &[Cue]) -> Option<Standout> {
        Self::PREFERRED.into_iter().find(|s| cues.contains(&s.cues().0))
    }

    /// The first of [`Self::PREFERRED`] whose mask and colour `cues` both have.
    fn colour_in(cues: &[Cue]) -> Option<Standout> {
        Self::PREFERRED.into_iter().find(|s| {
            let (mask, colour) = s.cues();
            cues.contains(&mask) && cues.contains(&colour)
        })
    }
}

/// What tokens are grouped by (the feature affinity, the slot model's clustering), as the cues
/// allow: the object ids where [`Cue::Objects`] is among them, else the colour of what stands
/// out ([`Standout::colour_in`]: what stands above the table, else what moves). Decided here
/// alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Grouping {
    Objects,
    Colour(Standout),
}

impl Grouping {
    fn of(cues: &[Cue]) -> Option<Grouping> {
        if cues.contains(&Cue::Objects) {
            Some(Grouping::Objects)
        } else {
            Standout::colour_in(cues).map(Grouping::Colour)
        }
    }

    /// Values per token: an object's fraction each, or a colour.
    fn channels(self) -> usize {
        match self {
            Grouping::Objects => OBJECT_CHANNELS,
            Grouping::Colour(_) => 3,
        }
    }
}

/// The values tokens are grouped by, from per-token cues (B, N, C) standardised by `mean` and
/// `std` in the channel order of `cues`: each token's object fractions ([`Cue::Objects`], raw:
/// one object's tokens at its one-hot, the stage at 0), or the colour of what stands out in it
/// ([`moving_colour`] of the chosen mask), as [`Grouping::of`] decides; None where the cues
/// allow neither.
fn grouping_values(cues: &[Cue], mean: &[f32], std: &[f32], token_cues: Tensor<3>) -> Option<Tensor<3>> {
    let offset = |cue: Cue| cues.iter().position(|&c| c == cue).map(|at| cues[..at].iter().map(|c| c.channels()).sum::<usize>());
    let device = token_cues.device();
    let raw = |from: usize, len: usize| {
        let row = |v: &[f32]| Tensor::<3>::from_data(TensorData::new(v[from..from + len].to_vec(), [1, 1, len]), &device);
        token_cues.clone().narrow(2, from, len) * row(std) + row(mean)
    };
    Some(match Grouping::of(cues)? {
        Grouping::Objects => raw(offset(Cue::Objects)?, OBJECT_CHANNELS),
        Grouping::Colour(standout) => {
            let (mask, colour) = standout.cues();
            moving_colour(raw(offset(mask)?, 1), raw(offset(colour)?, 3))
        }
    })
}

impl CueHead {
    /// The head in `dict` ([`CUE_HEAD_FILE`]) for `backbone` (whose digest its metadata must
    /// name) of width `embed_dim` and patch size `patch`.
    pub fn from_dict(dict: &StateDict, backbone: &StateDict, embed_dim: usize, patch: usize, device: &Device) -> Result<Self, EncoderError> {
        let config = |m: String| EncoderError::Config(format!("cue head: {m}"));
        let trained_on = dict.info.get(CUE_HEAD_BACKBONE_KEY).and_then(|v| v.as_str()).ok_or_else(|| config(format!("no {CUE_HEAD_BACKBONE_KEY:?} metadata (the backbone it was trained with)")))?;
        let digest = tensor_digest(backbone);
        if trained_on != digest {
            return Err(config(format!("trained with another backbone (digest {trained_on:?}) than this one ({digest:?})")));
        }
        let meta = |key: &str| dict.info.get(key).cloned().ok_or_else(|| config(format!("no {key:?} metadata")));
        let cues = Self::cues_in(dict)?;
        let mean: Vec<f32> = serde_json::from_value(meta("cue_mean")?).map_err(|e| config(format!("metadata \"cue_mean\": {e}")))?;
        let std: Vec<f32> = serde_json::from_value(meta("cue_std")?).map_err(|e| config(format!("metadata \"cue_std\": {e}")))?;
        let channels: usize = cues.iter().map(|c| c.channels()).sum();
        let out = dict.get("cue_head.bias").map(|t| t.shape.clone()).ok_or_else(|| config("no tensor cue_head.bias".into()))?;
        if out != [channels * patch * patch] || mean.len() != channels || std.len() != channels {
            return Err(config(format!("cue_head.bias has shape {out:?} and {} / {} channel statistics; cues {cues:?} at patch {patch} need {channels} x {patch}^2 and {channels}", mean.len(), std.len())));
        }
        let mut l = ParamLoader::from_dict(dict, device);
        let linear = l.linear("cue_head", embed_dim, channels * patch * patch, true);
        l.finish().map_err(|error| EncoderError::Load { path: PathBuf::from("cue head weights"), error })?;
        Ok(CueHead { linear, cues, mean, std, patch })
    }

    /// The cues a cue-head file predicts, from its metadata (nothing else is read or checked).
    fn cues_in(dict: &StateDict) -> Result<Vec<Cue>, EncoderError> {
        let cues = dict.info.get("cues").cloned().ok_or_else(|| EncoderError::Config("cue head: no \"cues\" metadata".into()))?;
        serde_json::from_value(cues).map_err(|e| EncoderError::Config(format!("cue head: metadata \"cues\": {e}")))
    }

    /// Channels of [`Self::clustering_values`] of the head in a cue-head file, from its
    /// metadata alone (building it checks the rest).
    pub fn value_channels_in(dict: &StateDict) -> Result<usize, EncoderError> {
        let cues = Self::cues_in(dict)?;
        Ok(Grouping::of(&cues).map_or_else(|| cues.iter().map(|c| c.channels()).sum(), Grouping::channels))
    }

    /// Channels of [`Self::clustering_values`].
    pub fn value_channels(&self) -> usize {
        Grouping::of(&self.cues).map_or(self.channels(), Grouping::channels)
    }

    fn channels(&self) -> usize {
        self.mean.len()
    }

    /// Whether its clustering values are colours (it predicts a mask and its colour, not the
    /// object ids).
    pub fn gives_colours(&self) -> bool {
        matches!(Grouping::of(&self.cues), Some(Grouping::Colour(_)))
    }

    /// What the slot model's clustering groups tokens by (`ClusterValues::BackboneCues`),
    /// (B, N, V) for tokens (B, N, D): its predicted object fractions (4 values) where the head
    /// predicts [`Cue::Objects`], else the colour of what stands out in each ([`moving_colour`],
    /// 3 values) where it predicts a mask and its colour ([`Cue::Raised`] and
    /// [`Cue::RaisedChromaticity`], or [`Cue::Moving`] and [`Cue::MovingChromaticity`]);
    /// otherwise each token's standardised cues ([`Self::token_cues`]).
    pub fn clustering_values(&self, tokens: Tensor<3>) -> Tensor<3> {
        let cues = self.token_cues(tokens);
        grouping_values(&self.cues, &self.mean, &self.std, cues.clone()).unwrap_or(cues)
    }

    /// Whether it predicts a mask of what stands out, [`Cue::Raised`] or [`Cue::Moving`]
    /// ([`Self::mask_pixels`]).
    pub fn predicts_mask(&self) -> bool {
        Standout::mask_in(&self.cues).is_some()
    }

    /// Tokens (B, N, D) of a (rows, cols) grid, pre-norm -> the head's mask of what stands out
    /// ([`Cue::Raised`] where it predicts it, else [`Cue::Moving`]) at pixel resolution,
    /// (B, rows p, cols p), clamped to [0, 1] (its training values are 0 or 1 but at the cue
    /// maps' resized edges), no gradient; None where it predicts neither.
    pub fn mask_pixels(&self, tokens: Tensor<3>, (rows, cols): (usize, usize)) -> Option<Tensor<3>> {
        let mask = Standout::mask_in(&self.cues)?.cues().0;
        let at = self.cues.iter().position(|&c| c == mask)?;
        let m: usize = self.cues[..at].iter().map(|c| c.channels()).sum();
        let [b, n, _] = tokens.dims();
        let (p, c) = (self.patch, self.channels());
        let patches = linear(&self.linear, tokens).reshape([b, n, c, p * p]).narrow(2, m, 1); // (B, N, 1, p^2)
        let plane = patches.reshape([b, rows, cols, p, p]).permute([0, 1, 3, 2, 4]).reshape([b, rows * p, cols * p]);
        Some((plane * self.std[m] + self.mean[m]).clamp(0.0, 1.0).detach())
    }

    /// Tokens (B, N, D), pre-norm as the head was trained on -> each token's cues, the mean of
    /// its patch's predicted pixels per channel (standardised units): (B, N, C), no gradient.
    pub fn token_cues(&self, tokens: Tensor<3>) -> Tensor<3> {
        let [b, n, _] = tokens.dims();
        let pixels = self.patch * self.patch;
        let c = self.channels();
        linear(&self.linear, tokens).reshape([b, n, c, pixels]).mean_dim(3).reshape([b, n, c]).detach()
    }
}
