//! `asolv encoders`: the frame encoders asolv has, their output sizes and weight files.

use anyhow::Result;
use asolv_encoders::Baseline;
use asolv_encoders::global;
use asolv_encoders::head::HeadConfig;
use asolv_encoders::slots::SlotConfig;
use asolv_encoders::training::backbone::Supervision;
use asolv_encoders::training::selection::CheckpointSelection;
use clap::Args;
use serde::Serialize;

#[derive(Args, Debug, Clone)]
pub struct EncodersArgs {
    /// Print the list as JSON: [{"name", "dim", "weights", "supervision", "checkpoint_selection"}].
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
    /// How the embedded default's slot checkpoint was chosen (None: its run's last; baselines).
    pub checkpoint_selection: Option<CheckpointSelection>,
}

pub fn list() -> Result<Vec<EncoderEntry>> {
    let supervision = asolv_encoders::default_encoder::supervision()?;
    let selection = asolv_encoders::default_encoder::checkpoint_selection()?;
    let asolv = |k: usize, what_only: bool| {
        let head = HeadConfig { k, what_only, ..Default::default() };
        head.dim(SlotConfig::solv().slot_dim)
    };
    let asolv_weights = "none needed: asolv's embedded default; or --backbone-weights dinov2_vitb14_pretrain.pth --slot-weights SOLV_CHECKPOINT (SOLV's release or `asolv train-slots`)";
    let mut out = Vec::new();
    for k in [4, 6, 8] {
        for (name, what_only) in [(format!("asolv-k{k}"), false), (format!("asolv-k{k}-what"), true)] {
            out.push(EncoderEntry { name, dim: asolv(k, what_only), weights: asolv_weights.into(), supervision: supervision.clone(), checkpoint_selection: selection.clone() });
        }
    }
    out.push(EncoderEntry {
        name: global::NAME.into(),
        dim: asolv_encoders::default_encoder::backbone_config()?.embed_dim,
        weights: "the asolv rows' backbone without the slots, its patch tokens averaged (the embedded default's width; 768 with DINOv2 ViT-B/14)".into(),
        supervision: supervision.clone(),
        checkpoint_selection: None,
    });
    for b in Baseline::ALL {
        out.push(EncoderEntry { name: b.name().into(), dim: b.dim(), weights: format!("--baseline-weights {}=FILE: {}", b.name(), b.weights()), supervision: None, checkpoint_selection: None });
    }
    Ok(out)
}

pub fn run(args: &EncodersArgs) -> Result<()> {
    let entries = list()?;
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&entries)?)?;
    } else {
        outln!("| encoder | dim | weights | default backbone's supervision | slot checkpoint |\n|---|---:|---|---|---|")?;
        for e in &entries {
            let supervision = e.supervision.as_ref().map_or("-".to_string(), |s| s.summary());
            let checkpoint = match (&e.checkpoint_selection, &e.supervision) {
                (Some(s), _) => s.summary(),
                (None, Some(_)) => "the run's last".to_string(),
                (None, None) => "-".to_string(),
            };
            outln!("| {} | {} | {} | {supervision} | {checkpoint} |", e.name, e.dim, e.weights)?;
        }
    }
    Ok(())
}
