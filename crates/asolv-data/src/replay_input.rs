//! Recorded episodes to replay (`asolv replay --input`), from any of:
//! - JSON `{"episodes": [{"tank_pos": [3], "init_joints": [7], "init_qvel": [7] (optional),
//!   "actions": [[7] x T]}]}`;
//! - a pickle of a list of dicts (or a dict with an `episodes` list) holding the same entries as
//!   NumPy arrays or lists; `init_joints` may be left out when `observations` (T, 7) is there,
//!   its first row being TOTO's recorded start;
//! - an `asolv collect` dataset folder (each episode's initial state and actions).

use std::path::Path;

use asolv_formats::numpy_pickle::ndarray;
use asolv_formats::pickle::{self, Value};
use asolv_sim::replay::ReplayEpisode;

use crate::{DataError, DatasetIndex, Episode};

pub fn load_replay_input(path: &Path) -> Result<Vec<ReplayEpisode>, DataError> {
    let bad = |reason: String| DataError::File { path: path.display().to_string(), reason };
    if path.is_dir() {
        let index = DatasetIndex::load(path)?;
        return index
            .episodes
            .iter()
            .map(|record| {
                let episode = Episode::load(path, record)?;
                let s = &record.initial_state;
                Ok(ReplayEpisode { tank_pos: s.tank_pos, init_joints: s.joints, init_qvel: s.joint_vel, actions: episode.actions })
            })
            .collect();
    }
    let bytes = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
    let episodes = match bytes.first() {
        Some(0x80) => from_pickle(&pickle::parse(&bytes)?).map_err(bad)?,
        _ => {
            #[derive(serde::Deserialize)]
            struct Input {
                episodes: Vec<ReplayEpisode>,
            }
            let input: Input = serde_json::from_slice(&bytes).map_err(|e| bad(format!("neither a pickle nor the replay JSON: {e}")))?;
            input.episodes
        }
    };
    if episodes.is_empty() {
        return Err(bad("no episodes".into()));
    }
    for (i, e) in episodes.iter().enumerate() {
        let values = e.tank_pos.iter().chain(&e.init_joints).chain(&e.init_qvel).chain(e.actions.iter().flatten());
        if values.into_iter().any(|x| !x.is_finite()) {
            return Err(bad(format!("episode {i}: non-finite values")));
        }
    }
    Ok(episodes)
}

fn from_pickle(root: &Value) -> Result<Vec<ReplayEpisode>, String> {
    let list = match root.get("episodes") {
        Some(v) => v,
        None => root.clone(),
    };
    let items = list.items().ok_or_else(|| list.unexpected("expected a list of episode dicts (or a dict with an 'episodes' list)"))?;
    items.iter().enumerate().map(|(i, v)| episode(v).map_err(|e| format!("episode {i}: {e}"))).collect()
}

fn episode(v: &Value) -> Result<ReplayEpisode, String> {
    if !matches!(v, Value::Dict(_)) {
        return Err(v.unexpected("not a dict"));
    }
    let rows = |name: &str| -> Result<Option<(Vec<usize>, Vec<f64>)>, String> { v.get(name).map(|x| floats(&x).map_err(|e| format!("'{name}': {e}"))).transpose() };
    let fixed = |name: &str, n: usize, values: Vec<f64>| -> Result<Vec<f64>, String> {
        if values.len() == n { Ok(values) } else { Err(format!("'{name}' holds {} values, expected {n}", values.len())) }
    };
    let (_, tank) = rows("tank_pos")?.ok_or("no 'tank_pos'")?;
    let joints = match (rows("init_joints")?, rows("observations")?) {
        (Some((_, j)), _) => fixed("init_joints", 7, j)?,
        (None, Some((_, obs))) if obs.len() >= 7 => obs[..7].to_vec(),
        _ => return Err("neither 'init_joints' nor 'observations'".into()),
    };
    let qvel = match rows("init_qvel")? {
        Some((_, q)) => fixed("init_qvel", 7, q)?,
        None => vec![0.0; 7],
    };
    let (shape, actions) = rows("actions")?.ok_or("no 'actions'")?;
    if shape.len() != 2 || shape[1] != 7 {
        return Err(format!("'actions' has shape {shape:?}, expected (T, 7)"));
    }
    Ok(ReplayEpisode {
        tank_pos: fixed("tank_pos", 3, tank)?.try_into().expect("3 values"),
        init_joints: joints.try_into().expect("7 values"),
        init_qvel: qvel.try_into().expect("7 values"),
        actions: actions.chunks_exact(7).map(|r| r.try_into().expect("7 values")).collect(),
    })
}

/// A NumPy array, or a (nested) list of numbers, as its shape and row-major values.
fn floats(v: &Value) -> Result<(Vec<usize>, Vec<f64>), String> {
    if let Some(a) = ndarray(v).map_err(|e| e.to_string())? {
        return Ok((a.shape.clone(), a.to_f64()));
    }
    let number = |x: &Value| match x {
        Value::Float(f) => Some(*f),
        Value::Int(i) => Some(*i as f64),
        _ => None,
    };
    let items = v.items().ok_or_else(|| v.unexpected("neither an array nor a list"))?;
    if let Some(flat) = items.iter().map(number).collect::<Option<Vec<f64>>>() {
        return Ok((vec![flat.len()], flat));
    }
    let mut values = Vec::new();
    let mut width = None;
    for row in &items {
        let row = row.items().and_then(|r| r.iter().map(number).collect::<Option<Vec<f64>>>()).ok_or("a list holding something other than numbers or rows of numbers")?;
        if *width.get_or_insert(row.len()) != row.len() {
            return Err("rows of different lengths".into());
        }
        values.extend(row);
    }
    Ok((vec![items.len(), width.unwrap_or(0)], values))
}
