//! CLIP's image tower (OpenAI `clip/model.py` `VisionTransformer`; open_clip keeps the same
//! names), inference only, loaded by the names under `visual.`: `conv1.weight`,
//! `class_embedding`, `positional_embedding`, `ln_pre`, `transformer.resblocks.N.{ln_1,
//! attn.in_proj_weight, attn.out_proj, ln_2, mlp.c_fc, mlp.c_proj}`, `ln_post`, `proj`.

use asolv_formats::StateDict;
use burn::nn::{LayerNorm, Linear};
use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

use crate::dinov2::patchify;
use crate::kernels::{linear, linear_quick_gelu, linear_residual, qkv_attention};
use crate::weights::{Init, ParamLoader};

/// CLIP's `LayerNorm` (PyTorch's default eps).
const LN_EPS: f64 = 1e-5;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClipVisualConfig {
    pub width: usize,
    pub layers: usize,
    pub heads: usize,
    pub patch_size: usize,
    /// Side of the (square) token grid the position embedding is stored for.
    pub grid: usize,
    /// Width of the projected embedding.
    pub output_dim: usize,
}

impl ClipVisualConfig {
    /// ViT-B/32 (`ViT-B-32.pt`): 224x224 input, a 512-d embedding.
    pub fn vit_b32() -> Self {
        ClipVisualConfig { width: 768, layers: 12, heads: 12, patch_size: 32, grid: 7, output_dim: 512 }
    }

    /// Input side in pixels.
    pub fn image_size(&self) -> usize {
        self.grid * self.patch_size
    }

    /// Sizes read off a `visual.*` state dict (with the prefix removed), as OpenAI's
    /// `build_model` does: 64-wide heads.
    pub fn infer(dict: &StateDict) -> Result<Self, String> {
        let shape = |k: &str| dict.get(k).map(|t| t.shape.clone()).ok_or(format!("no visual.{k}: not a CLIP image tower"));
        let conv = shape("conv1.weight")?;
        let pos = shape("positional_embedding")?;
        let proj = shape("proj")?;
        let (&[width, 3, patch, _], &[n_pos, _], &[_, output_dim]) = (&conv[..], &pos[..], &proj[..]) else {
            return Err(format!("unexpected conv1.weight {conv:?} / positional_embedding {pos:?} / proj {proj:?} shapes"));
        };
        let grid = ((n_pos.saturating_sub(1)) as f64).sqrt() as usize;
        let layers = (0..).take_while(|i| dict.get(&format!("transformer.resblocks.{i}.ln_1.weight")).is_some()).count();
        if layers == 0 || width % 64 != 0 || grid * grid + 1 != n_pos {
            return Err(format!("cannot read a CLIP ViT from it (width {width}, {layers} blocks, {n_pos} positions)"));
        }
        Ok(ClipVisualConfig { width, layers, heads: width / 64, patch_size: patch, grid, output_dim })
    }
}

/// OpenAI's `QuickGELU`: x * sigmoid(1.702 x).
#[derive(Debug)]
struct ResidualBlock {
    ln_1: LayerNorm,
    in_proj: Linear,
    out_proj: Linear,
    ln_2: LayerNorm,
    c_fc: Linear,
    c_proj: Linear,
    heads: usize,
}

impl ResidualBlock {
    fn load(l: &mut ParamLoader, c: &ClipVisualConfig) -> Self {
        let w = c.width;
        ResidualBlock {
            ln_1: l.layer_norm("ln_1", w, LN_EPS),
            in_proj: l.linear_from("attn.in_proj_weight", Some("attn.in_proj_bias"), w, 3 * w),
            out_proj: l.linear("attn.out_proj", w, w, true),
            ln_2: l.layer_norm("ln_2", w, LN_EPS),
            c_fc: l.linear("mlp.c_fc", w, 4 * w, true),
            c_proj: l.linear("mlp.c_proj", 4 * w, w, true),
            heads: c.heads,
        }
    }

    /// (B, T, W) -> (B, T, W)
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let heads = qkv_attention(&self.in_proj, self.ln_1.forward(x.clone()), self.heads);
        let x = linear_residual(&self.out_proj, heads, x, None);
        let hidden = linear_quick_gelu(&self.c_fc, self.ln_2.forward(x.clone()));
        linear_residual(&self.c_proj, hidden, x, None)
    }
}

#[derive(Debug)]
pub struct ClipVisual {
    /// The patch convolution (no bias) as a matmul over flattened (3, p, p) patches.
    conv1: Linear,
    /// (W)
    class_embedding: Tensor<1>,
    /// (1 + grid², W)
    positional_embedding: Tensor<2>,
    ln_pre: LayerNorm,
    blocks: Vec<ResidualBlock>,
    ln_post: LayerNorm,
    /// (W, output_dim): the embedding is `ln_post(x_cls) @ proj`.
    proj: Tensor<2>,
    config: ClipVisualConfig,
}

impl ClipVisual {
    pub fn load(l: &mut ParamLoader, c: &ClipVisualConfig) -> Self {
        let (w, p) = (c.width, c.patch_size);
        // OpenAI's init: scale = width^-0.5 for the embeddings and the projection.
        let scale = (w as f32).powf(-0.5);
        let n_pos = c.grid * c.grid + 1;
        ClipVisual {
            conv1: l.linear_stored("conv1.weight", &[w, 3, p, p], None, 3 * p * p, w),
            class_embedding: l.tensor("class_embedding", [w], Init::Normal(scale)),
            positional_embedding: l.tensor("positional_embedding", [n_pos, w], Init::Normal(scale)),
            ln_pre: l.layer_norm("ln_pre", w, LN_EPS),
            blocks: (0..c.layers).map(|i| l.scope(format!("transformer.resblocks.{i}"), |l| ResidualBlock::load(l, c))).collect(),
            ln_post: l.layer_norm("ln_post", w, LN_EPS),
            proj: l.tensor("proj", [w, c.output_dim], Init::Normal(scale)),
            config: *c,
        }
    }

    pub fn config(&self) -> &ClipVisualConfig {
        &self.config
    }

    /// Normalised images (B, 3, S, S), S = grid * patch -> projected embeddings (B, output_dim).
    pub fn forward(&self, images: Tensor<4>) -> Tensor<2> {
        let b = images.dims()[0];
        let w = self.config.width;
        let x = linear(&self.conv1, patchify(images, self.config.patch_size)); // (B, grid², W)
        let cls = self.class_embedding.clone().reshape([1, 1, w]).expand([b, 1, w]);
        let x = Tensor::cat(vec![cls, x], 1) + self.positional_embedding.clone().unsqueeze::<3>();
        let mut x = self.ln_pre.forward(x);
        for block in &self.blocks {
            x = block.forward(x);
        }
        let cls = self.ln_post.forward(x.narrow(1, 0, 1)).reshape([b, w]);
        cls.matmul(self.proj.clone())
    }
}
