//! Multi-head attention on a fused q|k|v projection, the layout of both DINOv2's `attn.qkv`
//! and PyTorch's `in_proj_weight`.

use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{Bool, Tensor};

/// qkv: (B, T, 3D) -> (B, T, D), softmax(q kᵀ / sqrt(D/heads)) v per head.
/// mask: (B, heads, T, T), true where a key must be ignored.
/// Inference without a mask takes asolv's own kernel; the rest burn's attention.
pub fn fused_qkv_attention(qkv: Tensor<3>, heads: usize, mask: Option<Tensor<4, Bool>>) -> Tensor<3> {
    if mask.is_some() {
        return fused_qkv_attention_burn(qkv, heads, mask);
    }
    crate::kernels::fused_qkv_attention(qkv, heads).unwrap_or_else(|qkv| fused_qkv_attention_burn(qkv, heads, None))
}

/// [`fused_qkv_attention`] through burn's ops (differentiable, masks).
pub(crate) fn fused_qkv_attention_burn(qkv: Tensor<3>, heads: usize, mask: Option<Tensor<4, Bool>>) -> Tensor<3> {
    let [b, t, d3] = qkv.dims();
    let d = d3 / 3;
    let qkv = qkv.reshape([b, t, 3, heads, d / heads]).permute([2, 0, 3, 1, 4]); // (3, B, H, T, hd)
    let mut parts = qkv.chunk(3, 0).into_iter().map(|p| p.squeeze_dim::<4>(0));
    let (q, k, v) = (parts.next().unwrap(), parts.next().unwrap(), parts.next().unwrap());
    let o = attention(q, k, v, mask, None, AttentionModuleOptions::default()); // (B, H, T, hd)
    o.swap_dims(1, 2).reshape([b, t, d])
}
