//! A stored episode read back: its arrays, the simulation state at any step, its frames, and
//! its TOTO-format view.

use std::path::Path;

use asolv_formats::npy;
use asolv_sim::render::{HEIGHT, WIDTH};
use asolv_sim::{PourEnv, Renderer, SimState};

use crate::toto::{Images, Trajectory};
use crate::{DataError, EpisodeRecord};

pub struct Episode {
    pub record: EpisodeRecord,
    /// (T, 7) normalised actions.
    pub actions: Vec<[f64; 7]>,
    /// (T + 1, 7) joint angles before each action and after the last.
    pub joints: Vec<[f64; 7]>,
    /// (T,) reward after each action.
    pub rewards: Vec<f64>,
    /// (T + 1, state_size) MuJoCo integration states, row-major.
    states: Vec<f64>,
    /// Stored frames (every `frame_every`-th step), if the collection kept them.
    pub frames: Option<Images>,
}

fn rows7(path: &Path, rows: usize) -> Result<Vec<[f64; 7]>, DataError> {
    let (shape, data) = npy::read_f64(path)?;
    if shape != [rows, 7] {
        return Err(DataError::File { path: path.display().to_string(), reason: format!("shape {shape:?}, expected ({rows}, 7)") });
    }
    Ok(data.chunks_exact(7).map(|r| r.try_into().unwrap()).collect())
}

impl Episode {
    pub fn load(dataset: &Path, record: &EpisodeRecord) -> Result<Self, DataError> {
        let dir = dataset.join(&record.dir);
        let t = record.length;
        let bad = |p: &Path, shape: &[usize], expected: String| DataError::File { path: p.display().to_string(), reason: format!("shape {shape:?}, expected {expected}") };
        let actions = rows7(&dir.join("actions.npy"), t)?;
        let joints = rows7(&dir.join("joints.npy"), t + 1)?;
        let path = dir.join("rewards.npy");
        let (shape, rewards) = npy::read_f64(&path)?;
        if shape != [t] {
            return Err(bad(&path, &shape, format!("({t},)")));
        }
        let path = dir.join("states.npy");
        let (shape, states) = npy::read_f64(&path)?;
        if shape != [t + 1, record.state_size] {
            return Err(bad(&path, &shape, format!("({}, {})", t + 1, record.state_size)));
        }
        let path = dir.join("frames.npy");
        let frames = if path.exists() {
            let (shape, rgb) = npy::read_u8(&path)?;
            if shape.len() != 4 || shape[1..] != [HEIGHT, WIDTH, 3] {
                return Err(bad(&path, &shape, format!("(N, {HEIGHT}, {WIDTH}, 3)")));
            }
            Some(Images { height: HEIGHT, width: WIDTH, rgb })
        } else {
            None
        };
        Ok(Episode { record: record.clone(), actions, joints, rewards, states, frames })
    }

    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// (T + 1, state_size) MuJoCo integration states, row-major.
    pub fn states(&self) -> &[f64] {
        &self.states
    }

    /// The simulation state before action `t` (`t == len()`: after the last).
    pub fn sim_state(&self, t: usize) -> SimState {
        let n = self.record.state_size;
        SimState { physics: self.states[t * n..(t + 1) * n].to_vec(), tank_pos: self.record.initial_state.tank_pos, steps: t }
    }

    /// Re-renders the camera frames before each action, exactly as they were seen.
    pub fn render(&self, env: &mut PourEnv, renderer: &mut Renderer, steps: impl Iterator<Item = usize>) -> Result<Images, DataError> {
        let mut rgb = Vec::new();
        for t in steps {
            env.set_state(&self.sim_state(t))?;
            rgb.extend(renderer.render(env)?.rgb);
        }
        Ok(Images { height: HEIGHT, width: WIDTH, rgb })
    }

    /// TOTO's view: `observations[t]` = joints before `actions[t]`; images optional.
    pub fn to_toto(&self, images: Option<Images>) -> Trajectory {
        let t = self.len();
        Trajectory {
            traj_id: self.record.dir.clone(),
            observations: self.joints[..t].to_vec(),
            actions: self.actions.clone(),
            rewards: self.rewards.clone(),
            terminated: (0..t).map(|k| if k + 1 == t { 1.0 } else { 0.0 }).collect(),
            images,
        }
    }
}
