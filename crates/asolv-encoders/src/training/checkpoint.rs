//! A training run's checkpoints in `DIR/checkpoint`: `step_NNNNNNN.safetensors` (the model),
//! `.optim` (the optimizer) and `progress.json` (where the run stands), the last written last
//! and atomically, so a kill at any point leaves the previous complete checkpoint.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use asolv_formats::{StateDict, persist_atomic, safetensors_io, write_atomic};
use burn::optim::ModuleOptimizer;
use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::EncoderError;

pub(crate) fn checkpoint_err(path: &Path, e: impl ToString) -> EncoderError {
    EncoderError::Checkpoint { path: path.to_path_buf(), reason: e.to_string() }
}

pub(crate) fn step_file(dir: &Path, step: usize, ext: &str) -> PathBuf {
    dir.join(format!("step_{step:07}.{ext}"))
}

/// The run's `progress.json`, if it has one.
pub(crate) fn read_progress<P: DeserializeOwned>(ckpt: &Path) -> Result<Option<P>, EncoderError> {
    let path = ckpt.join("progress.json");
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).map_err(|e| checkpoint_err(&path, e))?;
    serde_json::from_str(&text).map(Some).map_err(|e| checkpoint_err(&path, e))
}

/// Writes step `step`'s model, optimizer and progress, then removes older steps.
pub(crate) fn save_checkpoint(ckpt: &Path, step: usize, model: &StateDict, optim: &ModuleOptimizer, progress: &impl Serialize) -> Result<(), EncoderError> {
    safetensors_io::write(&step_file(ckpt, step, "safetensors"), model, HashMap::new())?;
    persist_atomic(&step_file(ckpt, step, "optim"), |tmp| optim.save(tmp).map_err(|e| checkpoint_err(tmp, format!("{e:?}"))))?;
    let text = serde_json::to_string(progress).map_err(|e| checkpoint_err(ckpt, e))?;
    write_atomic(&ckpt.join("progress.json"), text.as_bytes())?;
    // Older checkpoints are no longer needed once progress.json points past them.
    for entry in std::fs::read_dir(ckpt).map_err(|e| checkpoint_err(ckpt, e))?.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let older = name.strip_prefix("step_").and_then(|r| r.split('.').next()).and_then(|n| n.parse::<usize>().ok()).is_some_and(|n| n < step);
        if older {
            let _ = std::fs::remove_file(entry.path());
        }
    }
    Ok(())
}

/// Step `step`'s model and the path of its optimizer state.
pub(crate) fn load_checkpoint(ckpt: &Path, step: usize) -> Result<(StateDict, PathBuf), EncoderError> {
    Ok((StateDict::load(&step_file(ckpt, step, "safetensors"))?, step_file(ckpt, step, "optim")))
}

/// Where a run in `ckpt` stands, for a trainer about to start.
pub(crate) enum Resume<P> {
    /// No run there: start afresh.
    Fresh,
    /// A run stopped before its first checkpoint: its progress, no weights.
    Started(P),
    /// A run's progress with its last checkpoint's weights and optimizer.
    At(P, StateDict, ModuleOptimizer),
}

/// [`Resume`] of the run in `ckpt`. A run already there is an error without `resume`, and
/// with it unless `same_run` says it has this run's settings and data (`Err(its data)` if not);
/// `steps_done` reads how far it got, and the checkpoint's optimizer state is loaded into
/// `optimizer` (the run's kind, fresh).
pub(crate) fn resume_point<P: DeserializeOwned>(ckpt: &Path, resume: bool, same_run: impl FnOnce(&P) -> Result<(), String>, steps_done: impl FnOnce(&P) -> usize, optimizer: ModuleOptimizer) -> Result<Resume<P>, EncoderError> {
    let Some(found) = read_progress::<P>(ckpt)? else { return Ok(Resume::Fresh) };
    if !resume {
        return Err(checkpoint_err(ckpt, "already holds a run; pass --resume to continue it, or use another folder"));
    }
    if let Err(data) = same_run(&found) {
        return Err(checkpoint_err(ckpt, format!("holds a run with other settings or data ({data}); use another folder")));
    }
    let steps = steps_done(&found);
    if steps == 0 {
        return Ok(Resume::Started(found));
    }
    let (all, opt) = load_checkpoint(ckpt, steps)?;
    let optim = optimizer.load(&opt).map_err(|e| checkpoint_err(&opt, format!("{e:?}")))?;
    Ok(Resume::At(found, all, optim))
}
