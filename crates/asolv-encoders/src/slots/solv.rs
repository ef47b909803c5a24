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

    /// From a SOLV checkpoint's state dict (`module.`-prefixed keys are accepted).
    pub fn from_state_dict(dict: &StateDict, c: &SlotConfig, device: &burn::tensor::Device) -> Result<Self, LoadError> {
        let dict = dict.clone().strip_prefix("module.");
        let mut l = ParamLoader::from_dict(&dict, device);
        let model = Self::load(&mut l, c);
        l.finish().map(|_| model)
    }

    /// features: (B*F, N', D_in) backbone tokens of B windows of F frames, frame-major;
    /// token_indices: (B*F, N') grid positions of those tokens; present: (B, F) real frames.
    pub fn forward(
        &self,
        features: Tensor<3>,
        token_indices: Tensor<2, Int>,
        present: Tensor<2, Bool>,
        merge_mode: &MergeMode,
    ) -> SolvOutput {
        let device = features.device();
        let [bf, n_kept, _] = features.dims();
        let [b, f] = present.dims();
        assert_eq!(b * f, bf, "features hold B*F frames");
        let s = self.num_slots;

        let spatial = self.s_bind.forward(features, Some(token_indices.clone()));
        let spatial_attn_mid = spatial.attn.reshape([b, f, s, n_kept]).narrow(1, self.context, 1).reshape([b, s, n_kept]);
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
        let first_rows = token_indices.narrow(0, 0, b);
        let rel = self.relative_grid(attn, first_rows); // (B, S, N, D_slot)
        let n = rel.dims()[2];
        let d = rel.dims()[3];
        let slot_maps = slots.clone().unsqueeze_dim::<4>(2) + self.pos_dec.val().unsqueeze::<4>() + rel;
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
        let alpha = softmax(logits.mask_fill(unused, f32::NEG_INFINITY), 1);
        let reconstruction = (channels * alpha.clone()).sum_dim(1).reshape([b, n, d_in]);
        SolvOutput {
            spatial_slots: spatial.slots,
            spatial_attn_mid,
            temporal_slot_mid: temporal,
            merged_slots: slots,
            slot_nums,
            reconstruction,
            masks: alpha.reshape([b, s, n]),
        }
    }

    /// SOLV's `get_rel_grid`: each slot's attention-weighted position and spread over the kept
    /// tokens, then every grid position relative to them, through `s_bind.h`: (B, S, N, D_slot).
    fn relative_grid(&self, attn: Tensor<3>, token_indices: Tensor<2, Int>) -> Tensor<4> {
        let [b, s, n_kept] = attn.dims();
        let grid = self.s_bind.token_grid(b, Some(token_indices)).expand([b, s, n_kept, 2]);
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
