//! What BC and IQL checkpoints share: normalisation statistics stored as `PREFIX_mean` /
//! `PREFIX_std` tensors, optimizer state written atomically, and checkpoint errors.

use std::path::Path;

use asolv_encoders::weights::{Init, ParamLoader};
use asolv_formats::{HostTensor, StateDict, persist_atomic};
use burn::optim::ModuleOptimizer;

use crate::PolicyError;
use crate::norm::Stats;

pub(crate) fn checkpoint_err(path: &Path, e: impl ToString) -> PolicyError {
    PolicyError::Checkpoint { path: path.to_owned(), reason: e.to_string() }
}

pub(crate) fn stats_tensors(prefix: &str, s: &Stats, dict: &mut StateDict) {
    dict.insert(format!("{prefix}_mean"), HostTensor::f32(vec![s.dim()], s.mean.clone()));
    dict.insert(format!("{prefix}_std"), HostTensor::f32(vec![s.dim()], s.std.clone()));
}

pub(crate) fn load_stats(l: &mut ParamLoader, prefix: &str, dim: usize) -> Stats {
    Stats { mean: l.values(&format!("{prefix}_mean"), &[dim], Init::Zeros), std: l.values(&format!("{prefix}_std"), &[dim], Init::Ones) }
}

/// Refuses statistics that would divide by zero or flip signs.
pub(crate) fn check_stats(path: &Path, stats: &[&Stats]) -> Result<(), PolicyError> {
    if stats.iter().flat_map(|s| &s.std).any(|&s| s <= 0.0) {
        return Err(checkpoint_err(path, "non-positive standard deviation"));
    }
    Ok(())
}

/// Optimizer state to `path`, atomically.
pub(crate) fn save_optimizer(optim: &ModuleOptimizer, path: &Path) -> Result<(), PolicyError> {
    persist_atomic(path, |tmp| optim.save(tmp).map_err(|e| checkpoint_err(tmp, format!("{e:?}"))))
}

/// Rows `idx` of a row-major (rows, dim) matrix: a training batch.
pub(crate) fn gather_rows(data: &[f32], dim: usize, idx: &[usize]) -> Vec<f32> {
    idx.iter().flat_map(|&i| &data[i * dim..(i + 1) * dim]).copied().collect()
}
