//! SOLV's slot model (gorkaydemir/SOLV `models/model.py`): the spatial binder (invariant slot
//! attention), the temporal binder, the slot merger and the decoder.

pub mod decoder;
pub mod merger;
pub mod solv;
pub mod spatial;
pub mod temporal;

use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

/// The slot model's sizes, as SOLV's `args` (`num_slots`, `slot_dim`, `slot_att_iter`,
/// `resize_to / patch_size`, `N`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SlotConfig {
    pub num_slots: usize,
    pub slot_dim: usize,
    /// Slot-attention iterations; the binder runs `iters + 1` passes.
    pub iters: usize,
    /// Token grid (rows, columns), e.g. 24x36 for 336x504 inputs with patch 14.
    pub grid: (usize, usize),
    /// Backbone feature width (768 for ViT-B/14).
    pub input_dim: usize,
    /// Frames on each side of the middle one in a training window (SOLV's `N`; 5 frames = 2).
    pub context_frames: usize,
    /// Width of the decoder MLP's hidden layers (SOLV: 1024).
    pub decoder_hidden: usize,
    /// Features per token the decoder reconstructs: the backbone's width for SOLV (frozen
    /// DINOv2 features), 3 * patch^2 when trained from scratch on pixel patches (see
    /// [`crate::training::Target::dim`]).
    pub target_dim: usize,
    /// Whether the decoder has a background layer behind the slots (asolv's from-scratch
    /// default; not in SOLV): see [`decoder::Decoder::background_logit`].
    #[serde(default)]
    pub background_layer: bool,
    /// Where the model's segmentation into slots is read (SOLV: the decoder's alpha masks).
    #[serde(default)]
    pub segmentation: Segmentation,
    /// How each pixel's slot is read from the segmentation's per-token masks.
    #[serde(default)]
    pub pixels: PixelReadout,
    /// Whether the spatial binder starts each frame's slots at tokens of that frame, chosen
    /// far apart in feature space ([`spatial::farthest_tokens`]), instead of at SOLV's learned
    /// starts (asolv's; not in SOLV).
    #[serde(default)]
    pub seeded_starts: bool,
}

/// Which masks segment a frame into its (merged) slots.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Segmentation {
    /// The decoder's alpha masks, as SOLV evaluates segmentation.
    #[default]
    Decoder,
    /// The spatial binder's assignment of tokens to slots (its attention's softmax over
    /// slots): for models whose binder is trained to cluster tokens
    /// ([`crate::training::TrainConfig::cluster_weight`]).
    Binder,
}

/// How each pixel's slot is read from per-token masks over the K slots.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PixelReadout {
    /// The masks upsampled bilinearly, each pixel to the largest (SOLV's evaluation).
    #[default]
    Upsampled,
    /// Each pixel to the slot of largest posterior in a mixture of chromaticities (colour over
    /// brightness) whose prior is the upsampled masks: the E-step, at pixel resolution, of the
    /// clustering that [`crate::training::TrainConfig::cluster_weight`] trains the binder to do
    /// on tokens (see [`crate::masks::assign_pixels`]). Token masks cannot follow an edge that
    /// crosses a token; the pixels' own colour can.
    Chromaticity,
    /// As [`Self::Chromaticity`], with a 4th value per pixel beside its chromaticity: the
    /// moving mask that the backbone's cue head predicts at that pixel, weighted (0 for the
    /// static table and floor). The robot has the table's grey but not its motion, which
    /// chromaticity alone cannot tell apart at an edge. Needs the backbone's cue head
    /// ([`crate::training::backbone::CUE_HEAD_FILE`]).
    MovingColour,
}

/// Tokens (B, N, D) each standardised over its D channels (zero mean, unit variance), so that
/// distances weigh every channel alike whatever the features' scale.
pub(crate) fn standardised_tokens(tokens: Tensor<3>) -> Tensor<3> {
    let mean = tokens.clone().mean_dim(2);
    let centred = tokens - mean;
    let std = (centred.clone().powi_scalar(2).mean_dim(2) + 1e-6).sqrt();
    centred / std
}

impl std::str::FromStr for Segmentation {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        asolv_formats::variant::by_name(s, "segmentation", "decoder or binder")
    }
}

impl std::str::FromStr for PixelReadout {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        asolv_formats::variant::by_name(s, "pixel readout", "upsampled, chromaticity or moving_colour")
    }
}

impl SlotConfig {
    /// SOLV's released configuration: 8 slots of 128, 3 iterations, 336x504 input to ViT-B/14.
    pub fn solv() -> Self {
        SlotConfig {
            num_slots: 8,
            slot_dim: 128,
            iters: 3,
            grid: (24, 36),
            input_dim: 768,
            context_frames: 2,
            decoder_hidden: 1024,
            target_dim: 768,
            background_layer: false,
            segmentation: Segmentation::Decoder,
            pixels: PixelReadout::Upsampled,
            seeded_starts: false,
        }
    }

    /// SOLV's slot model on another backbone (width `input_dim`, token grid `grid`),
    /// reconstructing that backbone's features.
    pub fn for_backbone(input_dim: usize, grid: (usize, usize)) -> Self {
        SlotConfig { input_dim, grid, target_dim: input_dim, ..Self::solv() }
    }

    pub fn tokens(&self) -> usize {
        self.grid.0 * self.grid.1
    }

    pub fn window(&self) -> usize {
        2 * self.context_frames + 1
    }

    /// Reads SOLV's training `args` (an `argparse.Namespace` in its checkpoints, as JSON);
    /// arguments a checkpoint omits take SOLV's `read_args.py` defaults, and the patch size
    /// comes from the encoder name (`dinov2-vitb-14` -> 14).
    pub fn from_solv_args(args: &serde_json::Value, input_dim: usize) -> Result<Self, String> {
        let state = args.get("state").unwrap_or(args);
        let n = |k: &str, default: usize| match state.get(k) {
            None => Ok(default),
            Some(v) => v.as_u64().map(|x| x as usize).ok_or(format!("SOLV argument {k} = {v} is not a count")),
        };
        let resize: Vec<usize> = match state.get("resize_to") {
            None => vec![336, 504],
            Some(v) => v
                .as_array()
                .map(|a| a.iter().filter_map(|x| x.as_u64().map(|x| x as usize)).collect())
                .unwrap_or_default(),
        };
        let encoder = state.get("encoder").and_then(|v| v.as_str()).unwrap_or("dinov2-vitb-14");
        let patch = match state.get("patch_size") {
            Some(_) => n("patch_size", 14)?,
            None => encoder.rsplit('-').next().and_then(|p| p.parse().ok()).unwrap_or(14),
        };
        let [h, w] = resize[..] else { return Err(format!("SOLV argument resize_to = {resize:?} is not [H, W]")) };
        if patch == 0 || h % patch != 0 || w % patch != 0 {
            return Err(format!("resize_to {h}x{w} is not a multiple of the patch size {patch}"));
        }
        Ok(SlotConfig {
            num_slots: n("num_slots", 8)?,
            slot_dim: n("slot_dim", 128)?,
            iters: n("slot_att_iter", 3)?,
            grid: (h / patch, w / patch),
            input_dim,
            context_frames: n("N", 2)?,
            decoder_hidden: 1024,
            target_dim: input_dim,
            background_layer: false,
            segmentation: Segmentation::Decoder,
            pixels: PixelReadout::Upsampled,
            seeded_starts: false,
        })
    }
}

impl SlotConfig {
    /// Sizes of a SOLV state dict that carries no `args` (e.g. safetensors): asolv's own files
    /// carry the whole configuration (`slot_config` metadata); otherwise they are read off the
    /// tensors: the decoder's widths from `dec.layer1`/`dec.layer5`, slots from
    /// `s_bind.slots`, window from `t_bind.pos_embed_temporal`, the token grid from the file's
    /// `grid` metadata, or SOLV's 24x36 when `abs_grid` has 864 rows.
    pub fn solv_for(dict: &asolv_formats::StateDict, input_dim: usize) -> Result<Self, String> {
        if let Some(v) = dict.info.get("slot_config") {
            let c: SlotConfig = serde_json::from_value(v.clone()).map_err(|e| format!("slot_config metadata: {e}"))?;
            if c.input_dim != input_dim {
                return Err(format!("slot model expects {}-d features, backbone gives {input_dim}", c.input_dim));
            }
            return Ok(c);
        }
        let shape = |k: &str| dict.get(k).map(|t| t.shape.clone()).ok_or(format!("no {k}: not a SOLV state dict"));
        let slots = shape("s_bind.slots")?;
        let grid_rows = shape("s_bind.abs_grid")?.get(2).copied().unwrap_or(0);
        let window = shape("t_bind.pos_embed_temporal")?.get(1).copied().unwrap_or(5);
        let hidden = shape("dec.layer1.weight")?[0];
        let target_dim = shape("dec.layer5.weight")?[0].saturating_sub(1);
        let grid = match dict.info.get("grid").and_then(|g| serde_json::from_value::<(usize, usize)>(g.clone()).ok()) {
            Some(g) => g,
            None if grid_rows == 864 => (24, 36),
            None => return Err(format!("cannot tell the token grid of {grid_rows} positions; add 'grid' metadata")),
        };
        if grid.0 * grid.1 != grid_rows {
            return Err(format!("grid {grid:?} does not hold abs_grid's {grid_rows} positions"));
        }
        let [_, num_slots, slot_dim] = slots[..] else { return Err(format!("s_bind.slots has shape {slots:?}")) };
        Ok(SlotConfig { num_slots, slot_dim, iters: 3, grid, input_dim, context_frames: window / 2, decoder_hidden: hidden, target_dim, background_layer: dict.get("dec.background_logit").is_some(), segmentation: Segmentation::Decoder, pixels: PixelReadout::Upsampled, seeded_starts: false })
    }
}

/// SOLV's `abs_grid` initial value: `meshgrid(linspace(-1,1,W), linspace(-1,1,H), 'xy')`,
/// (N, 2) row-major over the token grid, channel 0 = x.
pub fn abs_grid_values(h: usize, w: usize) -> Vec<f32> {
    let lin = |n: usize, i: usize| if n == 1 { -1.0 } else { -1.0 + 2.0 * i as f32 / (n - 1) as f32 };
    let mut v = Vec::with_capacity(h * w * 2);
    for r in 0..h {
        for c in 0..w {
            v.push(lin(w, c));
            v.push(lin(h, r));
        }
    }
    v
}
