//! SOLV's temporal binder: a 3-layer post-norm Transformer encoder (PyTorch's
//! `nn.TransformerEncoderLayer(128, 8, 512)`, ReLU, dropout 0.1) over each slot's window of
//! frames, with a learned temporal position embedding and a key padding mask for missing frames.

use burn::module::{Module, Param};
use burn::nn::{Dropout, DropoutConfig, LayerNorm, Linear};
use burn::tensor::activation::relu;
use burn::tensor::{Bool, Tensor};

use super::SlotConfig;
use crate::attention::fused_qkv_attention;
use crate::weights::{Init, ParamLoader};

const HEADS: usize = 8;
const LAYERS: usize = 3;

#[derive(Module, Debug)]
pub struct EncoderLayer {
    in_proj: Linear,
    out_proj: Linear,
    linear1: Linear,
    linear2: Linear,
    norm1: LayerNorm,
    norm2: LayerNorm,
    dropout: Dropout,
}

impl EncoderLayer {
    fn load(l: &mut ParamLoader, d: usize) -> Self {
        EncoderLayer {
            in_proj: l.linear_from("self_attn.in_proj_weight", Some("self_attn.in_proj_bias"), d, 3 * d),
            out_proj: l.linear("self_attn.out_proj", d, d, true),
            linear1: l.linear("linear1", d, 4 * d, true),
            linear2: l.linear("linear2", 4 * d, d, true),
            norm1: l.layer_norm("norm1", d, 1e-5),
            norm2: l.layer_norm("norm2", d, 1e-5),
            dropout: DropoutConfig::new(0.1).init(),
        }
    }

    /// x: (B', F, D); padded: (B', HEADS, F, F), true where the key frame is missing.
    fn forward(&self, x: Tensor<3>, padded: Tensor<4, Bool>) -> Tensor<3> {
        let a = fused_qkv_attention(self.in_proj.forward(x.clone()), HEADS, Some(padded));
        let a = self.out_proj.forward(a);
        let x = self.norm1.forward(x + self.dropout.forward(a));
        let h = self.linear2.forward(self.dropout.forward(relu(self.linear1.forward(x.clone()))));
        self.norm2.forward(x + self.dropout.forward(h))
    }
}

#[derive(Module, Debug)]
pub struct TemporalBinder {
    pos_embed_temporal: Param<Tensor<4>>,
    layers: Vec<EncoderLayer>,
    context: usize,
}

impl TemporalBinder {
    /// Loads `pos_embed_temporal` and `slot_transformer.layers.{0..2}.*` (SOLV's `t_bind.*`).
    pub fn load(l: &mut ParamLoader, c: &SlotConfig) -> Self {
        let d = c.slot_dim;
        TemporalBinder {
            pos_embed_temporal: l.param("pos_embed_temporal", [1, c.window(), 1, d], Init::Normal(0.02)),
            layers: (0..LAYERS)
                .map(|i| l.scope(format!("slot_transformer.layers.{i}"), |l| EncoderLayer::load(l, d)))
                .collect(),
            context: c.context_frames,
        }
    }

    /// slots: (B*F, S, D) frame-major per sample; present: (B, F), true for real frames.
    /// Returns the middle frame's slots after the transformer: (B, S, D).
    pub fn forward(&self, slots: Tensor<3>, present: Tensor<2, Bool>) -> Tensor<3> {
        let [bf, s, d] = slots.dims();
        let f = 2 * self.context + 1;
        let b = bf / f;
        let x = slots.reshape([b, f, s, d]) + self.pos_embed_temporal.val();
        let mut x = x.swap_dims(1, 2).reshape([b * s, f, d]);
        // Key padding mask, one row per (sample, slot), broadcast over heads and queries.
        let padded = present.bool_not().unsqueeze_dim::<3>(1).expand([b, s, f]).reshape([b * s, 1, 1, f]);
        let padded = padded.expand([b * s, HEADS, f, f]);
        for layer in &self.layers {
            x = layer.forward(x, padded.clone());
        }
        x.reshape([b, s, f, d]).narrow(2, self.context, 1).reshape([b, s, d])
    }
}
