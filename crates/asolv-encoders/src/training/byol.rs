//! BYOL (Grill et al., 2020) on simulator frames: the `byol-sim` baseline of issue 23, a
//! ResNet trained on the same videos as the embedded default, as TOTO trained its BYOL
//! ResNet-18 on its own pouring data.
//!
//! As byol-pytorch computes it: two augmented views of each frame ([`Augmentations::byol`])
//! go through the online network (encoder, projector, predictor) as one batch of 2B, and
//! through the target network (encoder, projector), an exponential moving average of the
//! online one's parameters. The loss is `mean_b(l(p1_b, z2_b) + l(p2_b, z1_b))` with
//! `l(p, z) = 2 - 2 cos(p, z)`, the target's projections `z` taking no gradient. The MLPs are
//! `Linear -> BatchNorm1d -> ReLU -> Linear` (4096 hidden, 256 out). Only the online encoder is
//! kept, under torchvision's names, which the `byol` baseline loads.
//!
//! Deterministic for a seed (frames and augmentations drawn from (seed, step) alone) and
//! resumable after a kill, as the other trainers.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use asolv_formats::StateDict;
use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::adam::adam;
use super::augment::{Augmentations, paired_views};
use super::two_view::{RunProgress, RunStep, start, step_rng};
use super::resnet_train::{ResNetParts, RunningStats, TrainResNet, follow, resnet_state_dict};
use crate::EncoderError;
use crate::baselines::resnet::ResNetConfig;
use crate::weights::{Init, ParamLoader, ParamRecord};

/// `torch.nn.BatchNorm1d`'s epsilon.
const BN_EPS: f32 = 1e-5;

/// The file `train-baseline byol` writes: the online encoder, torchvision's names.
pub const BYOL_FILE: &str = "byol.safetensors";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ByolConfig {
    pub resnet: ResNetConfig,
    pub augment: Augmentations,
    pub projection_hidden: usize,
    pub projection_dim: usize,
    pub batch_size: usize,
    pub steps: usize,
    /// Adam's learning rate (byol-pytorch's example: 3e-4).
    pub lr: f64,
    /// The target's moving-average decay (byol-pytorch: 0.99).
    pub target_decay: f64,
    pub seed: u64,
    pub checkpoint_every: usize,
}

impl ByolConfig {
    /// BYOL on a ResNet-18 at 112x112, a quarter of 224x224's cost: a step of 32 frames took
    /// 20 s on 2 AMD EPYC cores (a rollout job beside it), so the 1,000 steps are hours, run in
    /// parts (`--resume`). TOTO's BYOL_18_pour_100 saw 100 epochs of its data; 1,000 steps are
    /// about 6 epochs of the 40 default videos' 5,600 frames.
    pub fn resnet18_sim() -> Self {
        ByolConfig {
            resnet: ResNetConfig::resnet18(),
            augment: Augmentations::byol(112),
            projection_hidden: 4096,
            projection_dim: 256,
            batch_size: 32,
            steps: 1000,
            lr: 3e-4,
            target_decay: 0.99,
            seed: 0,
            checkpoint_every: 50,
        }
    }

    pub fn validate(&self) -> Result<(), EncoderError> {
        let problem = if self.batch_size < 2 {
            Some("a batch needs at least 2 frames (batch norm over one sample is undefined)".to_string())
        } else if self.steps == 0 || self.checkpoint_every == 0 {
            Some("steps and checkpoint_every must be at least 1".into())
        } else if !(0.0..1.0).contains(&self.target_decay) || !(self.lr > 0.0) {
            Some(format!("target decay {} must be in [0, 1) and the learning rate {} positive", self.target_decay, self.lr))
        } else if self.augment.side < 32 {
            Some(format!("views of {} pixels are too small for a ResNet (at least 32)", self.augment.side))
        } else {
            None
        };
        problem.map_or(Ok(()), |p| Err(EncoderError::Config(p)))
    }
}

/// byol-pytorch's `MLP`: `nn.Sequential(Linear, BatchNorm1d, ReLU, Linear)`, names `net.0`,
/// `net.1`, `net.3`; its batch norm in training mode (the heads are dropped after training,
/// so no running estimates are kept).
#[derive(Module, Debug)]
pub struct Mlp {
    fc1: Linear,
    gamma: Param<Tensor<1>>,
    beta: Param<Tensor<1>>,
    fc2: Linear,
}

impl Mlp {
    fn load(l: &mut ParamLoader, d_in: usize, hidden: usize, d_out: usize) -> Self {
        Mlp {
            fc1: l.linear("net.0", d_in, hidden, true),
            gamma: l.param("net.1.weight", [hidden], Init::Ones),
            beta: l.param("net.1.bias", [hidden], Init::Zeros),
            fc2: l.linear("net.3", hidden, d_out, true),
        }
    }

    /// (B, d_in) -> (B, d_out)
    fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let h = self.fc1.forward(x);
        let mean = h.clone().mean_dim(0); // (1, hidden)
        let centred = h - mean;
        let var = centred.clone().powi_scalar(2).mean_dim(0); // biased, as in training
        let normed = centred / (var + BN_EPS).sqrt() * self.gamma.val().unsqueeze_dim(0) + self.beta.val().unsqueeze_dim(0);
        self.fc2.forward(normed.clamp_min(0.0))
    }
}

/// `2 - 2 cos(p_b, z_b)` per row: (B, D), (B, D) -> (B).
pub fn byol_distance(p: Tensor<2>, z: Tensor<2>) -> Tensor<1> {
    let unit = |x: Tensor<2>| {
        let norm = x.clone().powi_scalar(2).sum_dim(1).sqrt().clamp_min(1e-12); // F.normalize's eps
        x / norm
    };
    let [b, _] = p.dims();
    (unit(p) * unit(z)).sum_dim(1).reshape([b]).mul_scalar(-2.0).add_scalar(2.0)
}

/// BYOL's symmetric loss on a batch of 2B (views 1 then views 2): the online predictions
/// `p` and the target projections `z` (no gradient): `mean_b(l(p1_b, z2_b) + l(p2_b, z1_b))`.
pub fn byol_loss(p: Tensor<2>, z: Tensor<2>) -> Tensor<1> {
    let b = p.dims()[0] / 2;
    let z = z.detach();
    let one = byol_distance(p.clone().narrow(0, 0, b), z.clone().narrow(0, b, b));
    let two = byol_distance(p.narrow(0, b, b), z.narrow(0, 0, b));
    (one + two).mean()
}

/// The online network; the target is the same encoder and projector.
#[derive(Module, Debug)]
pub struct Online {
    encoder: TrainResNet,
    projector: Mlp,
    predictor: Mlp,
}

/// The online network with its parameters' names and the encoder's running estimates, and
/// the target's parameters (`encoder.*`, `projector.*`).
pub struct ByolBuilt {
    pub online: Online,
    records: Vec<ParamRecord>,
    running: RunningStats,
    target: StateDict,
}

impl ByolBuilt {
    /// From a checkpoint's dict (`online.*`, `target.*`), or at random from the seed with the
    /// target a copy of the online network (BYOL's start).
    pub fn new(config: &ByolConfig, init: Option<&StateDict>, device: &Device) -> Result<Self, EncoderError> {
        // One loader, each part in its scope: the parts' parameters need distinct names, which
        // give the ids the optimizer keys its state by.
        let online = init.map(|d| d.sub("online."));
        let mut l = online.as_ref().map_or_else(|| ParamLoader::random(config.seed, device), |d| ParamLoader::from_dict(d, device));
        let ResNetParts { model: encoder, running, .. } = l.scope("encoder", |l| TrainResNet::load(l, &config.resnet));
        let projector = l.scope("projector", |l| Mlp::load(l, config.resnet.dim(), config.projection_hidden, config.projection_dim));
        let predictor = l.scope("predictor", |l| Mlp::load(l, config.projection_dim, config.projection_hidden, config.projection_dim));
        let records = l.records().to_vec();
        l.finish().map_err(|error| EncoderError::Load { path: PathBuf::from("BYOL online network"), error })?;
        let mut built = ByolBuilt { online: Online { encoder, projector, predictor }, records, running, target: StateDict::default() };
        built.target = match init {
            Some(d) => d.sub("target."),
            None => built.target_part(),
        };
        Ok(built)
    }

    /// The online network's parameters and the encoder's running estimates, each part under
    /// its prefix (`encoder.layer1.0.bn1.running_var`).
    fn online_dict(&self) -> StateDict {
        resnet_state_dict(&self.online, &self.records, &self.running)
    }

    /// The online encoder under torchvision's names, with its running estimates: what the
    /// `byol` baseline loads.
    pub fn encoder_dict(&self) -> StateDict {
        self.online_dict().sub("encoder.")
    }

    /// The online encoder and projector, `encoder.*` and `projector.*`: what the target follows.
    fn target_part(&self) -> StateDict {
        let mut dict = self.online_dict();
        dict.tensors.retain(|k, _| !k.starts_with("predictor."));
        dict
    }

    /// Everything a checkpoint holds: `online.*` and `target.*`.
    pub fn combined(&self) -> StateDict {
        let mut all = StateDict::default();
        for (k, v) in self.online_dict().tensors {
            all.insert(format!("online.{k}"), v);
        }
        for (k, v) in &self.target.tensors {
            all.insert(format!("target.{k}"), v.clone());
        }
        all
    }

    /// The target network's projections of a batch (no graph).
    fn target_projections(&self, config: &ByolConfig, images: Tensor<4>, device: &Device) -> Result<Tensor<2>, EncoderError> {
        let (encoder_dict, projector_dict) = (self.target.sub("encoder."), self.target.sub("projector."));
        let mut l = ParamLoader::from_dict(&encoder_dict, device);
        let encoder = TrainResNet::load(&mut l, &config.resnet).model.no_grad();
        l.finish().map_err(|error| EncoderError::Load { path: PathBuf::from("BYOL target encoder"), error })?;
        let mut l = ParamLoader::from_dict(&projector_dict, device);
        let projector = Mlp::load(&mut l, config.resnet.dim(), config.projection_hidden, config.projection_dim).no_grad();
        l.finish().map_err(|error| EncoderError::Load { path: PathBuf::from("BYOL target projector"), error })?;
        let (y, _) = encoder.forward(images.detach());
        Ok(projector.forward(y).detach())
    }

    /// The target moves towards the online network: `target = tau target + (1 - tau) online`.
    fn update_target(&mut self, tau: f64) {
        let online = self.target_part();
        follow(&mut self.target, &online, tau);
    }
}

/// `DIR/checkpoint/progress.json` of a BYOL run.
pub type ByolProgress = RunProgress<ByolConfig>;

/// Step `step`'s two views of B frames, drawn from (seed, step) alone: (2B, 3, S, S), the
/// first views then the second.
pub fn step_views(frames: &[RgbImage], config: &ByolConfig, step: usize, device: &Device) -> Tensor<4> {
    paired_views(frames, &config.augment, config.batch_size, &mut step_rng(config.seed, 0xb701_0b5e, step), device)
}

/// Trains BYOL on `frames` (fingerprinted `data`) into `dir`: `DIR/byol.safetensors`
/// ([`BYOL_FILE`]) with `metadata` and the run's settings, checkpoints in `DIR/checkpoint`.
/// With `resume`, a run already in `dir` with the same settings and data continues from its
/// last checkpoint; without it, such a run is an error rather than overwritten.
pub fn train_byol(frames: &[RgbImage], data: &str, config: &ByolConfig, dir: &Path, resume: bool, metadata: &HashMap<String, String>, device: &Device, mut on_step: impl FnMut(&RunStep)) -> Result<ByolProgress, EncoderError> {
    config.validate()?;
    if frames.is_empty() {
        return Err(EncoderError::Config("no frames to train on".into()));
    }
    let ad = device.clone().autodiff();
    let (run, init, mut optim, mut progress) = start(dir, BYOL_FILE, "byol_config", metadata, config, data, (config.checkpoint_every, config.steps), resume, adam)?;
    let mut built = ByolBuilt::new(config, init.as_ref(), &ad)?;
    for step in progress.steps_done..config.steps {
        let views = step_views(frames, config, step, &ad);
        let z_target = built.target_projections(config, views.clone(), &ad)?;
        let (y, stats) = built.online.encoder.forward(views);
        let p = built.online.predictor.forward(built.online.projector.forward(y));
        let loss = byol_loss(p, z_target);
        let value: f32 = loss.clone().into_scalar();
        let grads = GradientsParams::from_grads(loss.backward(), &built.online);
        built.online = optim.step(config.lr, built.online, grads);
        built.running.update(&stats);
        built.update_target(config.target_decay);
        on_step(&run.end_step(&mut progress, step, value, &optim, || built.combined(), || built.encoder_dict())?);
    }
    Ok(progress)
}

#[cfg(test)]
mod tests {
    use super::*;
    use asolv_formats::safetensors_io;
    use burn::tensor::TensorData;
    use crate::baselines::resnet::BlockKind;
    use crate::{Baseline, BaselineEncoder, Encoder, EncoderError};

    fn t2(values: Vec<f32>, shape: [usize; 2]) -> Tensor<2> {
        Tensor::from_data(TensorData::new(values, shape), &Device::flex())
    }

    #[test]
    fn the_loss_is_two_minus_twice_the_cosine_of_each_view_with_the_others_target() {
        // B = 2: p rows (views 1 of frames 0, 1; views 2 of frames 0, 1), z likewise.
        let p = t2(vec![1.0, 0.0, 0.0, 2.0, 3.0, 4.0, 1.0, 1.0], [4, 2]);
        let z = t2(vec![0.0, 5.0, 1.0, 0.0, 2.0, 0.0, 1.0, -1.0], [4, 2]);
        // l(p1_0, z2_0) = 2 - 2 cos((1,0),(2,0)) = 0; l(p1_1, z2_1) = 2 - 2 cos((0,2),(1,-1)) = 2 + sqrt 2;
        // l(p2_0, z1_0) = 2 - 2 cos((3,4),(0,5)) = 2 - 1.6; l(p2_1, z1_1) = 2 - 2 cos((1,1),(1,0)) = 2 - sqrt 2.
        let expected = (0.0 + (2.0 + 2f32.sqrt()) + 0.4 + (2.0 - 2f32.sqrt())) / 2.0;
        let got = byol_loss(p, z).into_scalar::<f32>();
        assert!((got - expected).abs() < 1e-5, "{got} vs {expected}");
    }

    #[test]
    fn the_loss_gradient_matches_finite_differences() {
        let values = [0.3f32, -1.2, 0.8, 0.5, 1.1, 0.2, -0.4, 0.9, 0.7, -0.3, 0.1, 1.4];
        let z = vec![1.0f32, 0.2, -0.5, 0.3, 0.9, 0.4, -0.8, 0.6, 0.2, 1.0, -0.1, 0.5];
        crate::training::two_view::assert_gradient_matches(&values, [4, 3], 2e-3, |p| {
            let z = Tensor::<2>::from_data(TensorData::new(z.clone(), [4, 3]), &p.device());
            byol_loss(p, z)
        });
    }

    #[test]
    fn the_target_follows_the_online_network_by_its_moving_average() {
        let device = Device::flex();
        let config = ByolConfig { resnet: ResNetConfig { block: BlockKind::Basic, layers: [1; 4], width: 2 }, projection_hidden: 8, projection_dim: 4, ..ByolConfig::resnet18_sim() };
        let mut built = ByolBuilt::new(&config, None, &device).unwrap();
        assert_eq!(built.target.tensors, built.target_part().tensors, "the target starts as the online network");
        let before = built.target.clone();
        // Move the online network's parameters: every value doubled.
        let doubled = {
            let mut all = built.combined();
            for t in all.tensors.values_mut() {
                if let asolv_formats::HostData::F32(v) = &mut t.data {
                    v.iter_mut().for_each(|x| *x *= 2.0);
                }
            }
            all
        };
        let target = built.target.clone();
        built = ByolBuilt::new(&config, Some(&doubled), &device).unwrap();
        built.target = target;
        built.update_target(0.75);
        for (name, t) in &built.target.tensors {
            let (asolv_formats::HostData::F32(after), asolv_formats::HostData::F32(b)) = (&t.data, &before.tensors[name].data) else { panic!() };
            let running = name.ends_with("running_mean") || name.ends_with("running_var");
            for (a, b) in after.iter().zip(b) {
                let expected = if running { *b } else { 0.75 * b + 0.25 * 2.0 * b };
                assert!((a - expected).abs() < 1e-6, "{name}: {a} vs {expected}");
            }
        }
    }

    #[test]
    fn a_killed_run_resumes_to_the_same_weights_and_the_file_loads_as_the_byol_baseline() {
        let device = Device::flex();
        let config = ByolConfig {
            resnet: ResNetConfig { block: BlockKind::Basic, layers: [1; 4], width: 4 },
            augment: Augmentations::byol(32),
            projection_hidden: 16,
            projection_dim: 8,
            batch_size: 3,
            steps: 4,
            checkpoint_every: 2,
            ..ByolConfig::resnet18_sim()
        };
        let frames: Vec<RgbImage> = (0..5).map(|i| RgbImage::from_fn(64, 48, |x, y| image::Rgb([(x * 4) as u8, (y * 5 + i * 40) as u8, (i * 50) as u8]))).collect();
        let (whole, parts) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let meta = HashMap::from([(crate::baselines::INPUT_SIZE_KEY.to_string(), "[32,32]".to_string())]);
        let run = train_byol(&frames, "five frames", &config, whole.path(), false, &meta, &device, |_| {}).unwrap();
        assert_eq!(run.losses.len(), 4);
        assert!(run.losses.iter().all(|l| (0.0..=8.0).contains(l)), "{:?}", run.losses);
        // Killed at step 3, after step 2's checkpoint, then resumed.
        let run_killed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            train_byol(&frames, "five frames", &config, parts.path(), false, &meta, &device, |s| assert!(s.step < 3, "killed at step 3"))
        }));
        assert!(run_killed.is_err(), "the run was interrupted");
        let again = train_byol(&frames, "five frames", &config, parts.path(), false, &meta, &device, |_| {});
        assert!(matches!(again, Err(EncoderError::Checkpoint { .. })), "an existing run is not overwritten without --resume");
        let resumed = train_byol(&frames, "five frames", &config, parts.path(), true, &meta, &device, |_| {}).unwrap();
        assert_eq!(resumed.losses, run.losses);
        let (a, b) = (StateDict::load(&whole.path().join(BYOL_FILE)).unwrap(), StateDict::load(&parts.path().join(BYOL_FILE)).unwrap());
        assert_eq!(a.tensors, b.tensors, "identical weights after the kill");
        // The file is the byol baseline's format.
        let encoder = BaselineEncoder::from_file(Baseline::Byol, &whole.path().join(BYOL_FILE), &device).unwrap();
        assert_eq!((encoder.dim(), encoder.input_size()), (32, (32, 32)));
        let out = encoder.encode(&frames[..2]).unwrap();
        assert!(out.iter().all(|x| x.is_finite()));
        // It encodes at the size it was trained at, which the file names; a size it cannot
        // take is refused, naming the key.
        let resized = whole.path().join("small.safetensors");
        safetensors_io::write(&resized, &a, HashMap::from([(crate::baselines::INPUT_SIZE_KEY.to_string(), "[8,8]".to_string())])).unwrap();
        let err = BaselineEncoder::from_file(Baseline::Byol, &resized, &device).err().unwrap().to_string();
        assert!(err.contains("input_size [8,8] is not [H, W] of at least 32"), "{err}");
    }
}
