//! The encoder options every command that encodes frames shares, and what a policy records
//! about its representation so that `eval` rebuilds the same one.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use asolv_encoders::burn::tensor::Device;
use asolv_encoders::dinov2::DinoV2Config;
use asolv_encoders::head::HeadConfig;
use asolv_encoders::slots::SlotConfig;
use asolv_encoders::global::{self, BackboneGlobal};
use asolv_encoders::{AsolvConfig, AsolvEncoder, Baseline, BaselineEncoder, Encoder};
use asolv_eval::Representation;
use clap::Args;
use serde::{Deserialize, Serialize};

#[derive(Args, Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EncoderArgs {
    /// DINOv2 weights: the official `dinov2_vitb14_pretrain.pth`, or safetensors (official or
    /// Hugging Face names).
    #[arg(long, requires = "slot_weights")]
    pub backbone_weights: Option<PathBuf>,
    /// SOLV checkpoint (`torch.save` with `module.`-prefixed keys, or safetensors).
    #[arg(long, requires = "backbone_weights")]
    pub slot_weights: Option<PathBuf>,
    /// Use randomly initialised weights with this seed (tests and baselines: the features mean
    /// nothing). With no weights and no seed, asolv's embedded default encoder is used.
    #[arg(long, conflicts_with_all = ["backbone_weights", "slot_weights"])]
    pub random_init: Option<u64>,
    /// Backbone size for --random-init: vits14, vitb14, or demo (4 blocks of 192, for 2 cores).
    #[arg(long, default_value = "vitb14")]
    pub backbone: String,
    /// Input size HxW for --random-init (multiples of 14; SOLV's is 336x504).
    #[arg(long, default_value = "336x504")]
    pub image_size: String,
    /// Merged slots K (paper: 4; ablations 6, 8).
    #[arg(long, default_value_t = 4)]
    pub slots: usize,
    /// Ablation: "what" vectors only (K * 128).
    #[arg(long)]
    pub what_only: bool,
    /// Softmax scale of the "where" grid (default: the number of tokens, 864 at 336x504).
    #[arg(long)]
    pub where_scale: Option<f32>,
}

/// "HxW" given to `flag`, in cells of `patch` pixels.
pub fn parse_size(flag: &str, s: &str, patch: usize) -> Result<(usize, usize)> {
    let (h, w) = s.split_once('x').with_context(|| format!("{flag} {s:?} is not HxW"))?;
    let (h, w): (usize, usize) = (h.trim().parse().with_context(|| format!("{flag} {s:?}"))?, w.trim().parse().with_context(|| format!("{flag} {s:?}"))?);
    if h == 0 || w == 0 || h % patch != 0 || w % patch != 0 {
        bail!("{flag} {s}: both sides must be positive multiples of {patch}");
    }
    Ok((h / patch, w / patch))
}

impl EncoderArgs {
    pub fn build(&self, device: &Device) -> Result<AsolvEncoder> {
        let head = HeadConfig { k: self.slots, where_scale: self.where_scale, what_only: self.what_only, ..Default::default() };
        match (&self.backbone_weights, &self.slot_weights, self.random_init) {
            (Some(b), Some(s), None) => Ok(AsolvEncoder::from_files(b, s, head, device)?),
            (None, None, Some(seed)) => {
                let backbone = DinoV2Config::named(&self.backbone)
                    .with_context(|| format!("unknown backbone {:?} (vits14, vitb14 or demo)", self.backbone))?;
                let grid = parse_size("--image-size", &self.image_size, backbone.patch_size)?;
                let slots = SlotConfig::for_backbone(backbone.embed_dim, grid);
                let encoder = AsolvEncoder::random(AsolvConfig { backbone, slots, head }, seed, device)?;
                tracing::warn!("encoder weights are RANDOM (seed {seed}): its features carry no learned meaning");
                Ok(encoder)
            }
            (None, None, None) => {
                let encoder = AsolvEncoder::embedded_default(head, device)?;
                tracing::info!(
                    "no weights given: using asolv's embedded default encoder (SOLV's slot model on a small ViT/8 pretrained on simulator videos \
                     without labels; pass --backbone-weights DINOV2 --slot-weights SOLV for the paper's)"
                );
                Ok(encoder)
            }
            _ => bail!("pass both --backbone-weights DINOV2 and --slot-weights SOLV_CHECKPOINT, or --random-init SEED, or neither (the embedded default)"),
        }
    }
}

/// The baseline encoders' weight files (Table I: resnet50, moco, byol, clip, dinov2).
#[derive(Args, Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BaselineArgs {
    /// A baseline's weight file, NAME=FILE (repeatable; `asolv encoders` lists each expected
    /// file). A baseline given none is randomly initialised and labelled "(random init)".
    #[arg(long = "baseline-weights", value_name = "NAME=FILE")]
    pub weights: Vec<String>,
    /// Seed of randomly initialised baselines.
    #[arg(long, default_value_t = 0)]
    pub baseline_seed: u64,
}

impl BaselineArgs {
    /// Every `--baseline-weights` entry, checked: which baseline, which file.
    pub fn files(&self) -> Result<Vec<(Baseline, PathBuf)>> {
        self.weights
            .iter()
            .map(|entry| {
                let (name, path) = entry.split_once('=').with_context(|| format!("--baseline-weights {entry:?} is not NAME=FILE"))?;
                let named = Baseline::parse(name.trim()).with_context(|| format!("--baseline-weights {entry:?}: unknown encoder {name:?} (see `asolv encoders`)"))?;
                Ok((named, PathBuf::from(path)))
            })
            .collect()
    }

    /// The weights of one baseline as a policy records them (the last file given for it).
    pub fn spec(&self, kind: Baseline) -> Result<BaselineSpec> {
        let file = self.files()?.into_iter().filter(|(named, _)| *named == kind).map(|(_, path)| path).last();
        Ok(BaselineSpec { kind, weights: file, seed: self.baseline_seed })
    }
}

/// One baseline encoder and its weights (none: random init with `seed`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BaselineSpec {
    pub kind: Baseline,
    pub weights: Option<PathBuf>,
    pub seed: u64,
}

impl BaselineSpec {
    pub fn build(&self, device: &Device) -> Result<BaselineEncoder> {
        match &self.weights {
            Some(path) => Ok(BaselineEncoder::from_file(self.kind, path, device)?),
            None => {
                tracing::warn!(
                    "{}: no --baseline-weights {}=FILE given, so its weights are RANDOM (seed {}): its features carry no learned meaning",
                    self.kind.name(),
                    self.kind.name(),
                    self.seed
                );
                Ok(BaselineEncoder::random(self.kind, self.seed, device))
            }
        }
    }
}

/// What a policy observes, as given on the command line and recorded in its checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReprSpec {
    /// joints, privileged, asolv, backbone-global (the asolv encoder's backbone, pooled), or a
    /// baseline's name.
    pub kind: String,
    pub encoder: Option<EncoderArgs>,
    #[serde(default)]
    pub baseline: Option<BaselineSpec>,
}

/// A built representation (owning its encoder).
pub struct Built {
    kind: String,
    encoder: Option<Box<dyn Encoder>>,
}

impl Built {
    pub fn representation(&self) -> Representation<'_> {
        match (self.kind.as_str(), &self.encoder) {
            ("privileged", _) => Representation::Privileged,
            (_, Some(e)) => Representation::Encoded(e.as_ref()),
            _ => Representation::JointsOnly,
        }
    }
}

impl ReprSpec {
    pub fn new(kind: &str, encoder: &EncoderArgs, baselines: &BaselineArgs) -> Result<Self> {
        let spec = |encoder, baseline| ReprSpec { kind: kind.into(), encoder, baseline };
        match kind {
            "joints" | "privileged" => Ok(spec(None, None)),
            "asolv" | global::NAME => Ok(spec(Some(encoder.clone()), None)),
            other => match Baseline::parse(other) {
                Some(b) => Ok(spec(None, Some(baselines.spec(b)?))),
                None => bail!("unknown representation {other:?}: joints, privileged, asolv, {}, {}", global::NAME, baseline_names()),
            },
        }
    }

    pub fn build(&self, device: &Device) -> Result<Built> {
        let encoder: Option<Box<dyn Encoder>> = match (&self.encoder, &self.baseline) {
            (Some(e), _) if self.kind == global::NAME => Some(Box::new(BackboneGlobal::new(e.build(device)?))),
            (Some(e), _) => Some(Box::new(e.build(device)?)),
            (None, Some(b)) => Some(Box::new(b.build(device)?)),
            (None, None) => None,
        };
        Ok(Built { kind: self.kind.clone(), encoder })
    }
}

/// "resnet50, moco, byol, clip or dinov2"
pub fn baseline_names() -> String {
    let names: Vec<&str> = Baseline::ALL.iter().map(|b| b.name()).collect();
    format!("{} or {}", names[..names.len() - 1].join(", "), names[names.len() - 1])
}
