//! `asolv encoders`: the frame encoders asolv has, their output sizes and weight files.

use anyhow::Result;
use asolv_encoders::Baseline;
use asolv_encoders::head::HeadConfig;
use asolv_encoders::slots::SlotConfig;
use asolv_encoders::training::backbone::Supervision;
use clap::Args;
use serde::Serialize;

#[derive(Args, Debug, Clone)]
pub struct EncodersArgs {
    /// Print the list as JSON: [{"name", "dim", "weights", "supervision"}].
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
pub struct EncoderEntry {
    pub name: String,
    pub dim: usize,
    pub weights: String,
    /// What supervised the embedded default's backbone (asolv's encoders); None for baselines.
    pub supervision: Option<Supervision>,
}

pub fn list() -> Result<Vec<EncoderEntry>> {
    let supervision = asolv_encoders::default_encoder::supervision()?;
    let asolv = |k: usize, what_only: bool| {
        let head = HeadConfig { k, what_only, ..Default::default() };
        head.dim(SlotConfig::solv().slot_dim)
    };
    let asolv_weights = "none needed: asolv's embedded default; or --backbone-weights dinov2_vitb14_pretrain.pth --slot-weights SOLV_CHECKPOINT (SOLV's release or `asolv train-slots`)";
    let mut out = Vec::new();
    for k in [4, 6, 8] {
        for (name, what_only) in [(format!("asolv-k{k}"), false), (format!("asolv-k{k}-what"), true)] {
            out.push(EncoderEntry { name, dim: asolv(k, what_only), weights: asolv_weights.into(), supervision: supervision.clone() });
        }
    }
    for b in Baseline::ALL {
        out.push(EncoderEntry { name: b.name().into(), dim: b.dim(), weights: format!("--baseline-weights {}=FILE: {}", b.name(), b.weights()), supervision: None });
    }
    Ok(out)
}

pub fn run(args: &EncodersArgs) -> Result<()> {
    let entries = list()?;
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&entries)?)?;
    } else {
        outln!("| encoder | dim | weights | default backbone's supervision |\n|---|---:|---|---|")?;
        for e in &entries {
            let supervision = e.supervision.as_ref().map_or("-".to_string(), |s| s.summary());
            outln!("| {} | {} | {} | {supervision} |", e.name, e.dim, e.weights)?;
        }
    }
    Ok(())
}
