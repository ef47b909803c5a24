//! Replaying recorded action sequences exactly as TOTO's environment does: its
//! `_reset_with_states(tank_pos, robot_qpos, robot_qvel)` (see [`PourEnv::reset_like_toto`])
//! then one `step(action)` per recorded action, to the last one (early termination at full
//! reward is ignored, as when TOTO replays with `ignore_done`).

use serde::{Deserialize, Serialize};

use crate::{InitialState, PourEnv, SimError};

/// One recorded episode: where it starts and the actions taken.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayEpisode {
    pub tank_pos: [f64; 3],
    pub init_joints: [f64; 7],
    #[serde(default)]
    pub init_qvel: [f64; 7],
    pub actions: Vec<[f64; 7]>,
}

/// What the replay went through: after each step the joint angles and the reward, and where the
/// 12 spheres ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayResult {
    pub joints: Vec<[f64; 7]>,
    pub rewards: Vec<f64>,
    pub final_particles: Vec<[f64; 3]>,
}

/// Replays `episode` in `env`; `after_step(env, t)` runs after step t (e.g. to render it) and
/// sees the environment read-only.
pub fn replay(env: &mut PourEnv, episode: &ReplayEpisode, mut after_step: impl FnMut(&PourEnv, usize) -> Result<(), SimError>) -> Result<ReplayResult, SimError> {
    let start = InitialState { tank_pos: episode.tank_pos, joints: episode.init_joints, joint_vel: episode.init_qvel };
    env.reset_like_toto(&start)?;
    let mut out = ReplayResult { joints: Vec::with_capacity(episode.actions.len()), rewards: Vec::with_capacity(episode.actions.len()), final_particles: vec![] };
    for (t, action) in episode.actions.iter().enumerate() {
        let step = env.step(action).map_err(|e| match e {
            SimError::Unstable { time, reason } => SimError::Unstable { time, reason: format!("{reason}, at step {t} of the replay") },
            SimError::Invalid(reason) => SimError::Invalid(format!("step {t}: {reason}")),
            other => other,
        })?;
        out.joints.push(step.joints);
        out.rewards.push(step.reward);
        after_step(env, t)?;
    }
    out.final_particles = env.sphere_positions();
    Ok(out)
}
