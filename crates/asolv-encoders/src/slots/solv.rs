//! SOLV's training forward (`SOLV.forward`): spatial binder on every frame of each window,
//! temporal binder, merger on the middle frame, decoder, and the feature-reconstruction loss.

use asolv_formats::StateDict;
use burn::module::{Module, Param};
use burn::tensor::activation::softmax;
use burn::tensor::{Bool, Int, Tensor, TensorData};

use super::SlotConfig;
use super::decoder::Decoder;
use super::merger::{complete_linkage, labels_threshold, merge, slot_vectors};
use super::spatial::{SpatialBinder, position_and_spread, relative};
use super::temporal::TemporalBinder;
use crate::weights::{Init, LoadError, ParamLoader};

/// How the middle frame's slots are merged before decoding.
#[derive(Debug, Clone, PartialEq)]
pub enum MergeMode {
    /// SOLV with `merge_slots = False`.
    Off,
    /// SOLV's merger: cut at `distance`; samples with `skip[i]` stay unmerged (training-time
    /// random skip; empty = never skip).
    Threshold { distance: f64, skip: Vec<bool> },
}

#[derive(Module, Debug)]
pub struct Solv {
    pub s_bind: SpatialBinder,
    pub t_bind: TemporalBinder,
    pub dec: Decoder,
    pos_dec: Param<Tensor<3>>,
    num_slots: usize,
    context: usize,
}

pub struct SolvOutput {
    /// (B*F, S, D_slot)
    pub spatial_slots: Tensor<3>,
    /// Middle frame's spatial attention: (B, S, N').
    pub spatial_attn_mid: Tensor<3>,
    /// Middle frame's assignment of tokens to slots (softmax over slots): (B, S, N').
    pub spatial_assign_mid: Tensor<3>,
    /// (B, S, D_slot)
    pub temporal_slot_mid: Tensor<3>,
    /// (B, S, D_slot), rows past `slot_nums[i]` zero.
    pub merged_slots: Tensor<3>,
    pub slot_nums: Vec<usize>,
    /// (B, N, D_in)
    pub reconstruction: Tensor<3>,
    /// (B, S, N): decoder alpha masks, zero past `slot_nums[i]`.
    pub masks: Tensor<3>,
}

impl Solv {
    /// Loads SOLV's state dict names (`s_bind.*`, `t_bind.*`, `dec.*`, `pos_dec`).
    pub fn load(l: &mut ParamLoader, c: &SlotConfig) -> Self {
        Solv {
            s_bind: l.scope("s_bind", |l| SpatialBinder::load(l, c)),
            t_bind: l.scope("t_bind", |l| TemporalBinder::load(l, c)),
            dec: l.scope("dec", |l| Decoder::load(l, c)),
            pos_dec: l.param("pos_dec", [1, c.tokens(), c.slot_dim], Init::Normal(0.02)),
            num_slots: c.num_slots,
            context: c.context_frames,
        }
    }

    /// `pos_dec` set to zero and frozen: the decoder then places each slot's output only
    /// relative to that slot's position and spread, so one slot cannot paint the whole (static)
    /// scene from absolute positions (asolv's from-scratch default).
    pub fn without_decoder_positions(mut self) -> Self {
        let zeros = self.pos_dec.val().zeros_like();
        self.pos_dec = Param::initialized(self.pos_dec.id, zeros).set_require_grad(false);
        self
    }

    /// See [`SpatialBinder::with_centred_start`].
    pub fn with_centred_start(mut self) -> Self {
        self.s_bind = self.s_bind.with_centred_start();
        self
    }

    /// From a SOLV checkpoint's state dict (`module.`-prefixed keys are accepted).
    pub fn from_state_dict(dict: &StateDict, c: &SlotConfig, device: &burn::tensor::Device) -> Result<Self, LoadError> {
        let dict = dict.clone().strip_prefix("module.");
        let mut l = ParamLoader::from_dict(&dict, device);
        let model = Self::load(&mut l, c);
        l.finish().map(|_| model)
    }

    /// features: (B*F, N', D_in) backbone tokens of B windows of F frames, frame-major;
    /// token_indices: (B*F, N') grid positions of those tokens; present: (B, F) real frames;
    /// background: (1 or B, N, D_target) what the decoder's background layer paints, where the
    /// model has one (None: zeros).
    pub fn forward(
        &self,
        features: Tensor<3>,
        token_indices: Tensor<2, Int>,
        present: Tensor<2, Bool>,
        merge_mode: &MergeMode,
        background: Option<Tensor<3>>,
    ) -> SolvOutput {
        let device = features.device();
        let [bf, n_kept, _] = features.dims();
        let [b, f] = present.dims();
        assert_eq!(b * f, bf, "features hold B*F frames");
        let s = self.num_slots;

        let spatial = self.s_bind.forward(features, Some(token_indices.clone()));
        let middle = |t: Tensor<3>| t.reshape([b, f, s, n_kept]).narrow(1, self.context, 1).reshape([b, s, n_kept]);
        let spatial_attn_mid = middle(spatial.attn);
        let spatial_assign_mid = middle(spatial.assign);
        let temporal = self.t_bind.forward(spatial.slots.clone(), present);

        let (slots, attn, slot_nums) = match merge_mode {
            MergeMode::Off => (temporal.clone(), spatial_attn_mid.clone(), vec![s; b]),
            MergeMode::Threshold { distance, skip } => {
                let labels: Vec<Vec<usize>> = slot_vectors(&temporal)
                    .iter()
                    .enumerate()
                    .map(|(i, v)| {
                        if skip.get(i).copied().unwrap_or(false) {
                            (0..s).collect()
                        } else {
                            labels_threshold(&complete_linkage(v), s, *distance)
                        }
                    })
                    .collect();
                let m = merge(temporal.clone(), spatial_attn_mid.clone(), &labels, s, &device);
                (m.slots, m.attn, m.counts)
            }
        };

        // SOLV's get_rel_grid takes token_indices[i] for i < B (the first B frames, not each
        // window's middle frame); kept as is so trained weights see what they were trained on.
        let (reconstruction, masks) = self.decode(slots.clone(), attn, Some(token_indices.narrow(0, 0, b)), &slot_nums, background);
        SolvOutput { spatial_slots: spatial.slots, spatial_attn_mid, spatial_assign_mid, temporal_slot_mid: temporal, merged_slots: slots, slot_nums, reconstruction, masks }
    }

    /// SOLV's segmentation of single frames into given clusters of their slots, as SOLV
    /// evaluates it: the temporal binder (on a window whose neighbours are missing, as at a
    /// video's ends), the clusters merged, the decoder. spatial_slots (B, S, D_slot) and
    /// spatial_attn (B, S, N) from the spatial binder over all N tokens; labels: each slot's
    /// cluster (< k). Returns the decoder's alpha masks (B, k, N): per token, weights over the
    /// clusters summing to 1 (to 1 less the background layer's weight, where there is one).
    pub fn segment_frames(&self, spatial_slots: Tensor<3>, spatial_attn: Tensor<3>, labels: &[Vec<usize>], k: usize) -> Tensor<3> {
        let device = spatial_slots.device();
        let [b, s, d] = spatial_slots.dims();
        let c = self.context;
        let missing = Tensor::<4>::zeros([b, c, s, d], &device);
        let window = Tensor::cat(vec![missing.clone(), spatial_slots.unsqueeze_dim::<4>(1), missing], 1).reshape([b * (2 * c + 1), s, d]);
        let present: Vec<bool> = (0..b).flat_map(|_| (0..=2 * c).map(move |i| i == c)).collect();
        let present = Tensor::<2, Bool>::from_data(TensorData::new(present, [b, 2 * c + 1]), &device);
        let temporal = self.t_bind.forward(window, present);
        let m = merge(temporal, spatial_attn, labels, k, &device);
        self.decode(m.slots, m.attn, None, &m.counts, None).1
    }

    /// The decoder on (B, S, D_slot) slots placed by their attention (B, S, N') over the kept
    /// tokens (`token_indices`, None = all N): the reconstruction (B, N, D_target) and the alpha
    /// masks (B, S, N), normalised over each sample's first `slot_nums[i]` slots (zero past them)
    /// and the background layer, if any, which paints `background` (1 or B, N, D_target).
    fn decode(&self, slots: Tensor<3>, attn: Tensor<3>, token_indices: Option<Tensor<2, Int>>, slot_nums: &[usize], background: Option<Tensor<3>>) -> (Tensor<3>, Tensor<3>) {
        let device = slots.device();
        let [b, s, _] = slots.dims();
        let rel = self.relative_grid(attn, token_indices); // (B, S, N, D_slot)
        let n = rel.dims()[2];
        let d = rel.dims()[3];
        let slot_maps = slots.unsqueeze_dim::<4>(2) + self.pos_dec.val().unsqueeze::<4>() + rel;
        let out = self.dec.forward(slot_maps.reshape([b * s, n, d]));
        let d_in = out.dims()[2] - 1;
        let out = out.reshape([b, s, n, d_in + 1]);
        let channels = out.clone().narrow(3, 0, d_in);
        let logits = out.narrow(3, d_in, 1); // (B, S, N, 1)

        // Alpha softmax over each sample's first slot_nums slots only.
        let mut unused = vec![false; b * s];
        for (i, &k) in slot_nums.iter().enumerate() {
            for j in k..s {
                unused[i * s + j] = true;
            }
        }
        let unused = Tensor::<4, Bool>::from_data(TensorData::new(unused, [b, s, 1, 1]), &device).expand([b, s, n, 1]);
        let logits = logits.mask_fill(unused, f32::NEG_INFINITY);
        // The background layer, where there is one, is one more alpha in the softmax, behind
        // every slot: (B, S, N, 1) for the slots and (B, 1, N, 1) for it.
        let (slot_alpha, background_alpha) = match &self.dec.background_logit {
            None => (softmax(logits, 1), None),
            Some(background_logit) => {
                let background_logit = background_logit.val().reshape([1, 1, n, 1]).expand([b, 1, n, 1]);
                let alpha = softmax(Tensor::cat(vec![logits, background_logit], 1), 1);
                (alpha.clone().narrow(1, 0, s), Some(alpha.narrow(1, s, 1)))
            }
        };
        let mut reconstruction = (channels * slot_alpha.clone()).sum_dim(1).reshape([b, n, d_in]);
        if let (Some(alpha), Some(painted)) = (background_alpha, background) {
            reconstruction = reconstruction + alpha.reshape([b, n, 1]) * painted.expand([b, n, d_in]);
        }
        (reconstruction, slot_alpha.reshape([b, s, n]))
    }

    /// SOLV's `get_rel_grid`: each slot's attention-weighted position and spread over the kept
    /// tokens, then every grid position relative to them, through `s_bind.h`: (B, S, N, D_slot).
    fn relative_grid(&self, attn: Tensor<3>, token_indices: Option<Tensor<2, Int>>) -> Tensor<4> {
        let [b, s, n_kept] = attn.dims();
        let grid = self.s_bind.token_grid(b, token_indices).expand([b, s, n_kept, 2]);
        let a = attn.unsqueeze_dim::<4>(2); // (B, S, 1, N')
        let (s_p, s_s) = position_and_spread(a, grid);
        let rel = relative(self.s_bind.full_grid(), s_p, s_s); // (B, S, N, 2)
        self.s_bind.h.forward(rel)
    }
}

/// SOLV's loss: mean squared error between reconstruction and the middle frame's features.
pub fn reconstruction_loss(reconstruction: Tensor<3>, target: Tensor<3>) -> Tensor<1> {
    (reconstruction - target).powi_scalar(2).mean()
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn single_frame_segmentation_is_solvs_forward_on_a_window_without_neighbours() {
        let device = burn::tensor::Device::flex();
        let c = SlotConfig { num_slots: 4, slot_dim: 16, iters: 2, grid: (3, 4), input_dim: 8, context_frames: 1, decoder_hidden: 16, target_dim: 8, background_layer: false, segmentation: Default::default(), pixels: Default::default(), seeded_starts: false };
        let model = Solv::load(&mut ParamLoader::random(3, &device), &c);
        let (b, n, f) = (2, c.tokens(), c.window());
        // Windows of 3 frames whose outer frames are missing (zero features, masked).
        let frames = Tensor::<3>::random([b, n, c.input_dim], Distribution::Normal(0.0, 1.0), &device);
        let zeros = Tensor::<3>::zeros([b, n, c.input_dim], &device);
        let windows = Tensor::stack::<4>(vec![zeros.clone(), frames.clone(), zeros], 1).reshape([b * f, n, c.input_dim]);
        let all: Vec<i64> = (0..b * f).flat_map(|_| 0..n as i64).collect();
        let indices = Tensor::<2, Int>::from_data(TensorData::new(all, [b * f, n]), &device);
        let present = Tensor::<2, Bool>::from_data(TensorData::new(vec![false, true, false, false, true, false], [b, f]), &device);
        let full = model.forward(windows, indices, present, &MergeMode::Off, None);

        let spatial = model.s_bind.forward(frames, None);
        let identity: Vec<Vec<usize>> = vec![(0..c.num_slots).collect(); b];
        let masks = model.segment_frames(spatial.slots.clone(), spatial.attn.clone(), &identity, c.num_slots);
        let diff = (masks - full.masks.clone()).abs().max().into_scalar::<f32>();
        assert!(diff < 1e-5, "unmerged: {diff}");

        // Merged into 2 clusters: per token, the masks still sum to 1 over the clusters.
        let pairs = vec![vec![0, 1, 0, 1], vec![1, 1, 0, 0]];
        let merged = model.segment_frames(spatial.slots, spatial.attn, &pairs, 2);
        assert_eq!(merged.dims(), [b, 2, n]);
        let off = (merged.sum_dim(1) - 1.0).abs().max().into_scalar::<f32>();
        assert!(off < 1e-5, "{off}");
    }

    #[test]
    fn the_background_layer_competes_with_the_slots_and_paints_the_background() {
        let device = burn::tensor::Device::flex();
        let c = SlotConfig { num_slots: 3, slot_dim: 16, iters: 2, grid: (3, 4), input_dim: 8, context_frames: 0, decoder_hidden: 16, target_dim: 6, background_layer: true, segmentation: Default::default(), pixels: Default::default(), seeded_starts: false };
        let mut l = ParamLoader::random(4, &device);
        let dict = crate::weights::export_state_dict(&Solv::load(&mut l, &c), l.records());
        assert_eq!(dict.get("dec.background_logit").map(|t| t.shape.clone()), Some(vec![1, c.tokens()]));
        let with_logit = |v: f32| {
            let mut d = dict.clone();
            d.tensors.get_mut("dec.background_logit").unwrap().data = asolv_formats::HostData::F32(vec![v; c.tokens()]);
            Solv::from_state_dict(&d, &c, &device).unwrap()
        };
        let (b, n) = (2, c.tokens());
        let features = Tensor::<3>::random([b, n, c.input_dim], Distribution::Normal(0.0, 1.0), &device);
        let all: Vec<i64> = (0..b).flat_map(|_| 0..n as i64).collect();
        let indices = Tensor::<2, Int>::from_data(TensorData::new(all, [b, n]), &device);
        let present = Tensor::<2, Bool>::from_data(TensorData::new(vec![true; b], [b, 1]), &device);
        let painted = Tensor::<3>::random([1, n, c.target_dim], Distribution::Normal(0.0, 1.0), &device);
        let run = |model: &Solv, background: Option<Tensor<3>>| model.forward(features.clone(), indices.clone(), present.clone(), &MergeMode::Off, background);
        let max_abs = |t: Tensor<3>| t.abs().max().into_scalar::<f32>();

        // A dominant background layer paints every token and leaves the slots no weight.
        let out = run(&with_logit(40.0), Some(painted.clone()));
        assert!(max_abs(out.reconstruction - painted.clone().expand([b, n, c.target_dim])) < 1e-5);
        assert!(max_abs(out.masks) < 1e-6);

        // A vanishing one is SOLV's decoder: the model without the layer, to the last digit.
        let mut plain = dict.clone();
        plain.tensors.remove("dec.background_logit");
        let plain = Solv::from_state_dict(&plain, &SlotConfig { background_layer: false, ..c }, &device).unwrap();
        let (a, z) = (run(&with_logit(-200.0), Some(painted.clone())), run(&plain, None));
        assert!(max_abs(a.reconstruction - z.reconstruction) < 1e-6);
        assert!(max_abs(a.masks - z.masks.clone()) < 1e-6);

        // In between, the slots share what the background leaves them in SOLV's proportions,
        // and what it paints is mixed in by its weight.
        let even = with_logit(0.0);
        let (with, without) = (run(&even, Some(painted.clone())), run(&even, None));
        let slot_share = with.masks.clone().sum_dim(1); // (B, 1, N)
        let (lo, hi) = (slot_share.clone().min().into_scalar::<f32>(), slot_share.clone().max().into_scalar::<f32>());
        assert!(lo > 0.0 && hi < 1.0, "slots' share {lo}..{hi}");
        let renormalised = with.masks.clone() / slot_share.clone();
        assert!(max_abs(renormalised - z.masks) < 1e-5);
        let background_share = (slot_share.neg() + 1.0).reshape([b, n, 1]);
        let mixed = without.reconstruction + background_share * painted.expand([b, n, c.target_dim]);
        assert!(max_abs(with.reconstruction - mixed) < 1e-5);
    }
}
