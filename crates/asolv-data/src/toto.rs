//! TOTO's files: `init_positions.pickle`, its 100 fixed evaluation starts (a dict of
//! `init_tank_pos` and `init_joint_pos`, each 100 arrays or one (100, n) array).
//! Pickles are untrusted: read by the safe reader, anything malformed is an error.

use std::path::Path;

use asolv_formats::numpy_pickle::stacked;
use asolv_formats::pickle;
use asolv_sim::InitialState;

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
