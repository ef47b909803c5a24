use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use asolv_encoders::burn::tensor::Device;
use asolv_encoders::masks::overlay;
use asolv_encoders::preprocess::{collect_image_paths, load_image};
use asolv_encoders::global;
use asolv_encoders::{AnyEncoder, AsolvConfig, BackboneGlobal, Baseline, WeightSource};
use image::RgbImage;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use super::encoder_args::{BaselineArgs, EncoderArgs, baseline_names};

#[derive(Args, Debug, Clone)]
pub struct EncodeArgs {
    /// Image files (PNG/JPEG) or folders of them (read in name order).
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// Output `.npy` of shape (frames, dim); a JSON sidecar is written beside it.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub encoder: EncoderArgs,
    /// Encode with a baseline of the paper's Table I instead of A-SOLV: resnet50, moco, byol,
    /// clip or dinov2 (weights from --baseline-weights NAME=FILE), or backbone-global (the
    /// A-SOLV encoder's backbone, from the encoder options, its patch tokens averaged).
    #[arg(long)]
    pub baseline: Option<String>,
    #[command(flatten)]
    pub baselines: BaselineArgs,
    /// Frames per forward pass.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Write PNG overlays of the merged slot masks on each input here.
    #[arg(long)]
    pub save_masks: Option<PathBuf>,
    /// Print the sidecar (what was computed, with which weights) as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
pub struct Sidecar {
    pub asolv_version: &'static str,
    pub encoder: String,
    /// How the matrix products were computed (`--matmul`): "f32 (FMA)", "bf16 (AMX)", ...
    pub matmul: &'static str,
    pub shape: [usize; 2],
    pub layout: String,
    pub config: serde_json::Value,
    pub weights: WeightSource,
    pub inputs: Vec<PathBuf>,
    pub output: PathBuf,
    pub masks_dir: Option<PathBuf>,
}

pub fn sidecar_path(out: &Path) -> PathBuf {
    out.with_extension("json")
}

pub fn run(args: &EncodeArgs, device: &Device) -> Result<Sidecar> {
    if args.batch == 0 {
        bail!("--batch must be at least 1");
    }
    let paths = collect_image_paths(&args.inputs)?;
    if paths.is_empty() {
        bail!("no PNG or JPEG images in {:?}", args.inputs);
    }
    let encoder = match args.baseline.as_deref() {
        None => AnyEncoder::Asolv(args.encoder.build(device)?),
        Some(global::NAME) if args.save_masks.is_some() => bail!("--save-masks needs slot masks: {} gives one global embedding per frame", global::NAME),
        Some(global::NAME) => AnyEncoder::Global(BackboneGlobal::new(args.encoder.build(device)?)),
        Some(name) => {
            let kind = Baseline::parse(name).with_context(|| format!("--baseline {name:?}: not {}, {}", global::NAME, baseline_names()))?;
            if args.save_masks.is_some() {
                bail!("--save-masks needs slot masks: {name} gives one global embedding per frame");
            }
            AnyEncoder::Baseline(args.baselines.spec(kind)?.build(device)?)
        }
    };
    let dim = encoder.get().dim();
    if asolv_encoders::matmul_mode() == asolv_encoders::Matmul::Bf16 && encoder.slots().is_some() {
        // Measured on the embedded default (docs/benchmarks.md): 10 of 12 rendered frames
        // moved by 1e-5 to 1e-2, two by 0.5-0.7.
        tracing::warn!("--matmul bf16 with a slot encoder: the merger's and the slot order's decisions can flip under bf16 rounding, changing whole slots on some frames; compare with an f32 encoding before training on it");
    }
    tracing::info!(frames = paths.len(), dim, encoder = %encoder.get().name(), "encoding");
    if let Some(dir) = &args.save_masks {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let bar = ProgressBar::new(paths.len() as u64).with_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} frames, {per_sec}, eta {eta}").expect("valid template"),
    );
    bar.set_message("encode");
    let mut all = Vec::with_capacity(paths.len() * dim);
    for chunk in paths.chunks(args.batch) {
        let frames = chunk.iter().map(|p| load_image(p)).collect::<Result<Vec<_>, _>>()?;
        match (encoder.slots(), &args.save_masks) {
            (Some(e), Some(dir)) => {
                let segmented = e.segment(&frames)?;
                save_masks(e.config(), &segmented.labels, &frames, chunk, dir)?;
                all.extend(segmented.output.representation.try_into_vec_as::<f32>().map_err(|e| anyhow::anyhow!("{e:?}"))?);
            }
            _ => all.extend(encoder.get().encode(&frames)?),
        }
        bar.inc(chunk.len() as u64);
    }
    bar.finish();
    if let Some(parent) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    asolv_formats::npy::write(&args.out, &[paths.len(), dim], &all)?;
    let sidecar = Sidecar {
        asolv_version: env!("CARGO_PKG_VERSION"),
        encoder: encoder.get().name(),
        matmul: asolv_encoders::matmul_description(),
        shape: [paths.len(), dim],
        layout: encoder.layout(),
        config: encoder.config_json(),
        weights: encoder.weights().clone(),
        inputs: paths,
        output: args.out.clone(),
        masks_dir: args.save_masks.clone(),
    };
    let text = serde_json::to_string_pretty(&sidecar)?;
    asolv_formats::write_atomic(&sidecar_path(&args.out), text.as_bytes())?;
    if args.json {
        outln!("{text}")?;
    } else {
        outln!("wrote {} ({} frames x {dim}) and {}", args.out.display(), sidecar.shape[0], sidecar_path(&args.out).display())?;
    }
    Ok(sidecar)
}

/// One PNG per frame with its merged slots' segments overlaid.
fn save_masks(config: &AsolvConfig, labels: &[Vec<u8>], frames: &[RgbImage], paths: &[PathBuf], dir: &Path) -> Result<()> {
    for ((frame, path), labels) in frames.iter().zip(paths).zip(labels) {
        let img = overlay(frame, labels, config.head.k);
        let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let target = dir.join(format!("{name}_masks.png"));
        img.save(&target).with_context(|| format!("writing {}", target.display()))?;
    }
    Ok(())
}
