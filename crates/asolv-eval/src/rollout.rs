//! Policies rolled out in many environments in lock-step: every H steps one batched
//! observation (one encoder call for all environments still running) and one batched policy
//! call; the H actions of each chunk are then played open-loop, the environments stepped in
//! parallel on all cores. A rollout ends at reward 100 or at the horizon (2000 steps); it
//! succeeds when its final reward is above 0 (the definition of TOTO's successful
//! demonstrations). A simulation that goes unstable ends that rollout as a failure, with the
//! reason recorded; the others continue.

use asolv_policy::Policy;
use asolv_policy::chunk::ChunkPlayer;
use asolv_sim::{InitialState, PourEnv, Renderer, Scene};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::EvalError;
use crate::repr::Representation;

#[derive(Debug, Clone)]
pub struct EvalConfig {
    /// Threads stepping the environments.
    pub workers: usize,
    /// Keep the first rollout's frames at each policy query (with slot masks for slot encoders).
    pub record_first: bool,
}

/// Where a rollout starts: a seed of TOTO's reset distribution, or a given state (e.g. one of
/// TOTO's `init_positions.pickle`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Start {
    pub seed: Option<u64>,
    pub initial_state: InitialState,
}

impl Start {
    pub fn from_seeds(first: u64, n: usize) -> Vec<Start> {
        (first..first + n as u64).map(|s| Start { seed: Some(s), initial_state: InitialState::from_seed(s) }).collect()
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutResult {
    pub index: usize,
    pub start: Start,
    pub final_reward: f64,
    pub success: bool,
    pub length: usize,
    /// Why the rollout stopped early (an unstable simulation), if it did.
    pub error: Option<String>,
}

pub struct Evaluation {
    pub rollouts: Vec<RolloutResult>,
    /// The first rollout's frames at its policy queries (empty unless asked for), with a slot
    /// encoder's masks overlaid, each object's colour kept from frame to frame.
    pub first_frames: Vec<RgbImage>,
}

impl Evaluation {
    pub fn success_rate(&self) -> f64 {
        self.rollouts.iter().filter(|r| r.success).count() as f64 / self.rollouts.len().max(1) as f64
    }

    pub fn mean_reward(&self) -> f64 {
        self.rollouts.iter().map(|r| r.final_reward).sum::<f64>() / self.rollouts.len().max(1) as f64
    }
}

struct Running {
    env: PourEnv,
    player: ChunkPlayer,
    reward: f64,
    done: bool,
    error: Option<String>,
}

/// Plays H actions (or until done) in one environment.
fn play_chunk(r: &mut Running, horizon: usize) {
    for _ in 0..horizon {
        let a = r.player.next_action().map(|x| x as f64);
        match r.env.step(&a) {
            Ok(step) => {
                r.reward = step.reward;
                if step.done {
                    r.done = true;
                    return;
                }
            }
            Err(e) => {
                r.error = Some(e.to_string());
                r.done = true;
                return;
            }
        }
    }
}

/// Rolls `policy` out from every start. `progress(round, rounds)` after each policy query.
pub fn evaluate(
    policy: &dyn Policy,
    repr: &Representation,
    scene: &Scene,
    starts: &[Start],
    config: &EvalConfig,
    mut progress: impl FnMut(usize, usize),
) -> Result<Evaluation, EvalError> {
    if starts.is_empty() {
        return Err(EvalError::Invalid("no initial states to evaluate from".into()));
    }
    if policy.in_dim() != 7 + repr.dim() {
        return Err(EvalError::Invalid(format!(
            "the policy takes {} inputs, but joints + {} gives {}: was it trained on this representation?",
            policy.in_dim(),
            repr.name(),
            7 + repr.dim()
        )));
    }
    let mut running = Vec::with_capacity(starts.len());
    for s in starts {
        let mut env = PourEnv::new(scene)?;
        env.reset_to(&s.initial_state)?;
        running.push(Running { env, player: ChunkPlayer::default(), reward: 0.0, done: false, error: None });
    }
    let mut renderer = if repr.needs_frames() || config.record_first { Some(Renderer::task_camera(&running[0].env)?) } else { None };
    let horizon = policy.horizon();
    let rounds = asolv_sim::env::HORIZON.div_ceil(horizon);
    let workers = config.workers.max(1);
    let mut first_frames = Vec::new();
    let mut colours = crate::slot_colours::SlotColours::default();
    for round in 0..rounds {
        // While the first rollout runs it is the first active one.
        let record = config.record_first && !running[0].done;
        let mut active: Vec<&mut Running> = running.iter_mut().filter(|r| !r.done).collect();
        if active.is_empty() {
            break;
        }
        let mut envs: Vec<&mut PourEnv> = active.iter_mut().map(|r| &mut r.env).collect();
        let observed = repr.observe(&mut envs, renderer.as_mut(), record)?;
        if let Some(frame) = observed.first_frame {
            first_frames.push(match &observed.first_labels {
                Some(labels) => colours.overlay(&frame, labels),
                None => frame,
            });
        }
        let chunks = policy.predict(&observed.rows.concat())?;
        for (r, chunk) in active.iter_mut().zip(chunks.chunks_exact(7 * horizon)) {
            r.player.set_chunk(chunk);
        }
        let per = active.len().div_ceil(workers);
        std::thread::scope(|s| {
            for group in active.chunks_mut(per) {
                s.spawn(move || group.iter_mut().for_each(|r| play_chunk(r, horizon)));
            }
        });
        progress(round + 1, rounds);
    }
    let rollouts = running
        .into_iter()
        .zip(starts)
        .enumerate()
        .map(|(index, (r, s))| RolloutResult { index, start: s.clone(), final_reward: r.reward, success: r.reward > 0.0, length: r.env.steps(), error: r.error })
        .collect();
    Ok(Evaluation { rollouts, first_frames })
}
