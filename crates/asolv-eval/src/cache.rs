//! A dataset as policies see it, with image representations computed once per encoder.
//!
//! Frames are re-rendered from the stored states at steps 0, stride, 2 * stride, ... and
//! encoded in batches; the rows land in `ROOT/<key hash>/episode_NNNNN.npy` (f32, (rows, D)),
//! each written atomically, with `key.json` beside them. The key holds everything the rows depend
//! on: the encoder's identity (configuration, weight hashes), the render settings and MuJoCo
//! version, the dataset index's hash and the stride. Any change gives another folder, so a stale
//! cache is never read; an interrupted computation resumes at the first missing episode.

use std::path::{Path, PathBuf};

use asolv_data::{DatasetIndex, Episode};
use asolv_formats::{npy, sha256_file};
use asolv_policy::Trajectory;
use asolv_sim::render::{CAMERA, HEIGHT, WIDTH};
use asolv_sim::{PourEnv, Renderer, Scene};
use image::RgbImage;
use sha2::{Digest, Sha256};

use crate::repr::{Representation, render};
use crate::EvalError;

/// Frames per encoder call while filling the cache.
const BATCH: usize = 16;

/// What a call found and did.
#[derive(Debug, Clone, PartialEq)]
pub struct CacheUse {
    /// The cache folder (None for representations that need no frames).
    pub dir: Option<PathBuf>,
    pub episodes_read: usize,
    pub episodes_computed: usize,
    pub frames_encoded: usize,
}

/// Which of a dataset's episodes a learner uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Episodes {
    /// Every episode (IQL learns from failures too).
    All,
    /// Successful episodes only (TOTO's BC): failures, which run to the step limit and are the
    /// longer ones, are neither rendered nor encoded.
    Successes,
}

/// The dataset's trajectories with observations `[joints, representation]` at every
/// `stride`-th step. `progress(done, total)` after each episode.
pub fn dataset_trajectories(
    dataset: &Path,
    repr: &Representation,
    stride: usize,
    episodes: Episodes,
    cache_root: &Path,
    mut progress: impl FnMut(usize, usize),
) -> Result<(Vec<Trajectory>, CacheUse), EvalError> {
    if stride == 0 {
        return Err(EvalError::Invalid("the observation stride must be at least 1".into()));
    }
    let index = DatasetIndex::load(dataset)?;
    let mut used = CacheUse { dir: None, episodes_read: 0, episodes_computed: 0, frames_encoded: 0 };
    let mut camera = None;
    if let Representation::Encoded(_) = repr {
        let (name, key) = cache_key(dataset, repr, stride)?;
        let dir = cache_root.join(name);
        std::fs::create_dir_all(&dir).map_err(|e| EvalError::Invalid(format!("{}: {e}", dir.display())))?;
        let key = serde_json::to_string_pretty(&key).expect("JSON key");
        asolv_formats::write_atomic(&dir.join("key.json"), key.as_bytes())?;
        used.dir = Some(dir);
    }
    let records: Vec<_> = index.episodes.iter().filter(|r| episodes == Episodes::All || r.success).collect();
    let mut out = Vec::with_capacity(records.len());
    for (i, record) in records.iter().enumerate() {
        let episode = Episode::load(dataset, record)?;
        let steps: Vec<usize> = (0..episode.len()).step_by(stride).collect();
        let extra: Vec<Vec<f32>> = match repr {
            Representation::JointsOnly => vec![vec![]; steps.len()],
            Representation::Privileged => vec![record.initial_state.tank_pos.iter().map(|&x| x as f32).collect(); steps.len()],
            Representation::Encoded(encoder) => {
                let dir = used.dir.as_ref().expect("cache folder");
                let path = dir.join(format!("{}.npy", record.dir));
                let d = encoder.dim();
                let cached = if path.exists() { npy::read_f32(&path).ok().filter(|t| t.shape == [steps.len(), d]) } else { None };
                let rows = match cached {
                    Some(t) => {
                        used.episodes_read += 1;
                        t.to_f32_vec()
                    }
                    None => {
                        if camera.is_none() {
                            let env = PourEnv::new(&Scene::parse(&index.config.scene)?)?;
                            let renderer = Renderer::task_camera(&env)?;
                            camera = Some((env, renderer));
                        }
                        let (env, renderer) = camera.as_mut().expect("camera");
                        let rows = encode_episode(&episode, &steps, *encoder, env, renderer)?;
                        npy::write(&path, &[steps.len(), d], &rows)?;
                        used.episodes_computed += 1;
                        used.frames_encoded += steps.len();
                        rows
                    }
                };
                rows.chunks_exact(d).map(<[f32]>::to_vec).collect()
            }
        };
        let observations = steps
            .iter()
            .zip(extra)
            .flat_map(|(&t, x)| episode.joints[t].iter().map(|&q| q as f32).chain(x).collect::<Vec<_>>())
            .collect();
        out.push(Trajectory {
            obs_dim: 7 + repr.dim(),
            stride,
            observations,
            actions: episode.actions.iter().map(|a| a.map(|x| x as f32)).collect(),
            rewards: episode.rewards.iter().map(|&r| r as f32).collect(),
            success: record.success,
        });
        progress(i + 1, records.len());
    }
    Ok((out, used))
}

fn encode_episode(episode: &Episode, steps: &[usize], encoder: &dyn asolv_encoders::Encoder, env: &mut PourEnv, renderer: &mut Renderer) -> Result<Vec<f32>, EvalError> {
    let mut rows = Vec::with_capacity(steps.len() * encoder.dim());
    for batch in steps.chunks(BATCH) {
        let frames: Vec<RgbImage> = batch
            .iter()
            .map(|&t| {
                env.set_state(&episode.sim_state(t))?;
                render(renderer, env)
            })
            .collect::<Result<_, EvalError>>()?;
        rows.extend(encoder.encode(&frames)?);
    }
    Ok(rows)
}

/// The cache folder name (16 hex digits of the key's SHA-256) and the key.
pub fn cache_key(dataset: &Path, repr: &Representation, stride: usize) -> Result<(String, serde_json::Value), EvalError> {
    let key = serde_json::json!({
        "representation": repr.identity(),
        "render": { "camera": CAMERA, "width": WIDTH, "height": HEIGHT, "mujoco": asolv_sim::mujoco_version() },
        "dataset": sha256_file(&dataset.join("dataset.json"))?,
        "stride": stride,
    });
    let hash = Sha256::digest(serde_json::to_vec(&key).expect("JSON key"));
    let name = hash.iter().take(8).map(|b| format!("{b:02x}")).collect();
    Ok((name, key))
}
