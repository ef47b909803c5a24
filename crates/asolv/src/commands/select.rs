//! `train-slots --select-frames N`: keeps a run's best checkpoint instead of its last. Each
//! checkpoint's slot model is scored by eval-seg's mIoU on N validation frames; the best so far
//! is copied to `OUT/best_slots.safetensors` and every score goes to `OUT/selection.json`
//! (both atomically), so a killed run resumes to the same choice. At the end the best becomes
//! `OUT/slots.safetensors`, with a [`CheckpointSelection`] record in its metadata: the score
//! reads the simulator's object ids, so the choice used labels, and the file says so.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use asolv_encoders::training::selection::CheckpointSelection;
use asolv_formats::{StateDict, write_atomic};
use serde::{Deserialize, Serialize};

use super::seg::validation_miou;

/// The merged slots the score is taken at: the paper's K.
const SELECT_K: usize = 4;

/// What `selection.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Scores {
    frames: usize,
    first_seed: u64,
    scene: String,
    /// (step, validation mIoU) of every checkpoint scored so far.
    scores: Vec<(usize, f64)>,
}

pub struct Selector {
    out: PathBuf,
    state: Scores,
}

impl Selector {
    /// A selector for the run in `out`; with `resume`, the scores of its earlier sessions
    /// (which must have been taken the same way).
    pub fn open(out: &Path, frames: usize, first_seed: u64, scene: &str, resume: bool) -> Result<Self> {
        let state = Scores { frames, first_seed, scene: scene.to_string(), scores: vec![] };
        let path = out.join("selection.json");
        let state = match (resume, path.exists()) {
            (true, true) => {
                let found: Scores = serde_json::from_str(&std::fs::read_to_string(&path)?).with_context(|| format!("reading {}", path.display()))?;
                if (found.frames, found.first_seed, &found.scene) != (frames, first_seed, &state.scene) {
                    bail!("{} scored checkpoints on {} frames of scene {} from seed {}; resume with the same --select-frames and --select-first-seed", path.display(), found.frames, found.scene, found.first_seed);
                }
                found
            }
            _ => state,
        };
        Ok(Selector { out: out.to_path_buf(), state })
    }

    /// Scores the slot model now in `OUT/slots.safetensors`, step `step`'s, unless done before.
    pub fn score(&mut self, step: usize) -> Result<()> {
        if self.state.scores.iter().any(|&(s, _)| s == step) {
            return Ok(());
        }
        let slots = self.out.join("slots.safetensors");
        // After `finish` the file is the kept checkpoint, not step `step`'s: scoring it as that
        // step would misattribute the score.
        if CheckpointSelection::of(&StateDict::load(&slots)?).map_err(anyhow::Error::msg)?.is_some() {
            bail!("{} is already the kept checkpoint of a finished selection, not step {step}'s model; {} lacks step {step}'s score", slots.display(), self.out.join("selection.json").display());
        }
        let miou = validation_miou(&self.out.join("backbone.safetensors"), &slots, SELECT_K, &self.state.scene, self.state.frames, self.state.first_seed)
            .with_context(|| format!("scoring step {step}'s checkpoint on the validation frames"))?;
        tracing::info!(step, miou, "checkpoint scored on the validation frames");
        let best_before = CheckpointSelection::best(&self.state.scores);
        self.state.scores.push((step, miou));
        if CheckpointSelection::best(&self.state.scores) != best_before {
            let bytes = std::fs::read(&slots).with_context(|| format!("reading {}", slots.display()))?;
            write_atomic(&self.best_file(), &bytes)?;
        }
        write_atomic(&self.out.join("selection.json"), serde_json::to_string_pretty(&self.state)?.as_bytes())?;
        Ok(())
    }

    /// Makes the best checkpoint `OUT/slots.safetensors`, its record in the metadata, once
    /// training has ended at `steps`; returns the record.
    pub fn finish(&self, steps: usize) -> Result<CheckpointSelection> {
        let (step, score) = CheckpointSelection::best(&self.state.scores).context("no checkpoint was scored")?;
        let record = CheckpointSelection {
            metric: "miou".into(),
            labels: true,
            frames: self.state.frames,
            first_seed: self.state.first_seed,
            step,
            of_steps: steps,
            score,
            scores: self.state.scores.clone(),
        };
        record.write_with(&StateDict::load(&self.best_file())?, &self.out.join("slots.safetensors"))?;
        Ok(record)
    }

    fn best_file(&self) -> PathBuf {
        self.out.join("best_slots.safetensors")
    }
}
