use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use super::encode::{self, EncodeArgs};
use crate::samples;

#[derive(Args, Debug)]
pub struct DemoArgs {
    /// Report folder.
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Number of sample frames.
    #[arg(long, default_value_t = 6)]
    pub frames: u32,
    /// Print the encode summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// For now: sample frames -> A-SOLV (randomly initialised: no trained weights can be
/// downloaded here) -> representations and slot-mask overlays.
pub fn run(args: &DemoArgs) -> Result<()> {
    let frames = samples::write(&args.out.join("frames"), args.frames)?;
    tracing::info!(frames = frames.len(), dir = %args.out.join("frames").display(), "wrote sample frames");
    let encode = EncodeArgs {
        inputs: vec![args.out.join("frames")],
        out: args.out.join("representations.npy"),
        backbone_weights: None,
        slot_weights: None,
        random_init: Some(0),
        backbone: "vitb14".into(),
        slots: 4,
        what_only: false,
        where_scale: None,
        batch: 8,
        save_masks: Some(args.out.join("masks")),
        json: args.json,
    };
    let sidecar = encode::run(&encode)?;
    if !args.json {
        println!(
            "A-SOLV ({}): {} frames -> {} floats each ({}); weights: randomly initialised (seed 0), \
             not trained: the masks show the pipeline, not a segmentation.\nmask overlays: {}",
            sidecar.encoder,
            sidecar.shape[0],
            sidecar.shape[1],
            sidecar.layout,
            args.out.join("masks").display()
        );
    }
    Ok(())
}
