//! torchvision's ResNet as a trainable module, batch norm in training mode, for the
//! self-supervised baselines asolv trains on simulator videos (`train-baseline`, issue 23).
//! Parameters carry torchvision's names and the running statistics are kept beside the module
//! ([`RunningStats`]), so that [`TrainResNet::state_dict`] loads through the inference ResNet
//! ([`crate::baselines::resnet`]) as a published file does.
//!
//! Batch norm follows `torch.nn.BatchNorm2d` in training mode: each batch is normalised by its
//! own mean and biased variance over (B, H, W), and the running estimates move by momentum 0.1
//! towards the batch mean and the unbiased variance. Split into G groups of B/G samples (the
//! MoCo demo's `SplitBatchNorm`, which stands in on one device for one batch norm per GPU),
//! each group is normalised by its own statistics and the running estimates move towards
//! their mean over the groups.

use asolv_formats::{HostTensor, StateDict};
use burn::module::{Module, Param};
use burn::tensor::module::{conv2d, max_pool2d};
use burn::tensor::ops::{ConvOptions, MaxPoolOptions};
use burn::tensor::Tensor;

use crate::baselines::resnet::{BlockKind, ResNetConfig};
use crate::weights::{Init, ParamLoader, ParamRecord, export_state_dict};

/// `torch.nn.BatchNorm2d`'s defaults.
const BN_EPS: f32 = 1e-5;
pub const BN_MOMENTUM: f32 = 0.1;

/// A convolution (no bias, as in every torchvision ResNet) and the batch norm after it.
#[derive(Module, Debug)]
struct ConvBn {
    weight: Param<Tensor<4>>,
    gamma: Param<Tensor<1>>,
    beta: Param<Tensor<1>>,
    stride: usize,
    padding: usize,
}

/// One batch norm's running estimates, under its torchvision name (`layer1.0.bn2`).
#[derive(Debug, Clone, PartialEq)]
pub struct Running {
    pub name: String,
    pub mean: Vec<f32>,
    pub var: Vec<f32>,
}

/// Every batch norm's running estimates, in the order of the forward pass.
#[derive(Debug, Clone, PartialEq)]
pub struct RunningStats(pub Vec<Running>);

/// A batch's per-channel mean and unbiased variance at one batch norm (no graph), over
/// `count` values per channel.
pub struct BatchStats {
    pub mean: Vec<f32>,
    pub var: Vec<f32>,
    pub count: usize,
}

impl ConvBn {
    fn load(l: &mut ParamLoader, running: &mut Vec<Running>, conv: &str, bn: &str, (c_in, c_out): (usize, usize), k: usize, stride: usize) -> Self {
        // torchvision's init: kaiming_normal_(mode="fan_out", nonlinearity="relu").
        let std = (2.0 / (c_out * k * k) as f32).sqrt();
        let weight = l.param(&format!("{conv}.weight"), [c_out, c_in, k, k], Init::Normal(std));
        let name = l.name_of(bn);
        let (gamma, beta) = l.scope(bn, |l| {
            l.ignore("num_batches_tracked");
            let (mean, var) = (l.values("running_mean", &[c_out], Init::Zeros), l.values("running_var", &[c_out], Init::Ones));
            running.push(Running { name, mean, var });
            (l.param("weight", [c_out], Init::Ones), l.param("bias", [c_out], Init::Zeros))
        });
        ConvBn { weight, gamma, beta, stride, padding: k / 2 }
    }

    /// (B, C_in, H, W) -> (B, C_out, H', W'), each of `groups` consecutive groups of samples
    /// normalised by its own statistics (their mean over the groups pushed to `stats`), then
    /// ReLU if `relu`.
    fn forward(&self, x: Tensor<4>, relu: bool, stats: &mut Vec<BatchStats>, groups: usize) -> Tensor<4> {
        let options = ConvOptions::new([self.stride; 2], [self.padding; 2], [1, 1], 1);
        let y = conv2d(x, self.weight.val(), None, options);
        let [b, c, h, w] = y.dims();
        let y = y.reshape([groups, b / groups, c, h, w]);
        let mean = y.clone().mean_dim(1).mean_dim(3).mean_dim(4); // (G, 1, C, 1, 1)
        let centred = y - mean.clone();
        let var = centred.clone().powi_scalar(2).mean_dim(1).mean_dim(3).mean_dim(4); // biased
        let n = (b / groups * h * w) as f32;
        let read = |t: Tensor<5>| t.detach().mean_dim(0).reshape([c]).try_into_vec_as::<f32>().expect("f32 statistics");
        stats.push(BatchStats { mean: read(mean), var: read(var.clone() * (n / (n - 1.0).max(1.0))), count: b / groups * h * w });
        let scale = self.gamma.val().reshape([1, 1, c, 1, 1]) / (var + BN_EPS).sqrt();
        let out = (centred * scale + self.beta.val().reshape([1, 1, c, 1, 1])).reshape([b, c, h, w]);
        if relu { out.clamp_min(0.0) } else { out }
    }
}

#[derive(Module, Debug)]
struct Block {
    convs: Vec<ConvBn>,
    downsample: Option<ConvBn>,
}

impl Block {
    fn load(l: &mut ParamLoader, running: &mut Vec<Running>, kind: BlockKind, c_in: usize, planes: usize, stride: usize) -> Self {
        let c_out = planes * kind.expansion();
        let convs = match kind {
            BlockKind::Basic => vec![
                ConvBn::load(l, running, "conv1", "bn1", (c_in, planes), 3, stride),
                ConvBn::load(l, running, "conv2", "bn2", (planes, planes), 3, 1),
            ],
            BlockKind::Bottleneck => vec![
                ConvBn::load(l, running, "conv1", "bn1", (c_in, planes), 1, 1),
                ConvBn::load(l, running, "conv2", "bn2", (planes, planes), 3, stride),
                ConvBn::load(l, running, "conv3", "bn3", (planes, c_out), 1, 1),
            ],
        };
        let downsample = (stride != 1 || c_in != c_out).then(|| ConvBn::load(l, running, "downsample.0", "downsample.1", (c_in, c_out), 1, stride));
        Block { convs, downsample }
    }

    fn forward(&self, x: Tensor<4>, stats: &mut Vec<BatchStats>, groups: usize) -> Tensor<4> {
        let last = self.convs.len() - 1;
        let mut h = x.clone();
        for (i, conv) in self.convs.iter().enumerate() {
            h = conv.forward(h, i < last, stats, groups);
        }
        // torchvision's order: the main path's norms, then the downsample's.
        let identity = match &self.downsample {
            Some(d) => d.forward(x, false, stats, groups),
            None => x,
        };
        (h + identity).clamp_min(0.0)
    }
}

/// A torchvision ResNet up to its global average pool, trainable.
#[derive(Module, Debug)]
pub struct TrainResNet {
    stem: ConvBn,
    blocks: Vec<Block>,
}

/// The module, how its parameters are named, and its batch norms' running estimates.
pub struct ResNetParts {
    pub model: TrainResNet,
    pub records: Vec<ParamRecord>,
    pub running: RunningStats,
}

impl TrainResNet {
    /// Built by torchvision's names from `l` (a dict, e.g. a checkpoint, or random init).
    pub fn load(l: &mut ParamLoader, c: &ResNetConfig) -> ResNetParts {
        let mut running = Vec::new();
        let stem = ConvBn::load(l, &mut running, "conv1", "bn1", (3, c.width), 7, 2);
        let blocks = c.blocks().into_iter().map(|b| l.scope(b.name, |l| Block::load(l, &mut running, c.block, b.c_in, b.planes, b.stride))).collect();
        ResNetParts { model: TrainResNet { stem, blocks }, records: l.records().to_vec(), running: RunningStats(running) }
    }

    /// Normalised images (B, 3, H, W) -> pooled features (B, dim), batch norms in training
    /// mode, and each batch norm's statistics in forward order (for [`RunningStats::update`]).
    pub fn forward(&self, images: Tensor<4>) -> (Tensor<2>, Vec<BatchStats>) {
        self.forward_split(images, 1)
    }

    /// [`Self::forward`] with every batch norm split into `groups` groups of consecutive
    /// samples (B a multiple of `groups`).
    pub fn forward_split(&self, images: Tensor<4>, groups: usize) -> (Tensor<2>, Vec<BatchStats>) {
        let mut stats = Vec::new();
        let x = self.stem.forward(images, true, &mut stats, groups);
        let mut x = max_pool2d(x, MaxPoolOptions::new([3, 3]).with_stride([2, 2]).with_padding([1, 1]));
        for block in &self.blocks {
            x = block.forward(x, &mut stats, groups);
        }
        let [b, c, _, _] = x.dims();
        (x.mean_dim(3).mean_dim(2).reshape([b, c]), stats)
    }
}

impl RunningStats {
    /// torch's update: `running = (1 - momentum) running + momentum batch`.
    pub fn update(&mut self, batch: &[BatchStats]) {
        assert_eq!(batch.len(), self.0.len(), "one batch statistic per batch norm");
        let m = BN_MOMENTUM;
        for (r, s) in self.0.iter_mut().zip(batch) {
            r.mean.iter_mut().zip(&s.mean).for_each(|(r, b)| *r = (1.0 - m) * *r + m * b);
            r.var.iter_mut().zip(&s.var).for_each(|(r, b)| *r = (1.0 - m) * *r + m * b);
        }
    }
}

impl ResNetParts {
    /// torchvision's state dict (no `fc`): the parameters and the running estimates.
    pub fn state_dict(&self) -> StateDict {
        resnet_state_dict(&self.model, &self.records, &self.running)
    }
}

/// [`ResNetParts::state_dict`] of parts held apart; `model` may be a module that holds the
/// ResNet among other parts (the running estimates' names then carry its scope).
pub fn resnet_state_dict<M: Module>(model: &M, records: &[ParamRecord], running: &RunningStats) -> StateDict {
    let mut dict = export_state_dict(model, records);
    for r in &running.0 {
        dict.insert(format!("{}.running_mean", r.name), HostTensor::f32(vec![r.mean.len()], r.mean.clone()));
        dict.insert(format!("{}.running_var", r.name), HostTensor::f32(vec![r.var.len()], r.var.clone()));
    }
    dict
}

/// `target = tau target + (1 - tau) online` for every parameter both dicts hold: a momentum
/// (target, key) network following the one that learns. Batch norms' running estimates are
/// left as they are: each network's come from its own batches.
pub(crate) fn follow(target: &mut StateDict, online: &StateDict, tau: f64) {
    let tau = tau as f32;
    for (name, t) in target.tensors.iter_mut() {
        let Some(o) = online.tensors.get(name) else { continue };
        if name.ends_with(".running_mean") || name.ends_with(".running_var") {
            continue;
        }
        if let (asolv_formats::HostData::F32(t), asolv_formats::HostData::F32(o)) = (&mut t.data, &o.data) {
            t.iter_mut().zip(o).for_each(|(t, o)| *t = tau * *t + (1.0 - tau) * o);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::baselines::resnet::ResNet;
    use crate::encoder::read_floats;
    use burn::tensor::{Device, TensorData};

    fn tiny(block: BlockKind) -> ResNetConfig {
        ResNetConfig { block, layers: [1, 1, 1, 1], width: 4 }
    }

    fn images(b: usize, side: usize, device: &Device) -> Tensor<4> {
        let n = b * 3 * side * side;
        Tensor::from_data(TensorData::new((0..n).map(|i| ((i * 7919) % 211) as f32 / 60.0 - 1.7).collect::<Vec<f32>>(), [b, 3, side, side]), device)
    }

    #[test]
    fn a_batch_is_normalised_by_its_own_statistics_and_the_running_ones_move_as_torchs() {
        let device = Device::flex();
        let parts = TrainResNet::load(&mut ParamLoader::random(3, &device), &tiny(BlockKind::Basic));
        let (out, stats) = parts.model.forward(images(3, 32, &device));
        assert_eq!(out.dims(), [3, 32]);
        // stem + 4 blocks of 2 norms + 3 downsamples
        assert_eq!(stats.len(), 1 + 8 + 3);
        // The stem's statistics by hand: its convolution's output per channel.
        let conv = conv2d(images(3, 32, &device), parts.model.stem.weight.val(), None, ConvOptions::new([2, 2], [3, 3], [1, 1], 1));
        let v = read_floats(conv.clone()).unwrap();
        let [_, c, h, w] = conv.dims();
        let per = |ch: usize| (0..3).flat_map(|b| (0..h * w).map(move |i| (b * c + ch) * h * w + i)).map(|i| v[i] as f64).collect::<Vec<_>>();
        let xs = per(1);
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let unbiased = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (xs.len() - 1) as f64;
        assert!((stats[0].mean[1] as f64 - mean).abs() < 1e-5 && (stats[0].var[1] as f64 - unbiased).abs() < 1e-4 * unbiased, "{} {}", stats[0].var[1], unbiased);
        let mut running = parts.running.clone();
        running.update(&stats);
        assert!((running.0[0].mean[1] as f64 - 0.1 * mean).abs() < 1e-6);
        assert!((running.0[0].var[1] as f64 - (0.9 + 0.1 * unbiased)).abs() < 1e-5);
    }

    #[test]
    fn a_split_batch_norm_normalises_each_group_as_a_batch_of_its_own() {
        let device = Device::flex();
        let parts = TrainResNet::load(&mut ParamLoader::random(4, &device), &tiny(BlockKind::Basic));
        let batch = images(4, 32, &device);
        let (split, stats) = parts.model.forward_split(batch.clone(), 2);
        let (first, first_stats) = parts.model.forward(batch.clone().narrow(0, 0, 2));
        let (second, second_stats) = parts.model.forward(batch.narrow(0, 2, 2));
        let (split, whole) = (read_floats(split).unwrap(), read_floats(Tensor::cat(vec![first, second], 0)).unwrap());
        let worst = split.iter().zip(&whole).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "{worst}");
        // The statistics for the running estimates: the groups' means and unbiased variances, averaged.
        for ((s, a), b) in stats.iter().zip(&first_stats).zip(&second_stats) {
            assert_eq!(s.count, a.count);
            for ch in 0..s.mean.len() {
                assert!((s.mean[ch] - (a.mean[ch] + b.mean[ch]) / 2.0).abs() < 1e-5);
                assert!((s.var[ch] - (a.var[ch] + b.var[ch]) / 2.0).abs() < 1e-4 * s.var[ch].max(1.0));
            }
        }
    }

    #[test]
    fn the_exported_dict_is_the_inference_resnet_under_torchvisions_names() {
        let device = Device::flex();
        for block in [BlockKind::Basic, BlockKind::Bottleneck] {
            let config = tiny(block);
            let mut parts = TrainResNet::load(&mut ParamLoader::random(5, &device), &config);
            let (trained, stats) = parts.model.forward(images(4, 32, &device));
            // Running estimates set to this batch's own (biased) statistics: the inference
            // ResNet, its norms folded into the convolutions, must then compute on this batch
            // what the training forward did, layer for layer.
            for (r, s) in parts.running.0.iter_mut().zip(&stats) {
                let n = s.count as f32;
                r.mean = s.mean.clone();
                r.var = s.var.iter().map(|v| v * (n - 1.0) / n).collect();
            }
            let dict = parts.state_dict();
            assert!(dict.get("layer2.0.downsample.1.running_var").is_some() && dict.get("bn1.weight").is_some());
            assert_eq!(ResNetConfig::infer(&dict).unwrap(), config);
            let mut l = ParamLoader::from_dict(&dict, &device);
            let inference = ResNet::load(&mut l, &config);
            l.finish().expect("every name the inference ResNet asks for, and no other");
            let (a, b) = (read_floats(inference.forward(images(4, 32, &device))).unwrap(), read_floats(trained).unwrap());
            let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs() / y.abs().max(1.0)).fold(0.0f32, f32::max);
            assert!(worst < 1e-4, "{block:?}: {worst}");
            // Reloaded as a trainable module, the same parameters and estimates come back.
            let again = TrainResNet::load(&mut ParamLoader::from_dict(&dict, &device), &config);
            assert_eq!(again.running, parts.running);
            assert_eq!(again.state_dict().tensors, dict.tensors);
        }
    }
}
