//! `train-slots --select-frames N`: keeps a run's best checkpoint instead of its last. Each
//! checkpoint's slot model is scored on N validation frames, by eval-seg's mIoU or by a
//! label-free score (`--select-by`); the best so far is copied to `OUT/best_slots.safetensors`
//! and every score goes to `OUT/selection.json` (both atomically), so a killed run resumes to
//! the same choice. At the end the best becomes `OUT/slots.safetensors`, with a
//! [`CheckpointSelection`] record in its metadata that says whether the choice read the
//! simulator's object ids.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use asolv_encoders::burn::tensor::Device;
use asolv_encoders::training::selection::CheckpointSelection;
use asolv_formats::{StateDict, write_atomic};
use serde::{Deserialize, Serialize};

use super::seg::{HeldOut, held_out_frames, validation_scores};

/// The merged slots the score is taken at: the paper's K.
const SELECT_K: usize = 4;

/// What a checkpoint is chosen by.
#[derive(Debug, Clone, PartialEq)]
pub enum Criterion {
    /// eval-seg's mIoU: reads the validation frames' object ids.
    Miou,
    /// [`super::seg::ValidationScores::cue_agreement`] with the backbone's cue head in this file: reads no labels.
    CueAgreement(PathBuf),
}

impl Criterion {
    fn metric(&self) -> &'static str {
        match self {
            Criterion::Miou => "miou",
            Criterion::CueAgreement(_) => "cue_agreement",
        }
    }
}

/// What `selection.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Scores {
    frames: usize,
    first_seed: u64,
    scene: String,
    #[serde(default = "miou_metric")]
    metric: String,
    /// (step, score) of every checkpoint scored so far.
    scores: Vec<(usize, f64)>,
    /// With a label-free metric, each checkpoint's validation mIoU as well: for the record,
    /// not the choice.
    #[serde(default)]
    validation_miou: Vec<(usize, f64)>,
}

fn miou_metric() -> String {
    Criterion::Miou.metric().into()
}

pub struct Selector {
    out: PathBuf,
    criterion: Criterion,
    state: Scores,
    /// The validation frames, rendered at the first checkpoint scored and kept for the rest.
    frames: Option<Vec<HeldOut>>,
    /// Where the scored checkpoints run.
    device: Device,
}

impl Selector {
    /// A selector for the run in `out`; with `resume`, the scores of its earlier sessions
    /// (which must have been taken the same way).
    pub fn open(out: &Path, criterion: Criterion, frames: usize, first_seed: u64, scene: &str, resume: bool, device: &Device) -> Result<Self> {
        let state = Scores { frames, first_seed, scene: scene.to_string(), metric: criterion.metric().into(), scores: vec![], validation_miou: vec![] };
        let path = out.join("selection.json");
        let state = match (resume, path.exists()) {
            (true, true) => {
                let found: Scores = serde_json::from_str(&std::fs::read_to_string(&path)?).with_context(|| format!("reading {}", path.display()))?;
                if (found.frames, found.first_seed, &found.scene, &found.metric) != (frames, first_seed, &state.scene, &state.metric) {
                    bail!(
                        "{} scored checkpoints by {} on {} frames of scene {} from seed {}; resume with the same --select-by, --select-frames and --select-first-seed",
                        path.display(),
                        found.metric,
                        found.frames,
                        found.scene,
                        found.first_seed
                    );
                }
                found
            }
            _ => state,
        };
        Ok(Selector { out: out.to_path_buf(), criterion, state, frames: None, device: device.clone() })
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
        let backbone = self.out.join("backbone.safetensors");
        let context = || format!("scoring step {step}'s checkpoint on the validation frames");
        if self.frames.is_none() {
            let state = &self.state;
            self.frames = Some(held_out_frames(&state.scene, state.frames, state.first_seed).context("rendering the validation frames")?);
        }
        let frames = self.frames.as_deref().expect("rendered above");
        let cue_head = match &self.criterion {
            Criterion::Miou => None,
            Criterion::CueAgreement(cue_head) => Some(cue_head.as_path()),
        };
        let scores = validation_scores(&backbone, &slots, cue_head, SELECT_K, frames, &self.device).with_context(context)?;
        let miou = scores.miou;
        let score = match scores.cue_agreement {
            None => miou,
            Some(agreement) => {
                self.state.validation_miou.push((step, miou));
                agreement
            }
        };
        tracing::info!(step, metric = self.criterion.metric(), score, miou, "checkpoint scored on the validation frames");
        let best_before = CheckpointSelection::best(&self.state.scores);
        self.state.scores.push((step, score));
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
            metric: self.criterion.metric().into(),
            labels: self.criterion == Criterion::Miou,
            validation_miou: self.state.validation_miou.clone(),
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
