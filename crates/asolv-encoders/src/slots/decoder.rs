//! SOLV's spatial-broadcast MLP decoder: each slot, broadcast to every token position and given
//! a learned position code plus its relative-grid code, is decoded to backbone features and an
//! alpha logit; alphas are normalised over slots and mix the features. asolv's from-scratch
//! default adds a background layer behind the slots (see [`Decoder::background_logit`]).

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::activation::relu;
use burn::tensor::Tensor;

use super::SlotConfig;
use crate::weights::{Init, ParamLoader};

#[derive(Module, Debug)]
pub struct Decoder {
    layers: Vec<Linear>,
    /// `dec.background_logit` (1, N), only with [`SlotConfig::background_layer`]: per token, the
    /// alpha logit of a layer that competes with the slots in the alpha softmax and paints a
    /// fixed background (the training videos' median frame). Under a fixed camera the static
    /// scene is then explained without any slot, so slots gain nothing by tiling it and are
    /// left to what moves or differs between videos. Not in SOLV.
    pub background_logit: Option<Param<Tensor<2>>>,
}

impl Decoder {
    /// Loads `layer1..layer5` (SOLV's `dec.*`): slot_dim -> hidden x4 -> target_dim + 1.
    pub fn load(l: &mut ParamLoader, c: &SlotConfig) -> Self {
        let h = c.decoder_hidden;
        let dims = [(c.slot_dim, h), (h, h), (h, h), (h, h), (h, c.target_dim + 1)];
        Decoder {
            layers: dims
                .iter()
                .enumerate()
                .map(|(i, &(a, b))| l.linear(&format!("layer{}", i + 1), a, b, true))
                .collect(),
            background_logit: c.background_layer.then(|| l.param("background_logit", [1, c.tokens()], Init::Zeros)),
        }
    }

    /// slot_maps: (B*S, N, D_slot) -> (B*S, N, D_target + 1)
    pub fn forward(&self, slot_maps: Tensor<3>) -> Tensor<3> {
        let last = self.layers.len() - 1;
        self.layers.iter().enumerate().fold(slot_maps, |x, (i, layer)| {
            let y = layer.forward(x);
            if i < last { relu(y) } else { y }
        })
    }
}
