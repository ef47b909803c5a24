//! Recording expert demonstrations until the wanted numbers of successes and failures are kept.
//!
//! Candidate episode `i` has its own seed and noise level, both derived from the collection
//! seed and `i` alone, so a collection is deterministic and a resumed one (after a kill) keeps
//! exactly the episodes an uninterrupted run would. Each kept episode is written to a temporary
//! folder and renamed into place, then `dataset.json` is rewritten atomically: a kill loses at
//! most the episode in flight.

use std::path::Path;

use asolv_formats::{npy, write_atomic};
use asolv_sim::expert::{Expert, ExpertConfig};
use asolv_sim::render::{HEIGHT, WIDTH};
use asolv_sim::{InitialState, PourEnv, Renderer, Scene};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::DataError;

pub const FORMAT: &str = "asolv-pouring-dataset";
/// v3: a demonstration ends with the expert's plan. v2 recorded on to the 2000-step horizon;
/// its datasets are still read, but a v2 collection is not continued.
pub const VERSION: u32 = 3;
const OLDEST_READABLE: u32 = 2;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CollectConfig {
    /// `asolv`, `toto:DIR` or `toto-as-loaded:DIR` (see `asolv_sim::Scene`).
    pub scene: String,
    pub seed: u64,
    pub successes: usize,
    pub failures: usize,
    /// Each candidate's expert noise is drawn uniformly from [0, max_noise].
    pub max_noise: f64,
    /// Give up after this many candidates (e.g. when the noise never produces failures).
    pub max_candidates: usize,
    /// Store the camera frame of every `frame_every`-th step (0: none; frames can always be
    /// re-rendered exactly from the stored states).
    #[serde(default)]
    pub frame_every: usize,
}

impl Default for CollectConfig {
    fn default() -> Self {
        CollectConfig { scene: "asolv".into(), seed: 0, successes: 82, failures: 21, max_noise: 4.0, max_candidates: 2000, frame_every: 0 }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Candidate number (episodes are kept in candidate order).
    pub candidate: usize,
    pub dir: String,
    pub seed: u64,
    pub noise: f64,
    pub initial_state: InitialState,
    pub final_reward: f64,
    pub success: bool,
    pub length: usize,
    /// Values per row of `states.npy` (MuJoCo's integration state).
    pub state_size: usize,
}

/// `dataset.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetIndex {
    pub format: String,
    pub version: u32,
    pub mujoco: String,
    pub config: CollectConfig,
    /// Candidates tried so far (kept or not): where a resumed collection continues.
    pub next_candidate: usize,
    pub episodes: Vec<EpisodeRecord>,
}

impl DatasetIndex {
    pub fn successes(&self) -> usize {
        self.episodes.iter().filter(|e| e.success).count()
    }

    pub fn failures(&self) -> usize {
        self.episodes.len() - self.successes()
    }

    fn done(&self) -> bool {
        self.successes() >= self.config.successes && self.failures() >= self.config.failures
    }

    pub fn load(dir: &Path) -> Result<Self, DataError> {
        let path = dir.join("dataset.json");
        let text = std::fs::read_to_string(&path).map_err(|e| DataError::File { path: path.display().to_string(), reason: e.to_string() })?;
        let index: DatasetIndex =
            serde_json::from_str(&text).map_err(|e| DataError::File { path: path.display().to_string(), reason: format!("not a dataset index: {e}") })?;
        if index.format != FORMAT || !(OLDEST_READABLE..=VERSION).contains(&index.version) {
            return Err(DataError::File { path: path.display().to_string(), reason: format!("format {} v{}, expected {FORMAT} v{OLDEST_READABLE} to v{VERSION}", index.format, index.version) });
        }
        Ok(index)
    }

    fn save(&self, dir: &Path) -> Result<(), DataError> {
        let text = serde_json::to_string_pretty(self).map_err(|e| DataError::Invalid(e.to_string()))?;
        Ok(write_atomic(&dir.join("dataset.json"), text.as_bytes())?)
    }
}

/// Seed and noise of candidate `i`, from the collection seed alone.
fn candidate(config: &CollectConfig, i: usize) -> (u64, f64) {
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    rng.set_stream(i as u64);
    let seed = rng.random::<u64>();
    let noise = config.max_noise * rng.random::<f64>();
    (seed, noise)
}

/// One recorded episode in memory.
struct Recording {
    actions: Vec<[f64; 7]>,
    joints: Vec<[f64; 7]>,
    rewards: Vec<f64>,
    states: Vec<f64>,
    state_size: usize,
    frames: Vec<u8>,
}

/// Runs the expert from `seed`'s initial state; with a renderer, keeps every `every`-th frame.
fn record(env: &mut PourEnv, seed: u64, noise: f64, mut camera: Option<(&mut Renderer, usize)>) -> Result<(InitialState, Recording), DataError> {
    let initial = InitialState::from_seed(seed);
    env.reset_to(&initial)?;
    let config = ExpertConfig { noise, ..Default::default() };
    let mut expert = Expert::plan(env, &config, seed)?;
    let first = env.state().physics;
    let mut rec = Recording { actions: vec![], joints: vec![env.joints()], rewards: vec![], state_size: first.len(), states: first, frames: vec![] };
    let mut keep_frame = |env: &mut PourEnv, t: usize, frames: &mut Vec<u8>| -> Result<(), DataError> {
        if let Some((renderer, every)) = camera.as_mut() {
            if t % *every == 0 {
                frames.extend_from_slice(&renderer.render(env)?.rgb);
            }
        }
        Ok(())
    };
    keep_frame(env, 0, &mut rec.frames)?;
    loop {
        let action = expert.act();
        let step = env.step(&action)?;
        rec.actions.push(action);
        rec.joints.push(step.joints);
        rec.rewards.push(step.reward);
        rec.states.extend_from_slice(&env.state().physics);
        keep_frame(env, rec.actions.len(), &mut rec.frames)?;
        // The demonstration ends when the expert is back (as a teleoperator stops recording),
        // not at the horizon: otherwise most of a partial pour's steps are the idle wait at
        // the carry pose, the same pose the expert tilts from, and BC learns to stay there.
        if step.done || expert.finished() {
            break;
        }
    }
    Ok((initial, rec))
}

fn write_episode(dir: &Path, record: &EpisodeRecord, rec: &Recording) -> Result<(), DataError> {
    let target = dir.join(&record.dir);
    let tmp = dir.join(format!(".{}.tmp", record.dir));
    let io = |p: &Path, e: std::io::Error| DataError::File { path: p.display().to_string(), reason: e.to_string() };
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
    let t = rec.actions.len();
    npy::write(&tmp.join("actions.npy"), &[t, 7], &rec.actions.concat())?;
    npy::write(&tmp.join("joints.npy"), &[t + 1, 7], &rec.joints.concat())?;
    npy::write(&tmp.join("rewards.npy"), &[t], &rec.rewards)?;
    npy::write(&tmp.join("states.npy"), &[t + 1, rec.state_size], &rec.states)?;
    if !rec.frames.is_empty() {
        let n = rec.frames.len() / (HEIGHT * WIDTH * 3);
        npy::write(&tmp.join("frames.npy"), &[n, HEIGHT, WIDTH, 3], &rec.frames)?;
    }
    let meta = serde_json::to_string_pretty(record).map_err(|e| DataError::Invalid(e.to_string()))?;
    write_atomic(&tmp.join("episode.json"), meta.as_bytes())?;
    if target.exists() {
        // Left by a kill between the rename and the index update: recomputed identically.
        std::fs::remove_dir_all(&target).map_err(|e| io(&target, e))?;
    }
    std::fs::rename(&tmp, &target).map_err(|e| io(&target, e))
}

/// What a `collect` call did.
pub struct Collected {
    pub index: DatasetIndex,
    /// Candidates tried in this call (0 when a finished dataset was found).
    pub tried: usize,
}

/// Collects into `dir`, resuming what an earlier run with the same settings left there.
/// `progress(index, record)` is called for every candidate (kept or not).
pub fn collect(dir: &Path, config: &CollectConfig, mut progress: impl FnMut(&DatasetIndex, &EpisodeRecord, bool)) -> Result<Collected, DataError> {
    std::fs::create_dir_all(dir).map_err(|e| DataError::File { path: dir.display().to_string(), reason: e.to_string() })?;
    let mut index = if dir.join("dataset.json").exists() {
        let found = DatasetIndex::load(dir)?;
        if found.version != VERSION {
            return Err(DataError::Invalid(format!(
                "{} holds a v{} collection, whose demonstrations run on to the horizon; this asolv ends them with the expert's plan (v{VERSION}): use another folder",
                dir.display(),
                found.version
            )));
        }
        if found.config != *config {
            return Err(DataError::Invalid(format!(
                "{} holds a collection with other settings ({:?}); use another folder",
                dir.display(),
                found.config
            )));
        }
        found
    } else {
        DatasetIndex {
            format: FORMAT.into(),
            version: VERSION,
            mujoco: asolv_sim::mujoco_version().into(),
            config: config.clone(),
            next_candidate: 0,
            episodes: vec![],
        }
    };
    let mut env = PourEnv::new(&Scene::parse(&config.scene)?)?;
    let mut renderer = if config.frame_every > 0 { Some(Renderer::task_camera(&env)?) } else { None };
    let mut tried = 0;
    while !index.done() {
        let i = index.next_candidate;
        if i >= config.max_candidates {
            return Err(DataError::Invalid(format!(
                "{} candidates gave {} successes and {} failures, not {} and {}: raise the noise or max_candidates",
                i,
                index.successes(),
                index.failures(),
                config.successes,
                config.failures
            )));
        }
        let (seed, noise) = candidate(config, i);
        let (initial_state, rec) = match record(&mut env, seed, noise, renderer.as_mut().map(|r| (r, config.frame_every))) {
            Ok(r) => r,
            // A noisy plan the arm cannot reach gives no demonstration: the candidate is skipped
            // (deterministically, so resuming skips it too).
            Err(DataError::Sim(asolv_sim::SimError::Unreachable(_))) => {
                index.next_candidate = i + 1;
                index.save(dir)?;
                tried += 1;
                continue;
            }
            Err(e) => return Err(e),
        };
        let final_reward = *rec.rewards.last().unwrap_or(&0.0);
        let success = final_reward > 0.0;
        let record = EpisodeRecord {
            candidate: i,
            dir: format!("episode_{i:05}"),
            seed,
            noise,
            initial_state,
            final_reward,
            success,
            length: rec.actions.len(),
            state_size: rec.state_size,
        };
        let wanted = if success { index.successes() < config.successes } else { index.failures() < config.failures };
        if wanted {
            write_episode(dir, &record, &rec)?;
            index.episodes.push(record.clone());
        }
        index.next_candidate = i + 1;
        index.save(dir)?;
        tried += 1;
        progress(&index, &record, wanted);
    }
    Ok(Collected { index, tried })
}
