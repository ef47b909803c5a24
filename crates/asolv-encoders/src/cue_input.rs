//! The cue input (asolv's; not in SOLV): the values a pretrained backbone's cue head predicts for
//! each token ([`CueHead::clustering_values`], the colour of what stands out), appended to the
//! backbone's features as the slot model's input. The clustering loss pulls the binder towards
//! those values only through its loss; with them in its input, slot attention can group tokens
//! by them directly. The frozen head travels inside the slot file, so an encoder built from it
//! computes the same input as training did.

use std::collections::HashMap;

use asolv_formats::StateDict;
use burn::tensor::{Device, Tensor};

use crate::EncoderError;
use crate::training::backbone::CueHead;

/// The slot file's metadata key: the cue head's own metadata plus `scale`.
pub const CUE_INPUT_KEY: &str = "cue_input";
/// Where the slot file holds the cue head's tensors.
const PREFIX: &str = "cue_input.";

pub struct CueInput {
    head: CueHead,
    scale: f32,
}

impl CueInput {
    pub fn new(head: CueHead, scale: f32) -> Self {
        CueInput { head, scale }
    }

    /// How many values it appends to each token.
    pub fn channels(&self) -> usize {
        self.head.value_channels()
    }

    /// features (B, N, D) -> (B, N, D + C): each token's features, then its cue values times
    /// the scale (which sets their weight against the D feature channels in the binder's
    /// layer norm).
    pub fn append(&self, features: Tensor<3>) -> Tensor<3> {
        let values = self.head.clustering_values(features.clone()) * self.scale;
        Tensor::cat(vec![features, values], 2)
    }

    /// Adds the cue head `head` (its file's dict) and `scale` to a slot file's tensors and
    /// metadata.
    pub fn embed(head: &StateDict, scale: f32, slots: &mut StateDict, meta: &mut HashMap<String, String>) {
        for (k, v) in &head.tensors {
            slots.insert(format!("{PREFIX}{k}"), v.clone());
        }
        let mut info = head.info.clone();
        info.insert("scale".into(), serde_json::json!(scale));
        meta.insert(CUE_INPUT_KEY.into(), serde_json::Value::Object(info).to_string());
    }

    /// The cue input a slot file carries (None where it has none), checked against the
    /// `backbone` it runs on, of width `embed_dim` and patch size `patch`.
    pub fn from_slot_dict(slots: &StateDict, backbone: &StateDict, embed_dim: usize, patch: usize, device: &Device) -> Result<Option<Self>, EncoderError> {
        let Some(meta) = slots.info.get(CUE_INPUT_KEY) else { return Ok(None) };
        let bad = |m: String| EncoderError::Config(format!("slot file's cue input: {m}"));
        let mut info = meta.as_object().cloned().ok_or_else(|| bad(format!("metadata {CUE_INPUT_KEY:?} is {meta}, not an object")))?;
        let scale = info.remove("scale").and_then(|s| s.as_f64()).ok_or_else(|| bad("no numeric \"scale\"".into()))? as f32;
        if !scale.is_finite() {
            return Err(bad(format!("scale {scale} is not finite")));
        }
        let mut head = slots.sub(PREFIX);
        head.info = info;
        let head = CueHead::from_dict(&head, backbone, embed_dim, patch, device).map_err(|e| bad(e.to_string()))?;
        Ok(Some(CueInput { head, scale }))
    }

    /// A slot file's dict without the cue input's tensors: what SOLV's loader reads.
    pub fn without(mut slots: StateDict) -> StateDict {
        slots.tensors.retain(|k, _| !k.starts_with(PREFIX));
        slots
    }
}
