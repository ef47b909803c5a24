//! One of the encoders a user picks by name: A-SOLV (which also gives slot masks), its
//! backbone's patch tokens pooled (`backbone-global`), or a global-embedding baseline of the
//! paper's Table I. The CLI's `encode` and the Python package both hold one.

use crate::{AsolvConfig, AsolvEncoder, BackboneGlobal, BaselineEncoder, Encoder, WeightSource};

pub enum AnyEncoder {
    Asolv(AsolvEncoder),
    Global(BackboneGlobal),
    Baseline(BaselineEncoder),
}

impl AnyEncoder {
    pub fn get(&self) -> &dyn Encoder {
        match self {
            AnyEncoder::Asolv(e) => e,
            AnyEncoder::Global(e) => e,
            AnyEncoder::Baseline(e) => e,
        }
    }

    /// The slot encoder, where there are slot masks to read.
    pub fn slots(&self) -> Option<&AsolvEncoder> {
        match self {
            AnyEncoder::Asolv(e) => Some(e),
            _ => None,
        }
    }

    /// What each frame's vector holds, in words: "4 slots x [what(128), where(10x10)]".
    pub fn layout(&self) -> String {
        match self {
            AnyEncoder::Asolv(e) => asolv_layout(e.config()),
            AnyEncoder::Global(e) => format!("global embedding ({}): the mean of the backbone's patch tokens", e.dim()),
            AnyEncoder::Baseline(e) => format!("global embedding ({})", e.dim()),
        }
    }

    /// The encoder's configuration, as the encode sidecar records it.
    pub fn config_json(&self) -> serde_json::Value {
        // Plain structs of numbers, strings and enums: serialising them cannot fail.
        match self {
            AnyEncoder::Asolv(e) => serde_json::to_value(e.config()).expect("config serialises"),
            AnyEncoder::Global(e) => e.identity()["config"].clone(),
            AnyEncoder::Baseline(e) => serde_json::to_value(e.config()).expect("config serialises"),
        }
    }

    pub fn weights(&self) -> &WeightSource {
        match self {
            AnyEncoder::Asolv(e) => e.weights(),
            AnyEncoder::Global(e) => e.weights(),
            AnyEncoder::Baseline(e) => e.weights(),
        }
    }
}

fn asolv_layout(config: &AsolvConfig) -> String {
    if config.head.what_only {
        format!("{} slots x what({})", config.head.k, config.slots.slot_dim)
    } else {
        let g = config.head.where_grid;
        format!("{} slots x [what({}), where({}x{})]", config.head.k, config.slots.slot_dim, g, g)
    }
}
