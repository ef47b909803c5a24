//! TOTO's behaviour cloning (DESIGN §7; `scripts/train.py`, `agents/BCAgent.py`): inputs and
//! labels normalised by the statistics of all windows (unbiased std), the MLP of
//! [`crate::mlp`], MSE between the de-normalised output (`out_mean + out_std * h`) and the raw
//! labels, Adam (PyTorch's: eps 1e-8) at 1e-3, batch 128, 80 epochs, on a random 80% of the
//! windows (TOTO's `random_split`; its own draw, not torch's), shuffled each epoch, the last
//! partial batch kept (PyTorch's `DataLoader` default); the other 20% give a held-out loss
//! after every epoch (dropout off), as TOTO logs its test loss.
//!
//! Training is deterministic for a seed: epoch `e` shuffles and draws its dropout masks from
//! generators seeded by (seed, e) alone, so a run resumed from its checkpoint after a kill ends
//! with exactly the weights of an uninterrupted one. The checkpoint after each epoch is
//! `epoch_NNNN.safetensors` + `epoch_NNNN.optim` (Adam's state) + `progress.json`, written
//! atomically, `progress.json` last.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use asolv_encoders::weights::ParamLoader;
use asolv_formats::{HostTensor, StateDict, safetensors_io, write_atomic};
use burn::module::Module;
use asolv_encoders::training::adam::adam;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::checkpoint::{check_stats, checkpoint_err, gather_rows, load_stats, save_optimizer, stats_tensors};
use crate::{Policy, PolicyError};
use crate::mlp::{Dropout, Mlp, WeightInit};
use crate::norm::Stats;
use crate::samples::{Samples, Windows};

/// BC's settings. A file written before the last three existed was trained with asolv's earlier
/// choices, which its missing fields then read as: interior windows, the population std and
/// no held-out windows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BcConfig {
    /// Actions per chunk (H): the network predicts 7H values.
    pub horizon: usize,
    pub hidden: usize,
    pub dropout: f32,
    pub lr: f64,
    pub batch_size: usize,
    pub epochs: usize,
    pub seed: u64,
    /// Which windows of each trajectory are samples ([`crate::bc_samples`]).
    #[serde(default = "earlier_windows")]
    pub windows: Windows,
    /// TOTO's unbiased standard deviation in the statistics, or the population one.
    #[serde(default)]
    pub unbiased_std: bool,
    /// Fraction of the windows held out of training for the held-out loss (TOTO: 0.2).
    #[serde(default)]
    pub holdout_fraction: f64,
}

fn earlier_windows() -> Windows {
    Windows::Interior
}

impl Default for BcConfig {
    fn default() -> Self {
        BcConfig { horizon: 10, hidden: 2048, dropout: 0.1, lr: 1e-3, batch_size: 128, epochs: 80, seed: 0, windows: Windows::Toto, unbiased_std: true, holdout_fraction: 0.2 }
    }
}

impl BcConfig {
    /// The windows trained on and those held out, by index: `floor(n (1 - f))` of the n
    /// windows (TOTO: `int(len * 0.8)`) drawn at random for the seed, the rest held out; both
    /// in ascending order.
    pub fn split(&self, n: usize) -> (Vec<usize>, Vec<usize>) {
        let train = ((n as f64 * (1.0 - self.holdout_fraction)) + 1e-9).floor() as usize;
        let mut order: Vec<usize> = (0..n).collect();
        order.shuffle(&mut epoch_rng(self.seed, 0, 3));
        let (mut train, mut held) = (order[..train.min(n)].to_vec(), order[train.min(n)..].to_vec());
        train.sort_unstable();
        held.sort_unstable();
        (train, held)
    }
}

/// A trained BC policy: the network, TOTO's normalisation statistics, and what it was trained
/// on (`meta`: encoder identity, dataset, ... as the caller describes them).
pub struct BcPolicy {
    net: Mlp,
    pub inp: Stats,
    pub out: Stats,
    pub config: BcConfig,
    pub meta: serde_json::Value,
    device: Device,
}

/// Saved beside the weights as `policy.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct PolicyFile {
    format: String,
    config: BcConfig,
    in_dim: usize,
    out_dim: usize,
    meta: serde_json::Value,
}

const FORMAT: &str = "asolv-bc-policy-v1";

/// Where training stands, `progress.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainProgress {
    pub config: BcConfig,
    pub samples: usize,
    pub epochs_done: usize,
    /// Mean training loss of each finished epoch.
    pub losses: Vec<f32>,
    /// Mean loss on the held-out windows after each finished epoch (empty without any).
    #[serde(default)]
    pub holdout_losses: Vec<f32>,
}

impl BcPolicy {
    fn build(loader: &mut ParamLoader, config: &BcConfig, in_dim: usize) -> Mlp {
        Mlp::build(loader, in_dim, config.hidden, 7 * config.horizon, WeightInit::XavierNormal, 1)
    }

    fn state_dict(&self) -> StateDict {
        let mut dict = StateDict::default();
        for (name, shape, values) in self.net.named_params() {
            dict.insert(name, HostTensor::f32(shape, values));
        }
        stats_tensors("inp", &self.inp, &mut dict);
        stats_tensors("out", &self.out, &mut dict);
        dict
    }

    /// `DIR/policy.safetensors` (TOTO's parameter and buffer names) + `DIR/policy.json`.
    pub fn save(&self, dir: &Path) -> Result<(), PolicyError> {
        std::fs::create_dir_all(dir).map_err(|e| checkpoint_err(dir, e))?;
        self.save_weights(&dir.join("policy.safetensors"))?;
        let file = PolicyFile { format: FORMAT.into(), config: self.config.clone(), in_dim: self.in_dim(), out_dim: self.out.dim(), meta: self.meta.clone() };
        let text = serde_json::to_string_pretty(&file).map_err(|e| PolicyError::Invalid(e.to_string()))?;
        Ok(write_atomic(&dir.join("policy.json"), text.as_bytes())?)
    }

    fn save_weights(&self, path: &Path) -> Result<(), PolicyError> {
        Ok(safetensors_io::write(path, &self.state_dict(), HashMap::from([("format".to_string(), FORMAT.to_string())]))?)
    }

    pub fn load(dir: &Path, device: &Device) -> Result<Self, PolicyError> {
        let path = dir.join("policy.json");
        let text = std::fs::read_to_string(&path).map_err(|e| checkpoint_err(&path, e))?;
        Self::load_from(dir, &text, device)
    }

    pub(crate) fn load_from(dir: &Path, text: &str, device: &Device) -> Result<Self, PolicyError> {
        let path = dir.join("policy.json");
        let file: PolicyFile = serde_json::from_str(text).map_err(|e| PolicyError::Checkpoint { path: path.clone(), reason: e.to_string() })?;
        if file.format != FORMAT {
            return Err(PolicyError::Checkpoint { path, reason: format!("format {}, expected {FORMAT}", file.format) });
        }
        if file.out_dim != 7 * file.config.horizon {
            return Err(PolicyError::Checkpoint { path, reason: format!("{} outputs for horizon {}", file.out_dim, file.config.horizon) });
        }
        Self::load_weights(&dir.join("policy.safetensors"), file.config, file.in_dim, file.meta, device)
    }

    fn load_weights(path: &Path, config: BcConfig, in_dim: usize, meta: serde_json::Value, device: &Device) -> Result<Self, PolicyError> {
        let dict = StateDict::load(path)?;
        let out_dim = 7 * config.horizon;
        let mut loader = ParamLoader::from_dict(&dict, device);
        let net = Self::build(&mut loader, &config, in_dim);
        let inp = load_stats(&mut loader, "inp", in_dim);
        let out = load_stats(&mut loader, "out", out_dim);
        loader.finish().map_err(|error| PolicyError::Load { path: path.to_owned(), error })?;
        check_stats(path, &[&inp, &out])?;
        Ok(BcPolicy { net, inp, out, config, meta, device: device.clone() })
    }
}

impl Policy for BcPolicy {
    fn in_dim(&self) -> usize {
        self.inp.dim()
    }

    fn horizon(&self) -> usize {
        self.config.horizon
    }

    fn meta(&self) -> &serde_json::Value {
        &self.meta
    }

    /// Actions for a batch of observations: (B, in_dim) -> (B, H, 7) flattened.
    fn predict(&self, observations: &[f32]) -> Result<Vec<f32>, PolicyError> {
        let x = crate::observation_batch(observations, &self.inp, &self.device)?;
        let h = self.net.forward::<ChaCha8Rng>(x, None);
        Ok(crate::floats(denormalise(h, &self.out, &self.device)))
    }
}

pub(crate) fn normalise(x: &[f32], s: &Stats) -> Vec<f32> {
    let d = s.dim();
    x.iter().enumerate().map(|(i, &v)| (v - s.mean[i % d]) / s.std[i % d]).collect()
}

/// `out_mean + out_std * h`, broadcast over the batch.
fn denormalise(h: Tensor<2>, s: &Stats, device: &Device) -> Tensor<2> {
    let d = s.dim();
    let mean = Tensor::<2>::from_data(TensorData::new(s.mean.clone(), [1, d]), device);
    let std = Tensor::<2>::from_data(TensorData::new(s.std.clone(), [1, d]), device);
    h * std + mean
}

/// Seeds of epoch `e`'s shuffle and dropout generators.
fn epoch_rng(seed: u64, epoch: usize, stream: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream * 1_000_003 + epoch as u64);
    rng
}

fn epoch_file(dir: &Path, epoch: usize, ext: &str) -> PathBuf {
    dir.join(format!("epoch_{epoch:04}.{ext}"))
}

/// What training reports after each epoch.
pub struct EpochReport {
    pub epoch: usize,
    pub epochs: usize,
    pub loss: f32,
    pub holdout_loss: Option<f32>,
}

/// Trains (or, with a checkpoint folder holding a run with the same settings and samples,
/// resumes) a BC policy. `device` is a plain device; training runs on its autodiff form.
pub fn train_bc(
    samples: &Samples,
    config: &BcConfig,
    meta: serde_json::Value,
    checkpoint: Option<&Path>,
    device: &Device,
    mut on_epoch: impl FnMut(&EpochReport),
) -> Result<(BcPolicy, TrainProgress), PolicyError> {
    if samples.out_dim != 7 * config.horizon {
        return Err(PolicyError::Invalid(format!("labels of {} values, horizon {} needs {}", samples.out_dim, config.horizon, 7 * config.horizon)));
    }
    if config.batch_size == 0 || config.hidden == 0 || !(0.0..1.0).contains(&config.dropout) {
        return Err(PolicyError::Invalid(format!("invalid settings {config:?}")));
    }
    if !(0.0..1.0).contains(&config.holdout_fraction) {
        return Err(PolicyError::Invalid(format!("held-out fraction {} is not in [0, 1)", config.holdout_fraction)));
    }
    let ad = device.clone().autodiff();
    let (in_dim, out_dim, n) = (samples.in_dim, samples.out_dim, samples.len());
    // TOTO's statistics are of the whole dataset, held-out windows included.
    let inp = Stats::of(&samples.inputs, in_dim, config.unbiased_std);
    let out = Stats::of(&samples.labels, out_dim, config.unbiased_std);
    let x_all = normalise(&samples.inputs, &inp);
    let (train, held_out) = config.split(n);
    if train.is_empty() {
        return Err(PolicyError::Invalid(format!("{n} windows leave none to train on with {} held out", config.holdout_fraction)));
    }

    let mut progress = TrainProgress { config: config.clone(), samples: n, epochs_done: 0, losses: vec![], holdout_losses: vec![] };
    let mut optim: ModuleOptimizer = adam();
    let mut net = BcPolicy::build(&mut ParamLoader::random(config.seed, &ad), config, in_dim);
    if let Some(dir) = checkpoint {
        std::fs::create_dir_all(dir).map_err(|e| checkpoint_err(dir, e))?;
        if let Some(found) = read_progress(dir)? {
            if found.config != *config || found.samples != n {
                return Err(checkpoint_err(dir, format!("holds a run with other settings or data ({:?}, {} samples); use another folder", found.config, found.samples)));
            }
            if found.epochs_done > 0 {
                let e = found.epochs_done - 1;
                let policy = BcPolicy::load_weights(&epoch_file(dir, e, "safetensors"), config.clone(), in_dim, meta.clone(), &ad)?;
                net = policy.net;
                optim = optim.load(epoch_file(dir, e, "optim")).map_err(|err| checkpoint_err(&epoch_file(dir, e, "optim"), format!("{err:?}")))?;
            }
            progress = found;
        }
    }

    let mean = Tensor::<2>::from_data(TensorData::new(out.mean.clone(), [1, out_dim]), &ad);
    let std = Tensor::<2>::from_data(TensorData::new(out.std.clone(), [1, out_dim]), &ad);
    let batch_of = |batch: &[usize]| {
        let b = batch.len();
        let x = Tensor::<2>::from_data(TensorData::new(gather_rows(&x_all, in_dim, batch), [b, in_dim]), &ad);
        let y = Tensor::<2>::from_data(TensorData::new(gather_rows(&samples.labels, out_dim, batch), [b, out_dim]), &ad);
        (x, y)
    };
    let mut order = train.clone();
    for epoch in progress.epochs_done..config.epochs {
        order.clone_from(&train);
        order.shuffle(&mut epoch_rng(config.seed, epoch, 1));
        let mut dropout_rng = epoch_rng(config.seed, epoch, 2);
        let (mut sum, mut count) = (0f64, 0usize);
        for (step, batch) in order.chunks(config.batch_size).enumerate() {
            let b = batch.len();
            let (x, y) = batch_of(batch);
            let h = net.forward(x, Some(Dropout { prob: config.dropout, rng: &mut dropout_rng }));
            let pred = h * std.clone() + mean.clone();
            let loss = (pred - y).powf_scalar(2.0).mean();
            let value: f32 = loss.clone().into_scalar();
            if !value.is_finite() {
                return Err(PolicyError::Diverged { epoch, step, loss: value });
            }
            let grads = GradientsParams::from_grads(loss.backward(), &net);
            net = optim.step(config.lr, net, grads);
            sum += value as f64 * b as f64;
            count += b;
        }
        let loss = (sum / count as f64) as f32;
        // Dropout off and no gradient taken, as TOTO's `agent.eval` under torch.no_grad().
        let holdout_loss = (!held_out.is_empty()).then(|| {
            let sum: f64 = held_out
                .chunks(config.batch_size)
                .map(|batch| {
                    let (x, y) = batch_of(batch);
                    let pred = net.forward::<ChaCha8Rng>(x, None).detach() * std.clone() + mean.clone();
                    (pred - y).powf_scalar(2.0).mean().into_scalar::<f32>() as f64 * batch.len() as f64
                })
                .sum();
            (sum / held_out.len() as f64) as f32
        });
        progress.epochs_done = epoch + 1;
        progress.losses.push(loss);
        progress.holdout_losses.extend(holdout_loss);
        if let Some(dir) = checkpoint {
            let policy = BcPolicy { net: net.clone(), inp: inp.clone(), out: out.clone(), config: config.clone(), meta: meta.clone(), device: ad.clone() };
            save_epoch(dir, &policy, &optim, &progress)?;
        }
        on_epoch(&EpochReport { epoch: epoch + 1, epochs: config.epochs, loss, holdout_loss });
    }
    let policy = BcPolicy { net: net.valid(), inp, out, config: config.clone(), meta, device: device.clone() };
    Ok((policy, progress))
}

fn read_progress(dir: &Path) -> Result<Option<TrainProgress>, PolicyError> {
    let path = dir.join("progress.json");
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).map_err(|e| checkpoint_err(&path, e))?;
    serde_json::from_str(&text).map(Some).map_err(|e| checkpoint_err(&path, e))
}

fn save_epoch(dir: &Path, policy: &BcPolicy, optim: &ModuleOptimizer, progress: &TrainProgress) -> Result<(), PolicyError> {
    let e = progress.epochs_done - 1;
    policy.save_weights(&epoch_file(dir, e, "safetensors"))?;
    save_optimizer(optim, &epoch_file(dir, e, "optim"))?;
    let text = serde_json::to_string_pretty(progress).map_err(|err| PolicyError::Invalid(err.to_string()))?;
    write_atomic(&dir.join("progress.json"), text.as_bytes())?;
    // The previous epoch's files are no longer needed once progress.json points past them.
    if e > 0 {
        let _ = std::fs::remove_file(epoch_file(dir, e - 1, "safetensors"));
        let _ = std::fs::remove_file(epoch_file(dir, e - 1, "optim"));
    }
    Ok(())
}
