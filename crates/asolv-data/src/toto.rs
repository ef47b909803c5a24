//! TOTO's files:
//! - `init_positions.pickle`, its 100 fixed evaluation starts (a dict of `init_tank_pos` and
//!   `init_joint_pos`, each 100 arrays or one (100, n) array);
//! - dataset pickles: a list of trajectories, each a dict of NumPy arrays: `observations`
//!   (T, 7) joint angles, `actions` (T, 7), `rewards` (T,), and optionally `images`
//!   (T, H, W, 3) uint8, `terminated` (T,), `traj_id` (a string).
//!
//! Pickles are untrusted: read by the safe reader, anything malformed is an error.

use std::path::Path;

use asolv_formats::numpy_pickle::{NdArray, NdData, ndarray, stacked};
use asolv_formats::pickle::{self, Value};
use asolv_formats::pickle_write::{ListFile, Pickled};
use asolv_sim::{InitialState, PourEnv, Renderer, Scene};

use crate::DataError;

pub fn load_init_positions(path: &Path) -> Result<Vec<InitialState>, DataError> {
    let bad = |reason: String| DataError::File { path: path.display().to_string(), reason };
    let bytes = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
    let root = pickle::parse(&bytes)?;
    let field = |name: &str, width: usize| -> Result<Vec<f64>, DataError> {
        let value = root.get(name).ok_or_else(|| bad(format!("no '{name}' entry")))?;
        let a = stacked(&value)?;
        if a.shape.len() != 2 || a.shape[1] != width {
            return Err(bad(format!("'{name}' has shape {:?}, expected (N, {width})", a.shape)));
        }
        Ok(a.to_f64())
    };
    let tanks = field("init_tank_pos", 3)?;
    let joints = field("init_joint_pos", 7)?;
    if tanks.len() / 3 != joints.len() / 7 {
        return Err(bad(format!("{} container positions but {} joint vectors", tanks.len() / 3, joints.len() / 7)));
    }
    let states: Vec<InitialState> = tanks
        .chunks_exact(3)
        .zip(joints.chunks_exact(7))
        .map(|(t, j)| InitialState { tank_pos: t.try_into().unwrap(), joints: j.try_into().unwrap(), joint_vel: [0.0; 7] })
        .collect();
    if let Some(s) = states.iter().find(|s| s.tank_pos.iter().chain(&s.joints).any(|x| !x.is_finite())) {
        return Err(bad(format!("non-finite initial state {s:?}")));
    }
    Ok(states)
}

/// RGB frames, (n, height, width, 3) bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct Images {
    pub height: usize,
    pub width: usize,
    pub rgb: Vec<u8>,
}

impl Images {
    pub fn len(&self) -> usize {
        self.rgb.len() / (self.height * self.width * 3).max(1)
    }

    pub fn is_empty(&self) -> bool {
        self.rgb.is_empty()
    }

    /// Frame `t`; panics when `t >= len()`, like slice indexing.
    pub fn frame(&self, t: usize) -> &[u8] {
        let n = self.height * self.width * 3;
        &self.rgb[t * n..(t + 1) * n]
    }
}

/// One trajectory in TOTO's format. In asolv's exports, `actions` are the normalised actions the
/// environment was stepped with and `observations[t]` the joint angles before `actions[t]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub traj_id: String,
    pub observations: Vec<[f64; 7]>,
    pub actions: Vec<[f64; 7]>,
    pub rewards: Vec<f64>,
    /// 1 at the last step, 0 elsewhere.
    pub terminated: Vec<f64>,
    pub images: Option<Images>,
}

impl Trajectory {
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    pub fn final_reward(&self) -> f64 {
        self.rewards.last().copied().unwrap_or(0.0)
    }
}

fn rows7(a: &NdArray, what: &str) -> Result<Vec<[f64; 7]>, String> {
    if a.shape.len() != 2 || a.shape[1] != 7 {
        return Err(format!("'{what}' has shape {:?}, expected (T, 7)", a.shape));
    }
    Ok(a.to_f64().chunks_exact(7).map(|r| r.try_into().unwrap()).collect())
}

fn trajectory(i: usize, value: &Value) -> Result<Trajectory, String> {
    let array = |name: &str| -> Result<Option<NdArray>, String> {
        match value.get(name) {
            None => Ok(None),
            Some(v) => ndarray(&v).map_err(|e| format!("'{name}': {e}"))?.map(Some).ok_or_else(|| format!("'{name}' is not a NumPy array")),
        }
    };
    let required = |name: &str| array(name)?.ok_or_else(|| format!("no '{name}'"));
    if !matches!(value, Value::Dict(_)) {
        return Err(value.unexpected("not a dict"));
    }
    let observations = rows7(&required("observations")?, "observations")?;
    let actions = rows7(&required("actions")?, "actions")?;
    let rewards = required("rewards")?.to_f64();
    let t = actions.len();
    if observations.len() != t || rewards.len() != t {
        return Err(format!("{} observations, {t} actions and {} rewards: lengths differ", observations.len(), rewards.len()));
    }
    let terminated = match array("terminated")? {
        Some(a) if a.shape.iter().product::<usize>() == t => a.to_f64(),
        Some(a) => return Err(format!("'terminated' has shape {:?}, expected ({t},)", a.shape)),
        None => (0..t).map(|k| if k + 1 == t { 1.0 } else { 0.0 }).collect(),
    };
    let images = match array("images")? {
        None => None,
        Some(a) => match (&a.shape[..], a.data) {
            (&[n, h, w, 3], NdData::U8(rgb)) if n == t => Some(Images { height: h, width: w, rgb }),
            (shape, _) => return Err(format!("'images' has shape {shape:?}, expected ({t}, H, W, 3) uint8")),
        },
    };
    let traj_id = value.get("traj_id").and_then(|v| v.as_str().map(str::to_owned)).unwrap_or_else(|| format!("traj_{i:05}"));
    let all = observations.iter().chain(&actions).flatten().chain(&rewards);
    if all.clone().any(|x| !x.is_finite()) {
        return Err("non-finite values".into());
    }
    Ok(Trajectory { traj_id, observations, actions, rewards, terminated, images })
}

/// Reads a TOTO dataset pickle.
pub fn load_dataset(path: &Path) -> Result<Vec<Trajectory>, DataError> {
    let bad = |reason: String| DataError::File { path: path.display().to_string(), reason };
    let bytes = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
    let root = pickle::parse(&bytes)?;
    let items = match &root {
        Value::List(_) | Value::Tuple(_) => root.items().unwrap_or_default(),
        _ => return Err(bad(root.unexpected("not a list of trajectories"))),
    };
    items.iter().enumerate().map(|(i, v)| trajectory(i, v).map_err(|r| bad(format!("trajectory {i}: {r}")))).collect()
}

fn array7(rows: &[[f64; 7]]) -> Pickled {
    Pickled::Array(NdArray { shape: vec![rows.len(), 7], data: NdData::F64(rows.concat()) })
}

fn vector(v: &[f64]) -> Pickled {
    Pickled::Array(NdArray { shape: vec![v.len()], data: NdData::F64(v.to_vec()) })
}

fn pickled(t: &Trajectory) -> Pickled {
    let mut d = vec![
        ("traj_id".to_string(), Pickled::Str(t.traj_id.clone())),
        ("observations".into(), array7(&t.observations)),
        ("actions".into(), array7(&t.actions)),
        ("rewards".into(), vector(&t.rewards)),
        ("terminated".into(), vector(&t.terminated)),
    ];
    if let Some(im) = &t.images {
        let shape = vec![im.len(), im.height, im.width, 3];
        d.push(("images".into(), Pickled::Array(NdArray { shape, data: NdData::U8(im.rgb.clone()) })));
    }
    Pickled::Dict(d)
}

/// Writes trajectories as a TOTO dataset pickle (atomically).
pub fn save_dataset(path: &Path, trajectories: &[Trajectory]) -> Result<(), DataError> {
    let mut file = ListFile::create(path)?;
    for t in trajectories {
        file.push(&pickled(t))?;
    }
    Ok(file.finish()?)
}

/// Exports an asolv dataset folder as a TOTO dataset pickle, one episode in memory at a time;
/// with `images`, every step's frame is re-rendered from the stored state (about 230 kB a frame:
/// an 1,600-step episode is ~370 MB). `progress(done, total)` after each episode.
pub fn export_dataset(dataset: &Path, out: &Path, images: bool, mut progress: impl FnMut(usize, usize)) -> Result<usize, DataError> {
    let index = crate::DatasetIndex::load(dataset)?;
    let mut camera = None;
    if images {
        let env = PourEnv::new(&Scene::parse(&index.config.scene)?)?;
        let renderer = Renderer::task_camera(&env)?;
        camera = Some((env, renderer));
    }
    let mut file = ListFile::create(out)?;
    for (i, record) in index.episodes.iter().enumerate() {
        let episode = crate::Episode::load(dataset, record)?;
        let frames = match &mut camera {
            Some((env, renderer)) => Some(episode.render(env, renderer, 0..episode.len())?),
            None => None,
        };
        file.push(&pickled(&episode.to_toto(frames)))?;
        progress(i + 1, index.episodes.len());
    }
    file.finish()?;
    Ok(index.episodes.len())
}
