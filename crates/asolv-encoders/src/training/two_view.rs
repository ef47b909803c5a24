//! What the two-view baselines' trainers (BYOL, MoCo) share: the progress record a run keeps
//! in its checkpoint folder, where a run starts or resumes, each step's random draws, and what
//! a step leaves behind (the checkpoint and the weights file, every `checkpoint_every` steps).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use asolv_formats::{StateDict, safetensors_io};
use burn::optim::ModuleOptimizer;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use super::checkpoint::{Resume, checkpoint_err, resume_point, save_checkpoint};
use crate::EncoderError;

/// `DIR/checkpoint/progress.json` of a run with settings `C`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunProgress<C> {
    pub config: C,
    pub data: String,
    pub steps_done: usize,
    pub losses: Vec<f32>,
    pub seconds: f64,
}

/// One finished step, for a progress bar.
pub struct RunStep {
    pub step: usize,
    pub steps: usize,
    pub loss: f32,
}

/// A step's random generator, from (seed, step) alone; `salt` keeps methods' draws apart.
pub(crate) fn step_rng(seed: u64, salt: u64, step: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ salt);
    rng.set_stream(step as u64 + 1);
    rng
}

/// A run in `DIR` ([`start`]): where its checkpoints go, which weights file it writes and how
/// often, and the clock.
pub(crate) struct Run<'a> {
    pub ckpt: PathBuf,
    pub weights: PathBuf,
    /// The metadata key of the run's settings in the weights file (`byol_config`).
    pub config_key: &'static str,
    pub metadata: &'a HashMap<String, String>,
    pub every: usize,
    pub steps: usize,
    started: Instant,
    seconds_before: f64,
}

/// Where the run into `dir` starts: afresh (no dict, a `fresh` optimizer, no progress), or,
/// with `resume` and a run of the same settings and data already there, at its last
/// checkpoint (its dict, optimizer and progress). A run already there is an error without
/// `resume`, rather than overwritten.
#[allow(clippy::too_many_arguments)]
pub(crate) fn start<'a, C: Serialize + DeserializeOwned + PartialEq + Clone>(dir: &Path, weights_file: &str, config_key: &'static str, metadata: &'a HashMap<String, String>, config: &C, data: &str, (every, steps): (usize, usize), resume: bool, fresh: impl Fn() -> ModuleOptimizer) -> Result<(Run<'a>, Option<StateDict>, ModuleOptimizer, RunProgress<C>), EncoderError> {
    let ckpt = dir.join("checkpoint");
    std::fs::create_dir_all(&ckpt).map_err(|e| checkpoint_err(&ckpt, e))?;
    let same_run = |found: &RunProgress<C>| if found.config == *config && found.data == data { Ok(()) } else { Err(found.data.clone()) };
    let (init, optim, progress) = match resume_point(&ckpt, resume, same_run, |p: &RunProgress<C>| p.steps_done, fresh())? {
        Resume::At(found, all, optim) => (Some(all), optim, found),
        Resume::Started(_) | Resume::Fresh => (None, fresh(), RunProgress { config: config.clone(), data: data.to_string(), steps_done: 0, losses: vec![], seconds: 0.0 }),
    };
    let run = Run { ckpt, weights: dir.join(weights_file), config_key, metadata, every, steps, started: Instant::now(), seconds_before: progress.seconds };
    Ok((run, init, optim, progress))
}

impl Run<'_> {
    /// Records step `step`'s loss; at a checkpoint (every `every` steps and the last) writes
    /// the run's `state`, the optimizer and the progress, then the weights file (`weights`,
    /// with the metadata, the settings and the steps done). A loss that is not finite stops
    /// the run.
    pub fn end_step<C: Serialize>(&self, progress: &mut RunProgress<C>, step: usize, loss: f32, optim: &ModuleOptimizer, state: impl FnOnce() -> StateDict, weights: impl FnOnce() -> StateDict) -> Result<RunStep, EncoderError> {
        if !loss.is_finite() {
            return Err(EncoderError::Diverged { step, loss });
        }
        progress.steps_done = step + 1;
        progress.losses.push(loss);
        progress.seconds = self.seconds_before + self.started.elapsed().as_secs_f64();
        if progress.steps_done % self.every == 0 || progress.steps_done == self.steps {
            save_checkpoint(&self.ckpt, progress.steps_done, &state(), optim, progress)?;
            let mut meta = self.metadata.clone();
            meta.insert(self.config_key.into(), serde_json::to_string(&progress.config).expect("serialisable"));
            meta.insert("steps".into(), progress.steps_done.to_string());
            safetensors_io::write(&self.weights, &weights(), meta)?;
        }
        Ok(RunStep { step: step + 1, steps: self.steps, loss })
    }
}

/// Asserts that `loss`'s gradient at `values` (shape `shape`, on an autodiff device) is its
/// central finite difference within `tolerance`: the two-view losses' gradient check.
#[cfg(test)]
pub(crate) fn assert_gradient_matches(values: &[f32], shape: [usize; 2], tolerance: f64, loss: impl Fn(burn::tensor::Tensor<2>) -> burn::tensor::Tensor<1>) {
    use burn::tensor::{Device, Tensor, TensorData};
    let device = Device::flex().autodiff();
    let at = |v: Vec<f32>| Tensor::<2>::from_data(TensorData::new(v, shape), &device);
    let x = at(values.to_vec()).require_grad();
    let grads = loss(x.clone()).backward();
    let g = crate::encoder::read_floats(x.grad(&grads).expect("a gradient")).expect("f32");
    let f = |v: Vec<f32>| loss(at(v)).into_scalar::<f32>() as f64;
    for i in 0..values.len() {
        let h = 1e-3;
        let (mut up, mut down) = (values.to_vec(), values.to_vec());
        up[i] += h;
        down[i] -= h;
        let fd = (f(up) - f(down)) / (2.0 * h as f64);
        assert!((fd - g[i] as f64).abs() < tolerance, "{i}: {fd} vs {}", g[i]);
    }
}
