//! MoCo v2 (Chen et al., 2020) on simulator frames: the `moco-sim` baseline of issue 23, on a
//! ResNet-18 (512-d) where the paper's MoCo is a ResNet-50 (ResNet-50 does not train in the
//! budget here: burn's convolutions run at about 6 GFLOP/s on 2 cores).
//!
//! As facebookresearch/moco's `MoCo` computes it:
//! - a query encoder (the ResNet and an MLP head `fc.0 -> ReLU -> fc.2`, 128-d) and a key
//!   encoder, its momentum copy (`m` = 0.999), updated before each step's keys;
//! - two augmented views of each frame ([`Augmentations::moco_v2`]), queries `q` of the
//!   first, keys `k` of the second, both L2-normalised;
//! - InfoNCE over the positive `q . k` and a queue of the last K keys:
//!   `CE([q . k, q . queue] / T, 0)`, T = 0.2; the batch's keys then replace the queue's oldest;
//! - "shuffle BN" on one device: every batch norm is split into G groups of B/G samples (the
//!   MoCo demo's `SplitBatchNorm`), and the keys' batch is permuted before the key encoder and
//!   restored after, so that a query and its key are normalised by different groups of
//!   samples, as the queries and keys on MoCo's GPUs are;
//! - SGD (momentum 0.9, weight decay 1e-4), the learning rate 0.03 scaled to the batch
//!   (0.03 x B / 256) with MoCo's cosine schedule.
//!
//! The query encoder is kept, under MoCo's checkpoint names (`module.encoder_q.*`), so that
//! `--baseline-weights moco=FILE` loads it as it loads `moco_v2_800ep_pretrain.pth.tar`.
//! Deterministic for a seed and resumable after a kill, as the other trainers.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use asolv_formats::{HostTensor, StateDict};
use burn::module::Module;
use burn::nn::Linear;
use burn::optim::decay::WeightDecayConfig;
use burn::optim::momentum::MomentumConfig;
use burn::optim::{GradientsParams, ModuleOptimizer, SgdConfig};
use burn::tensor::activation::log_softmax;
use burn::tensor::{Device, Int, Tensor, TensorData};
use image::RgbImage;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::augment::{Augmentations, paired_views};
use super::two_view::{RunProgress, RunStep, start, step_rng};
use super::resnet_train::{ResNetParts, RunningStats, TrainResNet, follow, resnet_state_dict};
use crate::EncoderError;
use crate::baselines::resnet::ResNetConfig;
use crate::weights::{ParamLoader, ParamRecord};

/// The file `train-baseline moco` writes: the query encoder and its head, MoCo's names.
pub const MOCO_FILE: &str = "moco.safetensors";
/// The prefix of the query encoder's tensors in MoCo's checkpoints.
pub const QUERY_PREFIX: &str = "module.encoder_q.";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MocoConfig {
    pub resnet: ResNetConfig,
    pub augment: Augmentations,
    /// The head's output (MoCo: 128).
    pub projection_dim: usize,
    /// Keys in the queue, a multiple of the batch.
    pub queue: usize,
    pub temperature: f64,
    /// The key encoder's momentum.
    pub key_momentum: f64,
    pub batch_size: usize,
    /// Groups each batch norm is split into ("shuffle BN"), dividing the batch.
    pub bn_groups: usize,
    pub steps: usize,
    /// SGD's base learning rate, before the cosine schedule.
    pub lr: f64,
    pub sgd_momentum: f64,
    pub weight_decay: f64,
    pub seed: u64,
    pub checkpoint_every: usize,
}

impl MocoConfig {
    /// MoCo v2 on a ResNet-18 at 112x112, as [`super::byol::ByolConfig::resnet18_sim`]: 1,000
    /// steps of 32 frames. The queue holds 1,024 keys, 18% of the 5,600 default frames (MoCo's
    /// 65,536 are 5% of ImageNet; a queue larger than the data would hold each frame's own
    /// earlier keys as negatives); 4 groups of 8 samples per batch norm, as 4 GPUs of 8.
    pub fn resnet18_sim() -> Self {
        let batch_size = 32;
        MocoConfig {
            resnet: ResNetConfig::resnet18(),
            augment: Augmentations::moco_v2(112),
            projection_dim: 128,
            queue: 1024,
            temperature: 0.2,
            key_momentum: 0.999,
            batch_size,
            bn_groups: 4,
            steps: 1000,
            lr: 0.03 * batch_size as f64 / 256.0,
            sgd_momentum: 0.9,
            weight_decay: 1e-4,
            seed: 0,
            checkpoint_every: 50,
        }
    }

    pub fn validate(&self) -> Result<(), EncoderError> {
        let (b, g) = (self.batch_size, self.bn_groups);
        let problem = if g == 0 || b % g != 0 || b / g < 2 {
            Some(format!("a batch of {b} must split into {g} batch-norm groups of at least 2 samples"))
        } else if self.queue == 0 || self.queue % b != 0 {
            Some(format!("the queue ({}) must be a positive multiple of the batch ({b}), as MoCo requires", self.queue))
        } else if self.steps == 0 || self.checkpoint_every == 0 {
            Some("steps and checkpoint_every must be at least 1".into())
        } else if !(0.0..1.0).contains(&self.key_momentum) || !(self.lr > 0.0) || !(self.temperature > 0.0) {
            Some(format!("key momentum {} must be in [0, 1), the learning rate {} and the temperature {} positive", self.key_momentum, self.lr, self.temperature))
        } else if self.augment.side < 32 {
            Some(format!("views of {} pixels are too small for a ResNet (at least 32)", self.augment.side))
        } else {
            None
        };
        problem.map_or(Ok(()), |p| Err(EncoderError::Config(p)))
    }

    /// MoCo's `--cos` schedule, per step: `lr 0.5 (1 + cos(pi step / steps))`.
    pub fn learning_rate(&self, step: usize) -> f64 {
        self.lr * 0.5 * (1.0 + (std::f64::consts::PI * step as f64 / self.steps as f64).cos())
    }

    fn optimizer(&self) -> ModuleOptimizer {
        let momentum = MomentumConfig::new().with_momentum(self.sgd_momentum).with_dampening(0.0);
        SgdConfig::new().with_momentum(Some(momentum)).with_weight_decay(Some(WeightDecayConfig::new(self.weight_decay as f32))).init()
    }
}

/// An encoder with MoCo v2's head: the ResNet (torchvision's names) and `fc.0 -> ReLU -> fc.2`.
#[derive(Module, Debug)]
pub struct MocoEncoder {
    resnet: TrainResNet,
    fc0: Linear,
    fc2: Linear,
}

impl MocoEncoder {
    fn load(l: &mut ParamLoader, config: &MocoConfig) -> (Self, RunningStats) {
        let ResNetParts { model: resnet, running, .. } = TrainResNet::load(l, &config.resnet);
        let dim = config.resnet.dim();
        let encoder = MocoEncoder { resnet, fc0: l.linear("fc.0", dim, dim, true), fc2: l.linear("fc.2", dim, config.projection_dim, true) };
        (encoder, running)
    }

    /// Normalised images (B, 3, S, S) -> L2-normalised embeddings (B, projection_dim), batch
    /// norms split into `groups`, and their statistics.
    fn forward(&self, images: Tensor<4>, groups: usize) -> (Tensor<2>, Vec<super::resnet_train::BatchStats>) {
        let (y, stats) = self.resnet.forward_split(images, groups);
        (unit_rows(self.fc2.forward(self.fc0.forward(y).clamp_min(0.0))), stats)
    }
}

/// Each row over its norm, as `F.normalize` (eps 1e-12).
fn unit_rows(x: Tensor<2>) -> Tensor<2> {
    let norm = x.clone().powi_scalar(2).sum_dim(1).sqrt().clamp_min(1e-12);
    x / norm
}

/// MoCo's InfoNCE: queries and keys (B, D) and the queue (K, D), all unit rows, keys and
/// queue without gradient: `mean_b(-log softmax([q_b . k_b, q_b . queue] / T)_0)`.
pub fn moco_loss(q: Tensor<2>, k: Tensor<2>, queue: Tensor<2>, temperature: f64) -> Tensor<1> {
    let [b, _] = q.dims();
    let positive = (q.clone() * k.detach()).sum_dim(1); // (B, 1)
    let negative = q.matmul(queue.detach().transpose()); // (B, K)
    let logits = Tensor::cat(vec![positive, negative], 1) / temperature;
    log_softmax(logits, 1).narrow(1, 0, 1).reshape([b]).mean().neg()
}

/// The query encoder with its parameters' names and running estimates, the key encoder's
/// parameters, and the queue of keys.
pub struct MocoBuilt {
    pub query: MocoEncoder,
    records: Vec<ParamRecord>,
    running: RunningStats,
    key: StateDict,
    /// (K, D), unit rows, the oldest at `next`.
    queue: Vec<f32>,
}

impl MocoBuilt {
    /// From a checkpoint's dict (`query.*`, `key.*`, `queue`), or at random from the seed:
    /// the key encoder a copy of the query one, the queue random unit vectors (MoCo's start).
    pub fn new(config: &MocoConfig, init: Option<&StateDict>, device: &Device) -> Result<Self, EncoderError> {
        let query_dict = init.map(|d| d.sub("query."));
        let mut l = query_dict.as_ref().map_or_else(|| ParamLoader::random(config.seed, device), |d| ParamLoader::from_dict(d, device));
        let (query, running) = MocoEncoder::load(&mut l, config);
        let records = l.records().to_vec();
        l.finish().map_err(|error| EncoderError::Load { path: PathBuf::from("MoCo query encoder"), error })?;
        let mut built = MocoBuilt { query, records, running, key: StateDict::default(), queue: vec![] };
        let (k, d) = (config.queue, config.projection_dim);
        match init {
            Some(dict) => {
                built.key = dict.sub("key.");
                built.queue = match dict.get("queue").map(|t| (&t.shape, &t.data)) {
                    Some((shape, asolv_formats::HostData::F32(v))) if shape[..] == [k, d] => v.clone(),
                    _ => return Err(EncoderError::Config(format!("the MoCo checkpoint has no f32 queue of [{k}, {d}]"))),
                };
            }
            None => {
                built.key = built.query_dict();
                let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x0e0e_0e0e);
                let raw: Vec<f32> = (0..k * d).map(|_| StandardNormal.sample(&mut rng)).collect();
                built.queue = raw.chunks_exact(d).flat_map(|row| {
                    let norm = row.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
                    row.iter().map(move |x| x / norm)
                }).collect();
            }
        }
        Ok(built)
    }

    /// The query encoder and its head with the running estimates, MoCo's `encoder_q` names
    /// without the prefix.
    pub fn query_dict(&self) -> StateDict {
        resnet_state_dict(&self.query, &self.records, &self.running)
    }

    /// Everything a checkpoint holds: `query.*`, `key.*` and `queue`.
    pub fn combined(&self, config: &MocoConfig) -> StateDict {
        let mut all = StateDict::default();
        for (k, v) in self.query_dict().tensors {
            all.insert(format!("query.{k}"), v);
        }
        for (k, v) in &self.key.tensors {
            all.insert(format!("key.{k}"), v.clone());
        }
        all.insert("queue".to_string(), HostTensor::f32(vec![config.queue, config.projection_dim], self.queue.clone()));
        all
    }

    /// What `--baseline-weights moco=FILE` reads: the query encoder under `module.encoder_q.`.
    pub fn baseline_dict(&self) -> StateDict {
        let mut dict = StateDict::default();
        for (k, v) in self.query_dict().tensors {
            dict.insert(format!("{QUERY_PREFIX}{k}"), v);
        }
        dict
    }

    /// The key encoder's embeddings of a batch (no graph), MoCo's shuffle: the batch is
    /// permuted by `order` before the split batch norms and the rows put back after.
    fn keys(&self, config: &MocoConfig, images: Tensor<4>, order: &[usize], device: &Device) -> Result<Tensor<2>, EncoderError> {
        let mut l = ParamLoader::from_dict(&self.key, device);
        let (encoder, _) = MocoEncoder::load(&mut l, config);
        l.finish().map_err(|error| EncoderError::Load { path: PathBuf::from("MoCo key encoder"), error })?;
        let encoder = encoder.no_grad();
        let index = |v: Vec<usize>| Tensor::<1, Int>::from_data(TensorData::new(v.into_iter().map(|i| i as i64).collect::<Vec<_>>(), [order.len()]), device);
        let mut back = vec![0; order.len()];
        order.iter().enumerate().for_each(|(j, &i)| back[i] = j);
        let (k, _) = encoder.forward(images.detach().select(0, index(order.to_vec())), config.bn_groups);
        Ok(k.select(0, index(back)).detach())
    }

    /// The queue as a tensor (K, D).
    fn queue_tensor(&self, config: &MocoConfig, device: &Device) -> Tensor<2> {
        Tensor::from_data(TensorData::new(self.queue.clone(), [config.queue, config.projection_dim]), device)
    }

    /// MoCo's `_dequeue_and_enqueue`: the batch's keys replace the oldest ones, at
    /// `(step B) mod K`.
    fn enqueue(&mut self, config: &MocoConfig, step: usize, keys: &[f32]) {
        let d = config.projection_dim;
        let at = (step * config.batch_size) % config.queue;
        self.queue[at * d..at * d + keys.len()].copy_from_slice(keys);
    }
}

/// `DIR/checkpoint/progress.json` of a MoCo run.
pub type MocoProgress = RunProgress<MocoConfig>;

/// Trains MoCo v2 on `frames` (fingerprinted `data`) into `dir`: `DIR/moco.safetensors`
/// ([`MOCO_FILE`]) with `metadata` and the run's settings, checkpoints in `DIR/checkpoint`.
/// With `resume`, a run already in `dir` with the same settings and data continues from its
/// last checkpoint; without it, such a run is an error rather than overwritten.
pub fn train_moco(frames: &[RgbImage], data: &str, config: &MocoConfig, dir: &Path, resume: bool, metadata: &HashMap<String, String>, device: &Device, mut on_step: impl FnMut(&RunStep)) -> Result<MocoProgress, EncoderError> {
    config.validate()?;
    if frames.is_empty() {
        return Err(EncoderError::Config("no frames to train on".into()));
    }
    let ad = device.clone().autodiff();
    let (run, init, mut optim, mut progress) = start(dir, MOCO_FILE, "moco_config", metadata, config, data, (config.checkpoint_every, config.steps), resume, || config.optimizer())?;
    let mut built = MocoBuilt::new(config, init.as_ref(), &ad)?;
    let b = config.batch_size;
    for step in progress.steps_done..config.steps {
        let mut rng = step_rng(config.seed, 0x30c0_7a11, step);
        let views = paired_views(frames, &config.augment, b, &mut rng, &ad);
        let mut order: Vec<usize> = (0..b).collect();
        order.shuffle(&mut rng);
        // The key encoder follows the query one before this step's keys, as in MoCo's forward.
        let online = built.query_dict();
        follow(&mut built.key, &online, config.key_momentum);
        let keys = built.keys(config, views.clone().narrow(0, b, b), &order, &ad)?;
        let (q, stats) = built.query.forward(views.narrow(0, 0, b), config.bn_groups);
        let loss = moco_loss(q, keys.clone(), built.queue_tensor(config, &ad), config.temperature);
        let value: f32 = loss.clone().into_scalar();
        let grads = GradientsParams::from_grads(loss.backward(), &built.query);
        built.query = optim.step(config.learning_rate(step), built.query, grads);
        built.running.update(&stats);
        let keys = keys.into_data().try_into_vec::<f32>().map_err(|e| EncoderError::Config(format!("reading the keys: {e:?}")))?;
        built.enqueue(config, step, &keys);
        on_step(&run.end_step(&mut progress, step, value, &optim, || built.combined(config), || built.baseline_dict())?);
    }
    Ok(progress)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::baselines::resnet::BlockKind;
    use crate::encoder::read_floats;
    use crate::{Baseline, BaselineEncoder, Encoder};

    fn t2(values: Vec<f32>, shape: [usize; 2], device: &Device) -> Tensor<2> {
        Tensor::from_data(TensorData::new(values, shape), device)
    }

    #[test]
    fn the_loss_is_the_cross_entropy_of_the_positive_among_the_queue() {
        let device = Device::flex();
        // Two queries, their keys and a queue of three, all unit vectors in 2-d.
        let s = std::f32::consts::FRAC_1_SQRT_2;
        let q = t2(vec![1.0, 0.0, 0.0, 1.0], [2, 2], &device);
        let k = t2(vec![s, s, 0.0, 1.0], [2, 2], &device);
        let queue = t2(vec![1.0, 0.0, 0.0, -1.0, -s, s], [3, 2], &device);
        // Query 0: logits (s, 1, 0, -s) / T; query 1: (1, 0, -1, s) / T.
        let t = 0.5f64;
        let ce = |logits: [f64; 4]| {
            let lse = logits.iter().map(|l| (l / t).exp()).sum::<f64>().ln();
            lse - logits[0] / t
        };
        let s = s as f64;
        let expected = (ce([s, 1.0, 0.0, -s]) + ce([1.0, 0.0, -1.0, s])) / 2.0;
        let got = moco_loss(q, k, queue, t).into_scalar::<f32>() as f64;
        assert!((got - expected).abs() < 1e-5, "{got} vs {expected}");
    }

    #[test]
    fn the_loss_gradient_matches_finite_differences() {
        let values = [0.3f32, -1.2, 0.8, 0.5, 1.1, 0.2, -0.4, 0.9, 0.7];
        crate::training::two_view::assert_gradient_matches(&values, [3, 3], 3e-3, |x| {
            let device = x.device();
            let k = unit_rows(t2(vec![1.0, 0.2, -0.5, 0.3, 0.9, 0.4, -0.8, 0.6, 0.2], [3, 3], &device));
            let queue = unit_rows(t2(vec![0.2, 1.0, -0.1, 0.5, -0.3, 0.8, 0.1, 0.1, 1.0, -1.0, 0.4, 0.0], [4, 3], &device));
            moco_loss(unit_rows(x), k, queue, 0.2)
        });
    }

    fn tiny() -> MocoConfig {
        MocoConfig {
            resnet: ResNetConfig { block: BlockKind::Basic, layers: [1; 4], width: 4 },
            augment: Augmentations::moco_v2(32),
            projection_dim: 8,
            queue: 8,
            batch_size: 4,
            bn_groups: 2,
            steps: 4,
            checkpoint_every: 2,
            ..MocoConfig::resnet18_sim()
        }
    }

    #[test]
    fn the_queue_starts_as_random_unit_keys_and_each_batch_replaces_the_oldest() {
        let config = tiny(); // a queue of 8 keys of 8, batches of 4
        let mut built = MocoBuilt::new(&config, None, &Device::flex()).unwrap();
        assert!(built.queue.chunks(8).all(|r| (r.iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 1e-5));
        let start = built.queue.clone();
        let batch = |v: f32| vec![v; 4 * 8];
        built.enqueue(&config, 0, &batch(1.0));
        assert_eq!((&built.queue[..32], &built.queue[32..]), (&batch(1.0)[..], &start[32..]), "step 0 fills keys 0-3");
        built.enqueue(&config, 1, &batch(2.0));
        built.enqueue(&config, 2, &batch(3.0));
        assert_eq!((&built.queue[..32], &built.queue[32..]), (&batch(3.0)[..], &batch(2.0)[..]), "step 2 wraps round to the oldest");
        // And the queue comes back from a checkpoint's dict.
        let again = MocoBuilt::new(&config, Some(&built.combined(&config)), &Device::flex()).unwrap();
        assert_eq!(again.queue, built.queue);
    }

    #[test]
    fn keys_are_shuffled_for_the_split_norms_and_put_back_in_order() {
        let device = Device::flex();
        let config = tiny();
        let built = MocoBuilt::new(&config, None, &device).unwrap();
        let frames: Vec<RgbImage> = (0..4).map(|i| RgbImage::from_fn(48, 40, |x, y| image::Rgb([(x * 5) as u8, (y * 6 + i * 50) as u8, (i * 60) as u8]))).collect();
        let images = paired_views(&frames, &config.augment, 4, &mut ChaCha8Rng::seed_from_u64(1), &device).narrow(0, 0, 4);
        let keys = |order: &[usize]| read_floats(built.keys(&config, images.clone(), order, &device).unwrap()).unwrap();
        let (plain, swapped, mixed) = (keys(&[0, 1, 2, 3]), keys(&[1, 0, 3, 2]), keys(&[0, 2, 1, 3]));
        // Swapping within each group of 2 normalises by the same samples: the same keys, in order.
        assert!(plain.iter().zip(&swapped).all(|(a, b)| (a - b).abs() < 1e-5));
        // Mixing the groups changes the statistics each key is normalised by.
        assert!(plain.iter().zip(&mixed).any(|(a, b)| (a - b).abs() > 1e-3));
        // Unit rows.
        assert!(mixed.chunks(8).all(|r| (r.iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 1e-4));
    }

    #[test]
    fn a_killed_run_resumes_to_the_same_weights_and_the_file_loads_as_the_moco_baseline() {
        let device = Device::flex();
        let config = tiny();
        let frames: Vec<RgbImage> = (0..5).map(|i| RgbImage::from_fn(64, 48, |x, y| image::Rgb([(x * 4) as u8, (y * 5 + i * 40) as u8, (i * 50) as u8]))).collect();
        let (whole, parts) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let meta = HashMap::from([(crate::baselines::INPUT_SIZE_KEY.to_string(), "[32,32]".to_string())]);
        let run = train_moco(&frames, "five frames", &config, whole.path(), false, &meta, &device, |_| {}).unwrap();
        assert_eq!(run.losses.len(), 4);
        // The loss is a cross-entropy over 1 + 8 logits bounded by 1/T = 5 in size.
        assert!(run.losses.iter().all(|l| (0.0..=2.0 * 5.0 + 9f32.ln()).contains(l)), "{:?}", run.losses);
        let killed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            train_moco(&frames, "five frames", &config, parts.path(), false, &meta, &device, |s| assert!(s.step < 3, "killed at step 3"))
        }));
        assert!(killed.is_err(), "the run was interrupted");
        let again = train_moco(&frames, "five frames", &config, parts.path(), false, &meta, &device, |_| {});
        assert!(matches!(again, Err(EncoderError::Checkpoint { .. })), "an existing run is not overwritten without --resume");
        let resumed = train_moco(&frames, "five frames", &config, parts.path(), true, &meta, &device, |_| {}).unwrap();
        assert_eq!(resumed.losses, run.losses, "the queue, the key encoder and SGD's momentum come back");
        let (a, b) = (StateDict::load(&whole.path().join(MOCO_FILE)).unwrap(), StateDict::load(&parts.path().join(MOCO_FILE)).unwrap());
        assert_eq!(a.tensors, b.tensors, "identical weights after the kill");
        assert!(a.get("module.encoder_q.fc.2.weight").is_some() && a.get("module.encoder_q.layer4.0.bn2.running_var").is_some());
        // The file is the moco baseline's format: the ResNet without its head, 32-d here.
        let encoder = BaselineEncoder::from_file(Baseline::Moco, &whole.path().join(MOCO_FILE), &device).unwrap();
        assert_eq!((encoder.dim(), encoder.input_size()), (32, (32, 32)));
        assert!(encoder.encode(&frames[..2]).unwrap().iter().all(|x| x.is_finite()));
    }

    #[test]
    fn bad_settings_are_refused_before_training() {
        let frames = vec![RgbImage::new(64, 48)];
        let dir = tempfile::tempdir().unwrap();
        for (config, expected) in [
            (MocoConfig { bn_groups: 3, ..tiny() }, "must split into 3 batch-norm groups"),
            (MocoConfig { queue: 6, ..tiny() }, "positive multiple of the batch"),
        ] {
            let err = train_moco(&frames, "one", &config, dir.path(), false, &HashMap::new(), &Device::flex(), |_| {}).err().unwrap().to_string();
            assert!(err.contains(expected), "{err}");
        }
    }
}
