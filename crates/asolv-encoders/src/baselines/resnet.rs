//! torchvision's ResNet (`torchvision.models.resnet`), inference only, loaded by torchvision's
//! parameter names (`conv1.weight`, `layer1.0.bn2.running_var`, `layer2.0.downsample.0.weight`).
//!
//! Each batch norm is folded into the convolution before it when the weights are loaded
//! (eval mode: `y = (conv(x) - mean) / sqrt(var + eps) * gamma + beta` is a convolution with a
//! rescaled kernel and a bias), so a block costs its convolutions only.

use asolv_formats::StateDict;
use burn::tensor::{Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::kernels::conv::{ConvGeometry, add_relu, conv2d, max_pool2d};
use crate::weights::{Init, ParamLoader};

/// torchvision's `BatchNorm2d` default.
const BN_EPS: f32 = 1e-5;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BlockKind {
    /// Two 3x3 convolutions (ResNet-18/34).
    Basic,
    /// 1x1 -> 3x3 -> 1x1 with 4x expansion (ResNet-50/101/152).
    Bottleneck,
}

impl BlockKind {
    pub(crate) fn expansion(self) -> usize {
        match self {
            BlockKind::Basic => 1,
            BlockKind::Bottleneck => 4,
        }
    }
}

/// One residual block's place in the network (see [`ResNetConfig::blocks`]).
pub(crate) struct BlockLayout {
    pub name: String,
    pub c_in: usize,
    pub planes: usize,
    pub stride: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ResNetConfig {
    pub block: BlockKind,
    /// Blocks per stage (`layer1` .. `layer4`).
    pub layers: [usize; 4],
    /// Channels of the stem and of the first stage's blocks (64 in every torchvision ResNet).
    pub width: usize,
}

impl ResNetConfig {
    pub fn resnet18() -> Self {
        ResNetConfig { block: BlockKind::Basic, layers: [2, 2, 2, 2], width: 64 }
    }

    pub fn resnet50() -> Self {
        ResNetConfig { block: BlockKind::Bottleneck, layers: [3, 4, 6, 3], width: 64 }
    }

    /// torchvision's residual blocks in order, each with its `layerS.B` name, input channels,
    /// planes and stride. Each stage doubles the planes; its first block strides by 2 (but in
    /// `layer1`).
    pub(crate) fn blocks(&self) -> Vec<BlockLayout> {
        let mut blocks = Vec::new();
        let mut c_in = self.width;
        for (s, &n) in self.layers.iter().enumerate() {
            let planes = self.width << s;
            for b in 0..n {
                let stride = if s > 0 && b == 0 { 2 } else { 1 };
                blocks.push(BlockLayout { name: format!("layer{}.{b}", s + 1), c_in, planes, stride });
                c_in = planes * self.block.expansion();
            }
        }
        blocks
    }

    /// Channels of the pooled output: 2048 for ResNet-50, 512 for ResNet-18.
    pub fn dim(&self) -> usize {
        8 * self.width * self.block.expansion()
    }

    /// The configuration a torchvision-names state dict holds: block type from `conv3`, stage
    /// depths from the block indices, width from the stem.
    pub fn infer(dict: &StateDict) -> Result<Self, String> {
        let stem = dict.get("conv1.weight").ok_or("no conv1.weight: not a torchvision ResNet state dict")?;
        let width = stem.shape[0];
        let block = if dict.get("layer1.0.conv3.weight").is_some() { BlockKind::Bottleneck } else { BlockKind::Basic };
        let mut layers = [0; 4];
        for (s, n) in layers.iter_mut().enumerate() {
            *n = (0..).take_while(|b| dict.get(&format!("layer{}.{b}.conv1.weight", s + 1)).is_some()).count();
        }
        if layers.contains(&0) {
            return Err(format!("a stage without blocks ({layers:?} blocks in layer1..4)"));
        }
        Ok(ResNetConfig { block, layers, width })
    }
}

/// A convolution with its batch norm folded in.
#[derive(Debug)]
struct ConvBn {
    weight: Tensor<4>,
    bias: Tensor<1>,
    geometry: ConvGeometry,
}

impl ConvBn {
    /// `conv` (no bias, as in every torchvision ResNet) followed by `bn`.
    fn load(l: &mut ParamLoader, conv: &str, bn: &str, c_in: usize, c_out: usize, k: usize, stride: usize) -> Self {
        // torchvision's init: kaiming_normal_(mode="fan_out", nonlinearity="relu").
        let std = (2.0 / (c_out * k * k) as f32).sqrt();
        let mut w = l.values(&format!("{conv}.weight"), &[c_out, c_in, k, k], Init::Normal(std));
        let (gamma, beta, mean, var) = l.scope(bn, |l| {
            l.ignore("num_batches_tracked");
            (
                l.values("weight", &[c_out], Init::Ones),
                l.values("bias", &[c_out], Init::Zeros),
                l.values("running_mean", &[c_out], Init::Zeros),
                l.values("running_var", &[c_out], Init::Ones),
            )
        });
        let per_out = c_in * k * k;
        let mut bias = vec![0.0; c_out];
        for o in 0..c_out {
            let scale = gamma[o] / (var[o] + BN_EPS).sqrt();
            w[o * per_out..(o + 1) * per_out].iter_mut().for_each(|x| *x *= scale);
            bias[o] = beta[o] - mean[o] * scale;
        }
        let device = l.device().clone();
        ConvBn {
            weight: Tensor::from_data(TensorData::new(w, [c_out, c_in, k, k]), &device),
            bias: Tensor::from_data(TensorData::new(bias, [c_out]), &device),
            geometry: ConvGeometry { kernel: k, stride, padding: k / 2 },
        }
    }

    /// The convolution, then ReLU if `relu`.
    fn forward(&self, x: Tensor<4>, relu: bool) -> Tensor<4> {
        conv2d(x, &self.weight, &self.bias, self.geometry, relu)
    }
}

#[derive(Debug)]
struct Block {
    convs: Vec<ConvBn>,
    downsample: Option<ConvBn>,
}

impl Block {
    /// torchvision's `BasicBlock` / `Bottleneck` (stride on the 3x3 convolution, "ResNet v1.5").
    fn load(l: &mut ParamLoader, kind: BlockKind, c_in: usize, planes: usize, stride: usize) -> Self {
        let c_out = planes * kind.expansion();
        let convs = match kind {
            BlockKind::Basic => vec![
                ConvBn::load(l, "conv1", "bn1", c_in, planes, 3, stride),
                ConvBn::load(l, "conv2", "bn2", planes, planes, 3, 1),
            ],
            BlockKind::Bottleneck => vec![
                ConvBn::load(l, "conv1", "bn1", c_in, planes, 1, 1),
                ConvBn::load(l, "conv2", "bn2", planes, planes, 3, stride),
                ConvBn::load(l, "conv3", "bn3", planes, c_out, 1, 1),
            ],
        };
        let downsample = (stride != 1 || c_in != c_out).then(|| ConvBn::load(l, "downsample.0", "downsample.1", c_in, c_out, 1, stride));
        Block { convs, downsample }
    }

    /// (B, C_in, H, W) -> (B, C_out, H/stride, W/stride)
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let identity = match &self.downsample {
            Some(d) => d.forward(x.clone(), false),
            None => x.clone(),
        };
        let last = self.convs.len() - 1;
        let mut h = x;
        for (i, conv) in self.convs.iter().enumerate() {
            h = conv.forward(h, i < last);
        }
        add_relu(h, identity)
    }
}

/// A ResNet up to its global average pool (the classifier `fc` is not part of the encoder).
#[derive(Debug)]
pub struct ResNet {
    stem: ConvBn,
    blocks: Vec<Block>,
    config: ResNetConfig,
}

impl ResNet {
    /// Builds the model by torchvision's names; `fc.*` must have been removed from the dict
    /// (every baseline drops its head).
    pub fn load(l: &mut ParamLoader, c: &ResNetConfig) -> Self {
        let stem = ConvBn::load(l, "conv1", "bn1", 3, c.width, 7, 2);
        let blocks = c.blocks().into_iter().map(|b| l.scope(b.name, |l| Block::load(l, c.block, b.c_in, b.planes, b.stride))).collect();
        ResNet { stem, blocks, config: *c }
    }

    pub fn config(&self) -> &ResNetConfig {
        &self.config
    }

    /// Normalised images (B, 3, H, W) -> globally average-pooled features (B, dim).
    pub fn forward(&self, images: Tensor<4>) -> Tensor<2> {
        let x = self.stem.forward(images, true);
        let mut x = max_pool2d(x, ConvGeometry { kernel: 3, stride: 2, padding: 1 });
        for block in &self.blocks {
            x = block.forward(x);
        }
        let [b, c, _, _] = x.dims();
        x.mean_dim(3).mean_dim(2).reshape([b, c])
    }
}
