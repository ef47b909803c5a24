//! Which of a run's checkpoints a slot file is, when it is not simply the last: `asolv
//! train-slots --select-frames N` scores every checkpoint on N validation frames and keeps the
//! best. The score reads the simulator's object ids, so the choice (not the loss) used labels;
//! the record says so, in the slot file's metadata and from there in every encoder's identity.

use std::collections::HashMap;

use asolv_formats::{FormatError, StateDict};
use serde::{Deserialize, Serialize};

/// How a slot file's checkpoint was chosen, and its score.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointSelection {
    /// What was maximised: "miou" (eval-seg's Hungarian-matched mean IoU over the objects in
    /// view) or "cue_agreement" (the Rand index between the model's segmentation and the k-means
    /// of its backbone's cue values, which reads no labels).
    pub metric: String,
    /// Whether labels went into the choice (the ray-cast object ids of the validation frames).
    pub labels: bool,
    /// With a label-free metric, every checkpoint's validation mIoU too, (step, mIoU): read
    /// for the record after the choice, not in it.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub validation_miou: Vec<(usize, f64)>,
    /// The validation frames: eval-seg's protocol from this seed, never its own held-out seeds.
    pub frames: usize,
    pub first_seed: u64,
    /// The checkpoint kept, of how many steps in all, and its score.
    pub step: usize,
    pub of_steps: usize,
    pub score: f64,
    /// Every checkpoint's score, (step, score), so the choice can be checked.
    pub scores: Vec<(usize, f64)>,
}

impl CheckpointSelection {
    /// The metadata key that holds it.
    pub const KEY: &'static str = "checkpoint_selection";

    /// The record in a slot file's metadata, or None where its checkpoint is simply the last.
    pub fn of(dict: &StateDict) -> Result<Option<Self>, String> {
        let found = dict.info.get(Self::KEY);
        found.map(|v| serde_json::from_value(v.clone()).map_err(|e| format!("metadata {:?} is not a checkpoint-selection record ({e}): {v}", Self::KEY))).transpose()
    }

    /// The best of `scores` (the earliest among equals): (step, score).
    pub fn best(scores: &[(usize, f64)]) -> Option<(usize, f64)> {
        scores.iter().copied().filter(|(_, s)| s.is_finite()).fold(None, |best, (step, s)| match best {
            Some((_, b)) if b >= s => best,
            _ => Some((step, s)),
        })
    }

    /// One line for people: "checkpoint 100 of 200, best validation miou 0.462 on 20 labelled frames".
    pub fn summary(&self) -> String {
        let labelled = if self.labels { "labelled" } else { "unlabelled" };
        format!("checkpoint {} of {}, best validation {} {:.3} on {} {labelled} frames", self.step, self.of_steps, self.metric, self.score, self.frames)
    }

    /// Writes `dict` to `path` with its metadata and this record added.
    pub fn write_with(&self, dict: &StateDict, path: &std::path::Path) -> Result<(), FormatError> {
        let mut meta: HashMap<String, String> = dict.info.iter().map(|(k, v)| (k.clone(), v.to_string())).collect();
        meta.insert(Self::KEY.to_string(), serde_json::to_string(self).expect("a selection record serialises"));
        asolv_formats::safetensors_io::write(path, dict, meta)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use asolv_formats::HostTensor;

    fn record() -> CheckpointSelection {
        CheckpointSelection { metric: "miou".into(), labels: true, validation_miou: vec![], frames: 20, first_seed: 3_500_000, step: 20, of_steps: 30, score: 0.5, scores: vec![(10, 0.25), (20, 0.5), (30, 0.5)] }
    }

    #[test]
    fn the_best_checkpoint_is_the_highest_score_and_the_earliest_of_a_tie() {
        assert_eq!(CheckpointSelection::best(&record().scores), Some((20, 0.5)));
        assert_eq!(CheckpointSelection::best(&[(10, f64::NAN), (20, 0.1)]), Some((20, 0.1)), "an undefined score is never chosen");
        assert_eq!(CheckpointSelection::best(&[]), None);
    }

    #[test]
    fn the_record_round_trips_through_a_slot_file_and_keeps_its_other_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let mut dict = StateDict::default();
        dict.insert("w", HostTensor::f32(vec![2], vec![1.0, 2.0]));
        dict.info.insert("format".into(), serde_json::json!("asolv-solv"));
        dict.info.insert("grid".into(), serde_json::json!([24, 32]));
        let path = dir.path().join("slots.safetensors");
        record().write_with(&dict, &path).unwrap();
        let read = StateDict::load(&path).unwrap();
        assert_eq!(CheckpointSelection::of(&read).unwrap(), Some(record()));
        assert_eq!((read.info["format"].clone(), read.info["grid"].clone()), (serde_json::json!("asolv-solv"), serde_json::json!([24, 32])));
        assert_eq!(read.get("w").unwrap(), dict.get("w").unwrap());
        let free = CheckpointSelection { metric: "cue_agreement".into(), labels: false, validation_miou: vec![(10, 0.2), (20, 0.1), (30, 0.3)], ..record() };
        free.write_with(&dict, &path).unwrap();
        assert_eq!(CheckpointSelection::of(&StateDict::load(&path).unwrap()).unwrap(), Some(free.clone()), "with the mIoU beside a label-free choice");
        assert!(free.summary().ends_with("on 20 unlabelled frames"), "{}", free.summary());
        assert_eq!(CheckpointSelection::of(&dict).unwrap(), None, "no record: the last checkpoint");
        dict.info.insert(CheckpointSelection::KEY.into(), serde_json::json!({"metric": 3}));
        assert!(CheckpointSelection::of(&dict).unwrap_err().contains("not a checkpoint-selection record"));
    }
}
