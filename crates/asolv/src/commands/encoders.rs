//! `asolv encoders`: the frame encoders asolv has, their output sizes and weight files.

use anyhow::Result;
use asolv_encoders::Baseline;
use asolv_encoders::head::HeadConfig;
use asolv_encoders::slots::SlotConfig;
use clap::Args;
use serde::Serialize;

#[derive(Args, Debug, Clone)]
pub struct EncodersArgs {
    /// Print the list as JSON: [{"name", "dim", "weights"}].
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
pub struct EncoderEntry {
    pub name: String,
    pub dim: usize,
    pub weights: String,
}

pub fn list() -> Vec<EncoderEntry> {
    let asolv = |k: usize, what_only: bool| {
        let head = HeadConfig { k, what_only, ..Default::default() };
        head.dim(SlotConfig::solv().slot_dim)
    };
    let asolv_weights = "none needed: asolv's embedded default; or --backbone-weights dinov2_vitb14_pretrain.pth --slot-weights SOLV_CHECKPOINT (SOLV's release or `asolv train-slots`)";
    let mut out = Vec::new();
    for k in [4, 6, 8] {
        out.push(EncoderEntry { name: format!("asolv-k{k}"), dim: asolv(k, false), weights: asolv_weights.into() });
        out.push(EncoderEntry { name: format!("asolv-k{k}-what"), dim: asolv(k, true), weights: asolv_weights.into() });
    }
    for b in Baseline::ALL {
        out.push(EncoderEntry { name: b.name().into(), dim: b.dim(), weights: format!("--baseline-weights {}=FILE: {}", b.name(), b.weights()) });
    }
    out
}

pub fn run(args: &EncodersArgs) -> Result<()> {
    let entries = list();
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&entries)?)?;
    } else {
        outln!("| encoder | dim | weights |\n|---|---:|---|")?;
        for e in &entries {
            outln!("| {} | {} | {} |", e.name, e.dim, e.weights)?;
        }
    }
    Ok(())
}
