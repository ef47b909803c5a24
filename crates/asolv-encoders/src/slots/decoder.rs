//! SOLV's spatial-broadcast MLP decoder: each slot, broadcast to every token position and given
//! a learned position code plus its relative-grid code, is decoded to backbone features and an
//! alpha logit; alphas are normalised over slots and mix the features.

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::activation::relu;
use burn::tensor::Tensor;

use super::SlotConfig;
use crate::weights::ParamLoader;

#[derive(Module, Debug)]
pub struct Decoder {
    layers: Vec<Linear>,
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
