//! Implicit Q-learning (Kostrikov et al., 2022) with d3rlpy's defaults (DESIGN §7): twin Q
//! networks with Polyak-averaged targets (tau 0.005), a value network fitted by expectile
//! regression (expectile 0.7) to the smaller target Q, Q fitted to `r + gamma (1 - done) V(s')`
//! (gamma 0.99), and a Gaussian actor (mean `tanh(mu(s))`, a state-independent log-std clamped
//! to [-5, 2]) trained by advantage-weighted regression with weights `exp(3 (Q - V))` clipped at
//! 100; MLPs [256, 256], Adam 3e-4 for all three, batch 256, PyTorch's default initialisation.
//!
//! asolv's choices where the task needs them (TOTO ships no IQL):
//! - Actions are H-step chunks (7H values), as BC's, so both policies run the same way: a
//!   transition goes from the observation at step t to the one at t + H, with the chunk
//!   `actions[t..t+H]` and reward `rewards[t+H-1] / 100` (the fraction of spheres in the container
//!   after the chunk). All trajectories are used, successful or not.
//! - `done` is 1 when the episode ended by reaching reward 100 within the chunk (a true terminal);
//!   a chunk that hits the 2000-step horizon is a time-out and is left out (no next observation,
//!   and it must not be treated as terminal).
//! - Observations are standardised with TOTO's statistics, as for BC; d3rlpy's cosine learning
//!   rate schedule for the actor is not used (constant 3e-4).
//!
//! Training is deterministic and resumable like BC's: the batches of block b (every
//! `checkpoint_every` steps) come from a generator seeded by (seed, b), and the checkpoint at the
//! end of each block holds all networks and optimizer states.

use std::collections::HashMap;
use std::path::Path;

use asolv_encoders::weights::{Init, ParamLoader};
use asolv_formats::{HostTensor, StateDict, safetensors_io, write_atomic};
use burn::module::{Module, Param, ParamId};
use asolv_encoders::training::adam::adam;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::bc::normalise;
use crate::checkpoint::{check_stats, checkpoint_err, gather_rows, load_stats, save_optimizer, stats_tensors};
use crate::mlp::{Mlp, WeightInit};
use crate::norm::Stats;
use crate::samples::Trajectory;
use crate::{Policy, PolicyError};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IqlConfig {
    pub horizon: usize,
    pub hidden: usize,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub batch_size: usize,
    pub gamma: f32,
    pub tau: f32,
    pub expectile: f32,
    /// Inverse temperature of the advantage weights.
    pub beta: f32,
    pub max_weight: f32,
    pub steps: usize,
    pub checkpoint_every: usize,
    pub seed: u64,
}

impl Default for IqlConfig {
    fn default() -> Self {
        IqlConfig {
            horizon: 10,
            hidden: 256,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            batch_size: 256,
            gamma: 0.99,
            tau: 0.005,
            expectile: 0.7,
            beta: 3.0,
            max_weight: 100.0,
            steps: 100_000,
            checkpoint_every: 5_000,
            seed: 0,
        }
    }
}

/// (s, A, r, s', done) with chunk actions A, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Transitions {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub dones: Vec<f32>,
}

impl Transitions {
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
}

/// The chunk transitions of all trajectories (see the module notes). Needs observations at
/// every H-th step: the trajectories' stride must divide H.
pub fn iql_transitions(trajectories: &[Trajectory], horizon: usize) -> Result<Transitions, PolicyError> {
    let Some(first) = trajectories.first() else { return Err(PolicyError::Invalid("no trajectories".into())) };
    let d = first.obs_dim;
    let mut t = Transitions { obs_dim: d, act_dim: 7 * horizon, obs: vec![], actions: vec![], rewards: vec![], next_obs: vec![], dones: vec![] };
    for (i, tr) in trajectories.iter().enumerate() {
        if horizon == 0 || tr.stride == 0 || horizon % tr.stride != 0 || tr.obs_dim != d {
            return Err(PolicyError::Invalid(format!("trajectory {i}: stride {} and {} observation values do not suit horizon {horizon}", tr.stride, tr.obs_dim)));
        }
        let mut step = 0;
        while step + horizon <= tr.len() {
            let end = step + horizon;
            let reward = tr.rewards[end - 1];
            let done = tr.rewards[step..end].iter().any(|&r| r >= 100.0);
            if !done && end >= tr.len() {
                break; // time-out: no next observation
            }
            t.obs.extend_from_slice(tr.observation(step));
            t.actions.extend(tr.actions[step..end].iter().flatten());
            t.rewards.push(reward / 100.0);
            t.dones.push(if done { 1.0 } else { 0.0 });
            if done {
                t.next_obs.extend_from_slice(tr.observation(step));
                break;
            }
            t.next_obs.extend_from_slice(tr.observation(end));
            step = end;
        }
    }
    if t.is_empty() {
        return Err(PolicyError::Invalid(format!("no transitions of {horizon} steps")));
    }
    Ok(t)
}

/// Expectile regression: `mean(|tau - 1(diff < 0)| * diff^2)` with `diff = target - prediction`.
pub fn expectile_loss(diff: Tensor<2>, expectile: f32) -> Tensor<1> {
    let weight = diff.clone().lower_elem(0.0).float() * (1.0 - 2.0 * expectile) + expectile;
    (weight * diff.powf_scalar(2.0)).mean()
}

/// The Gaussian actor: mean `tanh(mu(s))`, log-std a parameter.
#[derive(Module, Debug)]
struct Actor {
    mu: Mlp,
    log_std: Param<Tensor<1>>,
}

const LOG_STD: (f32, f32) = (-5.0, 2.0);

impl Actor {
    fn build(l: &mut ParamLoader, obs: usize, hidden: usize, act: usize) -> Actor {
        let mu = l.scope("actor", |l| Mlp::build(l, obs, hidden, act, WeightInit::TorchDefault, 100));
        let v = l.tensor("actor.log_std", [act], Init::Zeros);
        let v = if l.device().is_autodiff() { v.require_grad() } else { v };
        Actor { mu, log_std: Param::initialized(ParamId::from(120), v) }
    }

    /// (B, obs) -> (mean (B, act), log-std (1, act)).
    fn forward(&self, s: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let mean = self.mu.forward::<ChaCha8Rng>(s, None).tanh();
        let log_std = self.log_std.val().clamp(LOG_STD.0, LOG_STD.1).unsqueeze_dim(0);
        (mean, log_std)
    }
}

/// Gaussian log-density of `a`, summed over the action dimensions: (B, 1).
fn log_prob(a: Tensor<2>, mean: Tensor<2>, log_std: Tensor<2>) -> Tensor<2> {
    let z = (a - mean) / log_std.clone().exp();
    let half_log_2pi = 0.5 * (2.0 * std::f32::consts::PI).ln();
    (z.powf_scalar(2.0) * -0.5 - log_std - half_log_2pi).sum_dim(1)
}

/// Q(s, a) and V(s).
#[derive(Module, Debug)]
struct Critics {
    q1: Mlp,
    q2: Mlp,
}

fn cat(a: Tensor<2>, b: Tensor<2>) -> Tensor<2> {
    Tensor::cat(vec![a, b], 1)
}

pub struct IqlPolicy {
    actor: Actor,
    pub inp: Stats,
    pub config: IqlConfig,
    pub meta: serde_json::Value,
    device: Device,
}

/// Everything IQL trains, on the autodiff device.
struct Learner {
    actor: Actor,
    critics: Critics,
    targets: Critics,
    value: Mlp,
}

impl Learner {
    fn build(l: &mut ParamLoader, obs: usize, act: usize, hidden: usize) -> Learner {
        let q = |l: &mut ParamLoader, name: &str, id: u64| l.scope(name, |l| Mlp::build(l, obs + act, hidden, 1, WeightInit::TorchDefault, id));
        let critics = Critics { q1: q(l, "q1", 1), q2: q(l, "q2", 11) };
        let targets = Critics { q1: q(l, "q1_target", 21), q2: q(l, "q2_target", 31) };
        let value = l.scope("value", |l| Mlp::build(l, obs, hidden, 1, WeightInit::TorchDefault, 41));
        let actor = Actor::build(l, obs, hidden, act);
        Learner { actor, critics, targets, value }
    }

    fn state_dict(&self) -> StateDict {
        let mut dict = StateDict::default();
        let mut put = |prefix: &str, m: &Mlp| {
            for (name, shape, v) in m.named_params() {
                dict.insert(format!("{prefix}.{name}"), HostTensor::f32(shape, v));
            }
        };
        put("q1", &self.critics.q1);
        put("q2", &self.critics.q2);
        put("q1_target", &self.targets.q1);
        put("q2_target", &self.targets.q2);
        put("value", &self.value);
        put("actor", &self.actor.mu);
        let ls = self.actor.log_std.val();
        let shape = ls.dims().to_vec();
        dict.insert("actor.log_std".to_string(), HostTensor::f32(shape, ls.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32")));
        dict
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IqlProgress {
    pub config: IqlConfig,
    pub transitions: usize,
    pub steps_done: usize,
    /// Mean (value, Q, actor) losses of each finished block.
    pub losses: Vec<[f32; 3]>,
}

const FORMAT: &str = "asolv-iql-policy-v1";

#[derive(Serialize, Deserialize)]
struct PolicyFile {
    format: String,
    config: IqlConfig,
    in_dim: usize,
    meta: serde_json::Value,
}

/// Trains (or resumes, from `checkpoint`) IQL on chunk transitions.
pub fn train_iql(
    data: &Transitions,
    config: &IqlConfig,
    meta: serde_json::Value,
    checkpoint: Option<&Path>,
    device: &Device,
    mut on_block: impl FnMut(&IqlProgress),
) -> Result<(IqlPolicy, IqlProgress), PolicyError> {
    if data.act_dim != 7 * config.horizon {
        return Err(PolicyError::Invalid(format!("chunks of {} values, horizon {} needs {}", data.act_dim, config.horizon, 7 * config.horizon)));
    }
    if config.batch_size == 0 || config.checkpoint_every == 0 || config.hidden == 0 {
        return Err(PolicyError::Invalid(format!("invalid settings {config:?}")));
    }
    let ad = device.clone().autodiff();
    let (d, a, n) = (data.obs_dim, data.act_dim, data.len());
    // The population std, as this IQL has always normalised (TOTO has no IQL to follow).
    let inp = Stats::of(&data.obs, d, false);
    let (obs, next_obs) = (normalise(&data.obs, &inp), normalise(&data.next_obs, &inp));

    let mut l = Learner::build(&mut ParamLoader::random(config.seed, &ad), d, a, config.hidden);
    // Targets start as copies of the critics.
    l.targets = Critics { q1: l.targets.q1.soft_update(&l.critics.q1, 1.0), q2: l.targets.q2.soft_update(&l.critics.q2, 1.0) };
    let (mut actor_opt, mut critic_opt, mut value_opt) = (adam(), adam(), adam());
    let (actor_lr, critic_lr) = (config.actor_lr, config.critic_lr);
    let mut progress = IqlProgress { config: config.clone(), transitions: n, steps_done: 0, losses: vec![] };
    if let Some(dir) = checkpoint {
        std::fs::create_dir_all(dir).map_err(|e| checkpoint_err(dir, e))?;
        let path = dir.join("progress.json");
        if path.exists() {
            let text = std::fs::read_to_string(&path).map_err(|e| checkpoint_err(&path, e))?;
            let found: IqlProgress = serde_json::from_str(&text).map_err(|e| checkpoint_err(&path, e))?;
            if found.config != *config || found.transitions != n {
                return Err(checkpoint_err(dir, "holds a run with other settings or data; use another folder"));
            }
            if found.steps_done > 0 {
                let dict = StateDict::load(&dir.join("learner.safetensors"))?;
                let mut loader = ParamLoader::from_dict(&dict, &ad);
                l = Learner::build(&mut loader, d, a, config.hidden);
                loader.finish().map_err(|error| PolicyError::Load { path: dir.join("learner.safetensors"), error })?;
                // Targets are not trained: rebuilt, they must not require gradients.
                l.targets = Critics { q1: l.targets.q1.soft_update(&l.targets.q1, 0.0), q2: l.targets.q2.soft_update(&l.targets.q2, 0.0) };
                let load = |o: ModuleOptimizer, name: &str| o.load(dir.join(name)).map_err(|e| checkpoint_err(&dir.join(name), format!("{e:?}")));
                actor_opt = load(actor_opt, "actor.optim")?;
                critic_opt = load(critic_opt, "critic.optim")?;
                value_opt = load(value_opt, "value.optim")?;
            }
            progress = found;
        }
    }

    let b = config.batch_size;
    let t = |v: Vec<f32>, cols: usize| Tensor::<2>::from_data(TensorData::new(v, [b, cols]), &ad);
    while progress.steps_done < config.steps {
        let block = progress.steps_done / config.checkpoint_every;
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        rng.set_stream(block as u64 + 1);
        let end = ((block + 1) * config.checkpoint_every).min(config.steps);
        let mut sums = [0f64; 3];
        let steps = end - progress.steps_done;
        for _ in progress.steps_done..end {
            let idx: Vec<usize> = (0..config.batch_size).map(|_| rng.random_range(0..n)).collect();
            let s = t(gather_rows(&obs, d, &idx), d);
            let s2 = t(gather_rows(&next_obs, d, &idx), d);
            let act = t(gather_rows(&data.actions, a, &idx), a);
            let r = t(gather_rows(&data.rewards, 1, &idx), 1);
            let done = t(gather_rows(&data.dones, 1, &idx), 1);
            let sa = cat(s.clone(), act.clone());
            let q_target = l.targets.q1.forward::<ChaCha8Rng>(sa.clone(), None).min_pair(l.targets.q2.forward::<ChaCha8Rng>(sa.clone(), None)).detach();

            // Value: expectile regression towards min target Q.
            let v = l.value.forward::<ChaCha8Rng>(s.clone(), None);
            let value_loss = expectile_loss(q_target.clone() - v, config.expectile);
            let vl: f32 = value_loss.clone().into_scalar();
            let grads = GradientsParams::from_grads(value_loss.backward(), &l.value);
            l.value = value_opt.step(critic_lr, l.value, grads);

            // Critics: towards r + gamma (1 - done) V(s').
            let v_next = l.value.forward::<ChaCha8Rng>(s2, None).detach();
            let y = r + (done.neg() + 1.0) * v_next * config.gamma;
            let q1 = l.critics.q1.forward::<ChaCha8Rng>(sa.clone(), None);
            let q2 = l.critics.q2.forward::<ChaCha8Rng>(sa, None);
            let q_loss = (q1 - y.clone()).powf_scalar(2.0).mean() + (q2 - y).powf_scalar(2.0).mean();
            let ql: f32 = q_loss.clone().into_scalar();
            let grads = GradientsParams::from_grads(q_loss.backward(), &l.critics);
            l.critics = critic_opt.step(critic_lr, l.critics, grads);

            // Actor: advantage-weighted log-likelihood of the data's chunks.
            let v_now = l.value.forward::<ChaCha8Rng>(s.clone(), None).detach();
            let w = ((q_target - v_now) * config.beta).exp().clamp_max(config.max_weight).detach();
            let (mean, log_std) = l.actor.forward(s);
            let actor_loss = (w * log_prob(act, mean, log_std)).mean().neg();
            let al: f32 = actor_loss.clone().into_scalar();
            let grads = GradientsParams::from_grads(actor_loss.backward(), &l.actor);
            l.actor = actor_opt.step(actor_lr, l.actor, grads);

            l.targets = Critics { q1: l.targets.q1.soft_update(&l.critics.q1, config.tau), q2: l.targets.q2.soft_update(&l.critics.q2, config.tau) };
            for (k, x) in [vl, ql, al].into_iter().enumerate() {
                if !x.is_finite() {
                    return Err(PolicyError::Diverged { epoch: block, step: progress.steps_done, loss: x });
                }
                sums[k] += x as f64;
            }
        }
        progress.steps_done = end;
        progress.losses.push(sums.map(|x| (x / steps as f64) as f32));
        if let Some(dir) = checkpoint {
            safetensors_io::write(&dir.join("learner.safetensors"), &l.state_dict(), HashMap::new())?;
            for (o, name) in [(&actor_opt, "actor.optim"), (&critic_opt, "critic.optim"), (&value_opt, "value.optim")] {
                save_optimizer(o, &dir.join(name))?;
            }
            let text = serde_json::to_string_pretty(&progress).map_err(|e| PolicyError::Invalid(e.to_string()))?;
            write_atomic(&dir.join("progress.json"), text.as_bytes())?;
        }
        on_block(&progress);
    }
    let policy = IqlPolicy { actor: l.actor.valid(), inp, config: config.clone(), meta, device: device.clone() };
    Ok((policy, progress))
}

impl IqlPolicy {
    fn state_dict(&self) -> StateDict {
        let mut dict = StateDict::default();
        for (name, shape, v) in self.actor.mu.named_params() {
            dict.insert(format!("actor.{name}"), HostTensor::f32(shape, v));
        }
        let ls = self.actor.log_std.val();
        dict.insert("actor.log_std", HostTensor::f32(ls.dims().to_vec(), crate::floats(ls)));
        stats_tensors("inp", &self.inp, &mut dict);
        dict
    }

    /// `DIR/policy.safetensors` (the actor and input statistics) + `DIR/policy.json`.
    pub fn save(&self, dir: &Path) -> Result<(), PolicyError> {
        std::fs::create_dir_all(dir).map_err(|e| checkpoint_err(dir, e))?;
        safetensors_io::write(&dir.join("policy.safetensors"), &self.state_dict(), HashMap::from([("format".to_string(), FORMAT.to_string())]))?;
        let file = PolicyFile { format: FORMAT.into(), config: self.config.clone(), in_dim: self.inp.dim(), meta: self.meta.clone() };
        let text = serde_json::to_string_pretty(&file).map_err(|e| PolicyError::Invalid(e.to_string()))?;
        Ok(write_atomic(&dir.join("policy.json"), text.as_bytes())?)
    }

    /// Loads from a folder whose `policy.json` says IQL (see [`crate::load_policy`]).
    pub(crate) fn load(dir: &Path, text: &str, device: &Device) -> Result<Self, PolicyError> {
        let json = dir.join("policy.json");
        let file: PolicyFile = serde_json::from_str(text).map_err(|e| checkpoint_err(&json, e))?;
        let path = dir.join("policy.safetensors");
        let dict = StateDict::load(&path)?;
        let mut l = ParamLoader::from_dict(&dict, device);
        let (d, a) = (file.in_dim, 7 * file.config.horizon);
        let actor = Actor::build(&mut l, d, file.config.hidden, a);
        let inp = load_stats(&mut l, "inp", d);
        l.finish().map_err(|error| PolicyError::Load { path: path.clone(), error })?;
        check_stats(&path, &[&inp])?;
        Ok(IqlPolicy { actor, inp, config: file.config, meta: file.meta, device: device.clone() })
    }

    pub fn is_format(text: &str) -> bool {
        serde_json::from_str::<serde_json::Value>(text).ok().and_then(|v| v.get("format").and_then(|f| f.as_str().map(|s| s == FORMAT))).unwrap_or(false)
    }
}

impl Policy for IqlPolicy {
    fn in_dim(&self) -> usize {
        self.inp.dim()
    }

    fn horizon(&self) -> usize {
        self.config.horizon
    }

    fn meta(&self) -> &serde_json::Value {
        &self.meta
    }

    /// The actor's mean chunk, `tanh(mu(s))`.
    fn predict(&self, observations: &[f32]) -> Result<Vec<f32>, PolicyError> {
        let (mean, _) = self.actor.forward(crate::observation_batch(observations, &self.inp, &self.device)?);
        Ok(crate::floats(mean))
    }
}
