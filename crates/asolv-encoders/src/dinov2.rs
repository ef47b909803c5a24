//! DINOv2 vision transformer (facebookresearch/dinov2 `DinoVisionTransformer`), loaded by the
//! official parameter names (`dinov2_vitb14_pretrain.pth`) or the Hugging Face names.
//!
//! SOLV uses the last block's output *without* the final `norm` (patch tokens only); the DINOv2
//! baseline encoder uses the CLS token after `norm`. Both come from [`DinoV2::forward`].

use asolv_formats::{HostTensor, StateDict};
use burn::module::{Module, Param};
use burn::nn::{LayerNorm, Linear};
use burn::tensor::{Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::kernels::{linear, linear_gelu, linear_residual, qkv_attention};
use crate::resample::bicubic_matrix;
use crate::weights::{Init, ParamLoader};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DinoV2Config {
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_ratio: usize,
    pub patch_size: usize,
    /// Side of the square grid the position embedding is stored for (518 / 14 = 37).
    pub pos_grid: usize,
    /// DINOv2's `interpolate_offset`: scale factors are `(h + offset) / pos_grid`.
    pub interpolate_offset: f64,
    pub layernorm_eps: f64,
}

impl DinoV2Config {
    /// Floating-point operations of the matrix products of a forward over `batch` images of
    /// `height` x `width` (multiples of the patch): per block 24 N D^2 (qkv 6, projection 2,
    /// MLP 16 at ratio 4) + 4 N^2 D (scores and values), N tokens with the class token, and the
    /// patch embedding 2 P (3 p^2) D. 175 GFLOP a frame for ViT-B/14 at 336x504.
    pub fn forward_flops(&self, batch: usize, height: usize, width: usize) -> u64 {
        let patches = ((height / self.patch_size) * (width / self.patch_size)) as u64;
        let (n, d, p) = (patches + 1, self.embed_dim as u64, self.patch_size as u64);
        let block = 2 * n * d * (3 * d + d + 2 * self.mlp_ratio as u64 * d) + 4 * n * n * d;
        batch as u64 * (self.depth as u64 * block + 2 * patches * 3 * p * p * d)
    }

    /// ViT-B/14 (`dinov2_vitb14`): SOLV's backbone.
    pub fn vit_b14() -> Self {
        Self { embed_dim: 768, depth: 12, num_heads: 12, ..Self::vit_s14() }
    }

    /// ViT-S/14 (`dinov2_vits14`): CPU-sized.
    pub fn vit_s14() -> Self {
        Self {
            embed_dim: 384,
            depth: 12,
            num_heads: 6,
            mlp_ratio: 4,
            patch_size: 14,
            pos_grid: 37,
            interpolate_offset: 0.1,
            layernorm_eps: 1e-6,
        }
    }

    /// A 4-block, 192-wide ViT/14: not a DINOv2 release, small enough for demos and tests on two
    /// CPU cores (with random or self-trained weights).
    pub fn vit_demo() -> Self {
        Self { embed_dim: 192, depth: 4, num_heads: 3, ..Self::vit_s14() }
    }

    /// Sizes read off an official-names state dict: width from `cls_token`, depth from the
    /// block count, patch from the convolution, 64-wide heads (every DINOv2 ViT).
    pub fn infer(dict: &StateDict) -> Result<Self, String> {
        let shape = |k: &str| dict.get(k).map(|t| t.shape.clone()).ok_or(format!("no {k}: not a DINOv2 state dict"));
        let cls = shape("cls_token")?;
        let conv = shape("patch_embed.proj.weight")?;
        let pos = shape("pos_embed")?;
        let (Some(&embed_dim), &[_, _, patch, _]) = (cls.last(), &conv[..]) else {
            return Err(format!("unexpected cls_token {cls:?} / patch_embed.proj.weight {conv:?} shapes"));
        };
        let depth = (0..).take_while(|i| dict.get(&format!("blocks.{i}.norm1.weight")).is_some()).count();
        let grid = ((pos.get(1).copied().unwrap_or(1).saturating_sub(1)) as f64).sqrt() as usize;
        let hidden = dict.get("blocks.0.mlp.fc1.weight").map(|t| t.shape[0]).unwrap_or(4 * embed_dim);
        if depth == 0 {
            return Err("no blocks.0.norm1.weight: a DINOv2 ViT has at least one block".into());
        }
        if !embed_dim.is_multiple_of(64) {
            return Err(format!(
                "width {embed_dim} is not a multiple of 64: every DINOv2 release has 64-wide attention heads, so the heads are \
                 read off the width; a ViT with other heads needs its sizes as `backbone_config` metadata, as asolv's own files carry"
            ));
        }
        if !hidden.is_multiple_of(embed_dim) {
            return Err(format!("MLP width {hidden} (blocks.0.mlp.fc1.weight) is not a multiple of the width {embed_dim}"));
        }
        Ok(DinoV2Config {
            embed_dim,
            depth,
            num_heads: embed_dim / 64,
            mlp_ratio: hidden / embed_dim,
            patch_size: patch,
            pos_grid: grid,
            ..Self::vit_s14()
        })
    }

    /// The configuration of a weight file: asolv's own files carry it as `backbone_config`
    /// metadata; official ones are read off the tensors ([`Self::infer`]).
    pub fn of(dict: &StateDict) -> Result<Self, String> {
        match dict.info.get("backbone_config") {
            Some(v) => serde_json::from_value(v.clone()).map_err(|e| format!("backbone_config metadata: {e}")),
            None => Self::infer(dict),
        }
    }

    pub fn named(name: &str) -> Option<Self> {
        match name {
            "vits14" | "dinov2_vits14" => Some(Self::vit_s14()),
            "vitb14" | "dinov2_vitb14" => Some(Self::vit_b14()),
            "demo" => Some(Self::vit_demo()),
            _ => None,
        }
    }
}

#[derive(Module, Debug)]
pub struct Block {
    norm1: LayerNorm,
    qkv: Linear,
    proj: Linear,
    ls1: Param<Tensor<1>>,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    ls2: Param<Tensor<1>>,
    num_heads: usize,
}

impl Block {
    fn load(l: &mut ParamLoader, c: &DinoV2Config) -> Self {
        let d = c.embed_dim;
        let hidden = d * c.mlp_ratio;
        Block {
            norm1: l.layer_norm("norm1", d, c.layernorm_eps),
            qkv: l.linear("attn.qkv", d, 3 * d, true),
            proj: l.linear("attn.proj", d, d, true),
            ls1: l.param("ls1.gamma", [d], Init::Const(1e-5)),
            norm2: l.layer_norm("norm2", d, c.layernorm_eps),
            fc1: l.linear("mlp.fc1", d, hidden, true),
            fc2: l.linear("mlp.fc2", hidden, d, true),
            ls2: l.param("ls2.gamma", [d], Init::Const(1e-5)),
            num_heads: c.num_heads,
        }
    }

    /// x: (B, T, D) -> (B, T, D)
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let heads = qkv_attention(&self.qkv, self.norm1.forward(x.clone()), self.num_heads);
        let x = linear_residual(&self.proj, heads, x, Some(self.ls1.val()));
        let hidden = linear_gelu(&self.fc1, self.norm2.forward(x.clone()));
        linear_residual(&self.fc2, hidden, x, Some(self.ls2.val()))
    }
}

#[derive(Module, Debug)]
pub struct DinoV2 {
    cls_token: Param<Tensor<3>>,
    pos_embed: Param<Tensor<3>>,
    /// The patch-embedding convolution as a matmul over flattened (3, p, p) patches.
    patch_proj: Linear,
    blocks: Vec<Block>,
    norm: LayerNorm,
    embed_dim: usize,
    patch_size: usize,
    pos_grid: usize,
    interpolate_offset: f64,
}

/// Outputs of one backbone pass.
pub struct DinoOutput {
    /// Patch tokens after the last block, before the final norm: SOLV's features, (B, N, D).
    pub patch_prenorm: Tensor<3>,
    /// Final-norm CLS token (`x_norm_clstoken`), (B, D).
    pub cls_postnorm: Tensor<2>,
    /// Final-norm patch tokens (`x_norm_patchtokens`), (B, N, D).
    pub patch_postnorm: Tensor<3>,
}

impl DinoV2 {
    /// Builds the model from a loader; names are the official ones (`blocks.0.attn.qkv.weight`).
    pub fn load(l: &mut ParamLoader, c: &DinoV2Config) -> Self {
        let d = c.embed_dim;
        let p = c.patch_size;
        let n_pos = c.pos_grid * c.pos_grid + 1;
        // The patch convolution (D, 3, p, p) is a linear map of flattened (3*p*p) patches.
        let mut patch_proj = l.linear_stored("patch_embed.proj.weight", &[d, 3, p, p], None, 3 * p * p, d);
        patch_proj.bias = Some(l.param("patch_embed.proj.bias", [d], Init::Zeros));
        // Present in every DINOv2 checkpoint, used only for masked-image training.
        l.ignore("mask_token");
        DinoV2 {
            cls_token: l.param("cls_token", [1, 1, d], Init::Normal(1e-6)),
            pos_embed: l.param("pos_embed", [1, n_pos, d], Init::Normal(0.02)),
            patch_proj,
            blocks: (0..c.depth).map(|i| l.scope(format!("blocks.{i}"), |l| Block::load(l, c))).collect(),
            norm: l.layer_norm("norm", d, c.layernorm_eps),
            embed_dim: d,
            patch_size: p,
            pos_grid: c.pos_grid,
            interpolate_offset: c.interpolate_offset,
        }
    }

    /// The position embedding set to zero and frozen: tokens then carry their content only, and
    /// positions reach the slot model through its own grid (asolv's from-scratch default).
    pub fn without_position_embedding(mut self) -> Self {
        let zeros = self.pos_embed.val().zeros_like();
        self.pos_embed = Param::initialized(self.pos_embed.id, zeros).set_require_grad(false);
        self
    }

    pub fn patch_size(&self) -> usize {
        self.patch_size
    }

    pub fn embed_dim(&self) -> usize {
        self.embed_dim
    }

    /// DINOv2's `interpolate_pos_encoding`: the stored 37x37 grid resized bicubically to the
    /// token grid (h, w) with scale factors `(h + 0.1)/37, (w + 0.1)/37`; used as stored when
    /// the input is the training size. Returns (1, 1 + h*w, D).
    fn position_embedding(&self, h: usize, w: usize) -> Tensor<3> {
        let m = self.pos_grid;
        let d = self.embed_dim;
        let pos = self.pos_embed.val();
        if h * w == m * m && h == w {
            return pos;
        }
        let device = pos.device();
        let cls = pos.clone().narrow(1, 0, 1);
        let grid = pos.narrow(1, 1, m * m).reshape([m, m * d]); // rows of the 37x37 grid
        let matrix = |out: usize| {
            let s = (out as f64 + self.interpolate_offset) / m as f64;
            let v = bicubic_matrix(m, out, (self.interpolate_offset != 0.0).then_some(s));
            Tensor::<2>::from_data(TensorData::new(v, [out, m]), &device)
        };
        let rows = matrix(h).matmul(grid).reshape([h, m, d]).swap_dims(0, 1).reshape([m, h * d]);
        let both = matrix(w).matmul(rows).reshape([w, h, d]).swap_dims(0, 1); // (h, w, D)
        Tensor::cat(vec![cls, both.reshape([1, h * w, d])], 1)
    }

    /// Tokens after the last block, before the final norm: (B, 1 + N', D), CLS first.
    ///
    /// images: (B, 3, H, W), normalised, H and W multiples of the patch size.
    /// keep: optional (B, N') sorted patch indices kept before the blocks (SOLV's token drop).
    pub fn tokens(&self, images: Tensor<4>, keep: Option<Tensor<2, Int>>) -> Tensor<3> {
        let [b, _, hh, ww] = images.dims();
        let p = self.patch_size;
        let (h, w) = (hh / p, ww / p);
        let d = self.embed_dim;
        let x = linear(&self.patch_proj, patchify(images, p));
        let x = Tensor::cat(vec![self.cls_token.val().expand([b, 1, d]), x], 1) + self.position_embedding(h, w);
        let mut x = match keep {
            None => x,
            Some(idx) => {
                let n_keep = idx.dims()[1];
                let cls = x.clone().narrow(1, 0, 1);
                let patches = x.narrow(1, 1, h * w);
                let idx = idx.unsqueeze_dim::<3>(2).expand([b, n_keep, d]);
                Tensor::cat(vec![cls, patches.gather(1, idx)], 1)
            }
        };
        for block in &self.blocks {
            x = block.forward(x);
        }
        x
    }

    /// The full forward pass: pre-norm patch features and post-norm CLS/patch tokens.
    pub fn forward(&self, images: Tensor<4>) -> DinoOutput {
        let x = self.tokens(images, None);
        let [b, t, d] = x.dims();
        let patch_prenorm = x.clone().narrow(1, 1, t - 1);
        let normed = self.norm.forward(x);
        DinoOutput {
            patch_prenorm,
            cls_postnorm: normed.clone().narrow(1, 0, 1).reshape([b, d]),
            patch_postnorm: normed.narrow(1, 1, t - 1),
        }
    }
}

/// Images (B, C, H, W) -> their p x p patches in row-major grid order, each flattened as the
/// patch convolution sees it (channel, row, column): (B, H/p * W/p, C*p*p).
pub fn patchify(images: Tensor<4>, p: usize) -> Tensor<3> {
    let [b, c, hh, ww] = images.dims();
    let (h, w) = (hh / p, ww / p);
    images.reshape([b, c, h, p, w, p]).permute([0, 2, 4, 1, 3, 5]).reshape([b, h * w, c * p * p])
}

/// Renames a Hugging Face `facebook/dinov2-*` state dict (`embeddings.*`, `encoder.layer.*`,
/// separate query/key/value) to the official names, fusing q, k, v into `attn.qkv`.
/// Dicts already in the official layout are returned unchanged.
pub fn from_hf_names(dict: StateDict) -> StateDict {
    let dict = if dict.get("dinov2.embeddings.cls_token").is_some() { dict.strip_prefix("dinov2.") } else { dict };
    if dict.get("embeddings.cls_token").is_none() {
        return dict;
    }
    let mut out = StateDict { tensors: Default::default(), info: dict.info.clone() };
    let mut qkv: std::collections::BTreeMap<(usize, &'static str), [Option<HostTensor>; 3]> = Default::default();
    for (name, t) in dict.tensors {
        let renamed = match name.as_str() {
            "embeddings.cls_token" => "cls_token".to_string(),
            "embeddings.mask_token" => "mask_token".to_string(),
            "embeddings.position_embeddings" => "pos_embed".to_string(),
            "embeddings.patch_embeddings.projection.weight" => "patch_embed.proj.weight".to_string(),
            "embeddings.patch_embeddings.projection.bias" => "patch_embed.proj.bias".to_string(),
            "layernorm.weight" => "norm.weight".to_string(),
            "layernorm.bias" => "norm.bias".to_string(),
            other => match other.strip_prefix("encoder.layer.").and_then(|r| r.split_once('.')) {
                Some((i, rest)) if i.parse::<usize>().is_ok() => {
                    let i: usize = i.parse().unwrap();
                    let qkv_part = |p: &str| ["query", "key", "value"].iter().position(|q| *q == p);
                    if let Some((part, kind)) = rest.strip_prefix("attention.attention.").and_then(|r| r.split_once('.')) {
                        if let (Some(slot), Some(kind)) = (qkv_part(part), ["weight", "bias"].into_iter().find(|k| *k == kind)) {
                            qkv.entry((i, kind)).or_default()[slot] = Some(t);
                            continue;
                        }
                    }
                    let rest = match rest {
                        "attention.output.dense.weight" => "attn.proj.weight",
                        "attention.output.dense.bias" => "attn.proj.bias",
                        "layer_scale1.lambda1" => "ls1.gamma",
                        "layer_scale2.lambda1" => "ls2.gamma",
                        r => r, // norm1.*, norm2.*, mlp.fc1.*, mlp.fc2.* keep their names
                    };
                    format!("blocks.{i}.{rest}")
                }
                _ => other.to_string(),
            },
        };
        out.insert(renamed, t);
    }
    for ((i, kind), parts) in qkv {
        let name = format!("blocks.{i}.attn.qkv.{kind}");
        match parts {
            [Some(q), Some(k), Some(v)] if q.shape == k.shape && k.shape == v.shape => {
                let mut shape = q.shape.clone();
                shape[0] *= 3;
                let data = [q, k, v].iter().flat_map(|t| t.to_f32_vec()).collect();
                out.insert(name, HostTensor::f32(shape, data));
            }
            // Incomplete or inconsistent q/k/v: keep the pieces so the loader reports them.
            parts => {
                for (p, t) in ["query", "key", "value"].iter().zip(parts) {
                    if let Some(t) = t {
                        out.insert(format!("encoder.layer.{i}.attention.attention.{p}.{kind}"), t);
                    }
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::expected_params;

    /// The official dict of a tiny ViT, renamed the Hugging Face way by hand.
    fn official_and_hf() -> (StateDict, StateDict) {
        let c = DinoV2Config { embed_dim: 64, depth: 2, num_heads: 1, ..DinoV2Config::vit_s14() };
        let mut official = StateDict::default();
        for (i, (name, shape)) in expected_params(|l| {
            DinoV2::load(l, &c);
        })
        .into_iter()
        .enumerate()
        {
            let n: usize = shape.iter().product();
            official.insert(name, HostTensor::f32(shape, (0..n).map(|j| (i * 1000 + j) as f32).collect()));
        }
        official.insert("mask_token", HostTensor::f32(vec![1, 64], vec![0.5; 64]));
        let mut hf = StateDict::default();
        for (name, t) in &official.tensors {
            let hf_name = match name.as_str() {
                "cls_token" => "embeddings.cls_token".to_string(),
                "mask_token" => "embeddings.mask_token".to_string(),
                "pos_embed" => "embeddings.position_embeddings".to_string(),
                "patch_embed.proj.weight" => "embeddings.patch_embeddings.projection.weight".to_string(),
                "patch_embed.proj.bias" => "embeddings.patch_embeddings.projection.bias".to_string(),
                "norm.weight" => "layernorm.weight".to_string(),
                "norm.bias" => "layernorm.bias".to_string(),
                other => {
                    let (i, rest) = other.strip_prefix("blocks.").unwrap().split_once('.').unwrap();
                    if let Some(kind) = rest.strip_prefix("attn.qkv.") {
                        let rows = t.shape[0] / 3;
                        let per = t.numel() / 3;
                        for (j, part) in ["query", "key", "value"].iter().enumerate() {
                            let mut shape = t.shape.clone();
                            shape[0] = rows;
                            let data = t.to_f32_vec()[j * per..(j + 1) * per].to_vec();
                            hf.insert(format!("encoder.layer.{i}.attention.attention.{part}.{kind}"), HostTensor::f32(shape, data));
                        }
                        continue;
                    }
                    let rest = match rest {
                        "attn.proj.weight" => "attention.output.dense.weight",
                        "attn.proj.bias" => "attention.output.dense.bias",
                        "ls1.gamma" => "layer_scale1.lambda1",
                        "ls2.gamma" => "layer_scale2.lambda1",
                        r => r,
                    };
                    format!("encoder.layer.{i}.{rest}")
                }
            };
            hf.insert(hf_name, t.clone());
        }
        (official, hf)
    }

    #[test]
    fn hugging_face_names_map_to_official_ones_with_fused_qkv() {
        let (official, hf) = official_and_hf();
        let mapped = from_hf_names(hf.clone());
        assert_eq!(mapped.tensors, official.tensors);
        // With Dinov2Model's optional `dinov2.` prefix too.
        let prefixed = StateDict {
            tensors: hf.tensors.into_iter().map(|(k, v)| (format!("dinov2.{k}"), v)).collect(),
            info: Default::default(),
        };
        assert_eq!(from_hf_names(prefixed).tensors, official.tensors);
        // Official dicts pass through untouched.
        assert_eq!(from_hf_names(official.clone()).tensors, official.tensors);
    }

    #[test]
    fn config_is_inferred_from_official_weights() {
        let (official, _) = official_and_hf();
        let c = DinoV2Config::infer(&official).unwrap();
        assert_eq!((c.embed_dim, c.depth, c.num_heads, c.patch_size, c.pos_grid, c.mlp_ratio), (64, 2, 1, 14, 37, 4));
        assert!(DinoV2Config::infer(&StateDict::default()).is_err());
    }
}
