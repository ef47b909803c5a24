//! The paper's object-centric head: the spatial binder's slots merged to K, and per merged slot a
//! "what" vector (the slot, 128) and a "where" vector (its attention mask on a 10x10 grid,
//! softmax-normalised, 100) -> K * 228 floats (912 for K = 4).

use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::resample::bilinear_matrix;
use crate::slots::merger::{complete_linkage, labels_k, merge, slot_vectors};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HeadConfig {
    /// Merged slots K (paper: 4; ablations 6 and 8).
    pub k: usize,
    /// Side of the "where" grid (10 -> 100 cells).
    pub where_grid: usize,
    /// Softmax temperature on the resized mask; None = N tokens, so uniform attention gives
    /// logits of 1.
    pub where_scale: Option<f32>,
    /// Ablation: drop the "where" part.
    pub what_only: bool,
}

impl Default for HeadConfig {
    fn default() -> Self {
        HeadConfig { k: 4, where_grid: 10, where_scale: None, what_only: false }
    }
}

impl HeadConfig {
    pub fn dim(&self, slot_dim: usize) -> usize {
        self.k * (slot_dim + if self.what_only { 0 } else { self.where_grid * self.where_grid })
    }
}

pub struct HeadOutput {
    /// (B, K * (D + G*G)) or (B, K * D) with `what_only`.
    pub representation: Tensor<2>,
    /// Merged attention over tokens: (B, K, N), rows sum to 1.
    pub masks: Tensor<3>,
    /// Cluster of each original slot, per sample.
    pub labels: Vec<Vec<usize>>,
}

/// slots: (B, S, D); attn: (B, S, N) token-normalised, N = grid.0 * grid.1 row-major.
pub fn what_where(slots: Tensor<3>, attn: Tensor<3>, grid: (usize, usize), c: &HeadConfig, device: &Device) -> HeadOutput {
    let [b, s, d] = slots.dims();
    let n = attn.dims()[2];
    let k = c.k.min(s);
    let labels: Vec<Vec<usize>> = slot_vectors(&slots).iter().map(|v| labels_k(&complete_linkage(v), s, k)).collect();
    let m = merge(slots, attn, &labels, k, device);
    if c.what_only {
        return HeadOutput { representation: m.slots.reshape([b, k * d]), masks: m.attn, labels };
    }
    let g = c.where_grid;
    let (h, w) = grid;
    let scale = c.where_scale.unwrap_or(n as f32);
    let wx = Tensor::<2>::from_data(TensorData::new(bilinear_matrix(w, g), [g, w]), device).transpose(); // (w, g)
    let wy = Tensor::<2>::from_data(TensorData::new(bilinear_matrix(h, g), [g, h]), device).transpose(); // (h, g)
    let cols = m.attn.clone().reshape([b * k * h, w]).matmul(wx).reshape([b * k, h, g]);
    let small = cols.swap_dims(1, 2).reshape([b * k * g, h]).matmul(wy).reshape([b * k, g, g]).swap_dims(1, 2);
    let where_ = softmax(small.reshape([b, k, g * g]) * scale, 2);
    let representation = Tensor::cat(vec![m.slots, where_], 2).reshape([b, k * (d + g * g)]);
    HeadOutput { representation, masks: m.attn, labels }
}
