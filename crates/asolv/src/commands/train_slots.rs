//! `asolv train-slots`: SOLV's training on videos (frame folders, an `asolv collect` dataset, or
//! scripted-expert rollouts rendered on the fly), from scratch or from SOLV/DINOv2 weights.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use asolv_data::{DatasetIndex, Episode};
use asolv_encoders::burn::tensor::Device;
use asolv_encoders::dinov2::from_hf_names;
use asolv_encoders::preprocess::resize_plane;
use asolv_encoders::slots::PixelReadout;
use asolv_encoders::training::videos::{FrameFolders, InMemoryVideos, VideoSource, median_frame};
use asolv_encoders::dinov2::DinoV2Config;
use asolv_encoders::training::backbone::Supervision;
use asolv_encoders::training::backbone::{CUE_HEAD_FILE, CueHead};
use asolv_encoders::training::{ClusterValues, ModelInit, Target, TrainConfig, checkpointed_steps, train_slots};
use asolv_eval::plot::line_plot;
use asolv_formats::StateDict;
use asolv_sim::expert::{Expert, ExpertConfig};
use asolv_sim::{PourEnv, Renderer, Scene};
use clap::Args;
use image::RgbImage;
use image::imageops::FilterType;
use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};

use super::select::{Criterion, Selector};

#[derive(Args, Debug)]
pub struct TrainSlotsArgs {
    /// sim-default (asolv's embedded default: SOLV's slot model on the frozen features of a
    /// backbone pretrained by `asolv train-backbone`, given by --backbone-weights), sim-scratch
    /// (the first default: a small ViT from scratch on pixel patches, whose slots follow
    /// colour) or solv (SOLV's recipe on frozen DINOv2 ViT-B/14 features; needs
    /// --backbone-weights).
    #[arg(long, default_value = "sim-default")]
    pub preset: String,
    /// Frame folders: one sub-folder of JPEG/PNG frames per video (YouTube-VIS layout).
    #[arg(long, conflicts_with_all = ["dataset", "sim_episodes"])]
    pub videos: Option<PathBuf>,
    /// An `asolv collect` dataset: its episodes re-rendered every --frame-step steps.
    #[arg(long, conflicts_with = "sim_episodes")]
    pub dataset: Option<PathBuf>,
    /// Scripted-expert rollouts (noise drawn from [0, --max-noise]) rendered every --frame-step
    /// steps, from seeds --first-seed.. (far from the collection's, evaluation's and eval-seg's).
    #[arg(long)]
    pub sim_episodes: Option<usize>,
    #[command(flatten)]
    pub expert: ExpertVideoArgs,
    /// DINOv2 weights for the backbone (official `.pth` or safetensors).
    #[arg(long)]
    pub backbone_weights: Option<PathBuf>,
    /// Fine-tune from this SOLV checkpoint (model only; fresh optimizer), as the paper does.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Transformer blocks of the from-scratch backbone (sim-scratch: 2; 0 = patch embedding only).
    #[arg(long)]
    pub backbone_depth: Option<usize>,
    /// Patch size of the from-scratch backbone, at the preset's input size (sim-scratch: 8,
    /// a 12 x 16 token grid at 96 x 128).
    #[arg(long)]
    pub patch_size: Option<usize>,
    /// What the decoder reconstructs (default: the preset's): pixel_patches,
    /// pixel_patches_and_depth or foreground_patches (simulator videos only), or
    /// backbone_features.
    #[arg(long)]
    pub target: Option<String>,
    /// Start every slot at the frame's centre instead of at learned positions, or at seeded ones
    /// (see docs/training.md).
    #[arg(long, conflicts_with = "seeded_slot_starts")]
    pub centred_slot_starts: bool,
    /// Start each frame's slots at its tokens farthest apart in feature space, each slot as its
    /// token's embedding, instead of at learned starts (see docs/training.md).
    #[arg(long)]
    pub seeded_slot_starts: bool,
    /// Give the decoder a background layer behind the slots that paints the videos' median
    /// frame (pixel_patches target; a fixed camera's videos): slots are left to what moves or
    /// differs between videos.
    #[arg(long)]
    pub background_layer: bool,
    /// Weight of the motion-mask loss (with --background-layer): slots must take the pixels
    /// that differ from the median frame, the background the rest.
    #[arg(long)]
    pub motion_mask_weight: Option<f64>,
    /// Weight of the chromaticity clustering loss on the spatial binder's assignment; the
    /// trained model then segments by that assignment (see docs/training.md).
    #[arg(long)]
    pub cluster_weight: Option<f64>,
    /// What the clustering loss clusters: chromaticity (the pixels' colour), backbone_features
    /// (a frozen pretrained backbone's tokens) or backbone_cues (the cues an `asolv
    /// train-backbone` backbone predicts, by its cue head).
    #[arg(long)]
    pub cluster_on: Option<String>,
    /// Weigh each token of the clustering loss by the inverse of how many tokens of its frame
    /// share its colour, so that every thing in a frame counts alike (--cluster-on
    /// backbone_cues with a cue head of the moving or raised cues). On in sim-default;
    /// `--cluster-balanced false` turns it off.
    #[arg(long, num_args = 0..=1, default_missing_value = "true")]
    pub cluster_balanced: Option<bool>,
    /// Weight of the slot-value loss: each slot's first channels carry the mean clustering
    /// value of its tokens (needs --cluster-weight above 0; see docs/training.md).
    #[arg(long)]
    pub slot_value_weight: Option<f64>,
    /// How many times its tokens' values a slot carries under the slot-value loss, so that the
    /// merger's distances between slots follow them [default: 1].
    #[arg(long)]
    pub slot_value_scale: Option<f64>,
    /// The cue head for --cluster-on backbone_cues and --cue-input-scale [default:
    /// cue_head.safetensors beside --backbone-weights].
    #[arg(long)]
    pub cue_head: Option<PathBuf>,
    /// The spatial binder reads the cue head's values (the colour of what stands out) beside the
    /// backbone's features, this many times them (0: the features alone, as SOLV; see
    /// docs/training.md). The slot file then carries the head.
    #[arg(long)]
    pub cue_input_scale: Option<f64>,
    /// How the trained model reads each pixel's slot (upsampled, chromaticity or moving_colour;
    /// default: chromaticity with --cluster-weight, else upsampled): recorded in the slot file
    /// and used to score checkpoints with --select-frames. moving_colour reads the backbone's
    /// cue head, which OUT then holds beside its backbone.
    #[arg(long)]
    pub pixels: Option<PixelReadout>,
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Optimizer steps per epoch (default: the preset's for sim-default and sim-scratch; frames / batch for solv).
    #[arg(long)]
    pub steps_per_epoch: Option<usize>,
    #[arg(long)]
    pub batch_size: Option<usize>,
    #[arg(long)]
    pub lr: Option<f64>,
    /// Slots of the spatial binder (sim presets: 8; at least the K = 4 the head merges to).
    #[arg(long)]
    pub slots: Option<usize>,
    /// The merger's cosine-distance cut in training (SOLV: 0.12; 0: slots are never merged in
    /// training, only by the head at K).
    #[arg(long)]
    pub merge_distance: Option<f64>,
    /// Global gradient-norm bound (SOLV: 1; ISA's pixel configurations: 0.05).
    #[arg(long)]
    pub grad_clip: Option<f32>,
    /// Fraction of the steps spent warming the learning rate up (SOLV: 0.05).
    #[arg(long)]
    pub warmup_fraction: Option<f64>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long)]
    pub checkpoint_every: Option<usize>,
    /// Keep the best checkpoint instead of the last: score each (every --checkpoint-every
    /// steps) by eval-seg's mIoU at K = 4 on this many validation frames, and end with
    /// slots.safetensors as the best. The score reads the simulator's object ids, so the
    /// choice uses labels (the loss never does); train.json and the slot file's metadata say
    /// so. 0: the last checkpoint.
    #[arg(long, default_value_t = 0)]
    pub select_frames: usize,
    /// First seed of the validation frames (eval-seg's held-out frames are 3,000,000..).
    #[arg(long, default_value_t = 3_500_000)]
    pub select_first_seed: u64,
    /// What --select-frames keeps the best checkpoint by: miou (eval-seg's, which reads the
    /// validation frames' object ids) or cue_agreement (the Rand index between the model's
    /// segmentation and the k-means of the backbone's cue values: no labels; needs the cue
    /// head, see --cue-head). With cue_agreement each checkpoint's mIoU is recorded as well.
    #[arg(long, default_value = "miou")]
    pub select_by: String,
    /// Continue the run already in --out from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
    #[arg(long, default_value = "out/train-slots")]
    pub out: PathBuf,
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: &TrainSlotsArgs, device: &Device) -> Result<()> {
    let started = Instant::now();
    let mut config = match args.preset.as_str() {
        "sim-default" => TrainConfig::sim_default(),
        "sim-scratch" => TrainConfig::sim_scratch(),
        "solv" => TrainConfig::solv(1),
        other => bail!("unknown preset {other:?}: sim-default, sim-scratch or solv"),
    };
    if let Some(target) = &args.target {
        config.target = serde_json::from_value(serde_json::json!(target)).map_err(|_| anyhow::anyhow!("unknown target {target:?}: pixel_patches, pixel_patches_and_depth, foreground_patches or backbone_features"))?;
        config.slots.target_dim = config.target.dim(config.backbone.patch_size, config.backbone.embed_dim);
    }
    if let Some(p) = args.patch_size {
        let (h, w) = config.input_size();
        if p == 0 || h % p != 0 || w % p != 0 || args.backbone_weights.is_some() {
            bail!("--patch-size {p} must divide the {h}x{w} input, and applies to a backbone trained from scratch only");
        }
        config.backbone.patch_size = p;
        config.slots.grid = (h / p, w / p);
        config.slots.target_dim = config.target.dim(p, config.backbone.embed_dim);
    }
    config.slots.background_layer |= args.background_layer;
    config.seed = args.seed;
    config.learned_slot_starts &= !args.centred_slot_starts;
    config.slots.seeded_starts &= !args.centred_slot_starts;
    config.slots.seeded_starts |= args.seeded_slot_starts;
    config.backbone.depth = args.backbone_depth.unwrap_or(config.backbone.depth);
    config.epochs = args.epochs.unwrap_or(config.epochs);
    config.steps_per_epoch = args.steps_per_epoch.unwrap_or(config.steps_per_epoch);
    config.batch_size = args.batch_size.unwrap_or(config.batch_size);
    config.lr = args.lr.unwrap_or(config.lr);
    config.slots.num_slots = args.slots.unwrap_or(config.slots.num_slots);
    config.merge_distance = args.merge_distance.unwrap_or(config.merge_distance);
    config.grad_clip = args.grad_clip.unwrap_or(config.grad_clip);
    config.warmup_fraction = args.warmup_fraction.unwrap_or(config.warmup_fraction);
    config.checkpoint_every = args.checkpoint_every.unwrap_or(config.checkpoint_every);
    config.motion_mask_weight = args.motion_mask_weight.unwrap_or(config.motion_mask_weight);
    config.set_cluster_weight(args.cluster_weight.unwrap_or(config.cluster_weight));
    config.slot_value_weight = args.slot_value_weight.unwrap_or(config.slot_value_weight);
    config.slot_value_scale = args.slot_value_scale.unwrap_or(config.slot_value_scale);
    config.cluster_balanced = args.cluster_balanced.unwrap_or(config.cluster_balanced);
    if let Some(on) = &args.cluster_on {
        config.cluster_on = serde_json::from_value(serde_json::json!(on)).map_err(|_| anyhow::anyhow!("unknown --cluster-on {on:?}: chromaticity, backbone_features or backbone_cues"))?;
    }
    config.cue_input_scale = args.cue_input_scale.unwrap_or(config.cue_input_scale);
    config.slots.pixels = args.pixels.unwrap_or(config.slots.pixels);

    let mut init = ModelInit::default();
    let cue_head_file = args.backbone_weights.as_ref().map(|path| args.cue_head.clone().unwrap_or_else(|| path.with_file_name(CUE_HEAD_FILE)));
    let criterion = match args.select_by.as_str() {
        "miou" => Criterion::Miou,
        "cue_agreement" => Criterion::CueAgreement(cue_head_file.clone().context("--select-by cue_agreement reads the cue head of the backbone: pass --backbone-weights (the head beside it, or given by --cue-head)")?),
        other => bail!("unknown --select-by {other:?}: miou or cue_agreement"),
    };
    if let Some(path) = &args.backbone_weights {
        let dict = from_hf_names(StateDict::load(path)?);
        if args.preset.starts_with("sim-") {
            use_pretrained_backbone(&mut config, &dict, args.target.is_none()).with_context(|| format!("backbone {}", path.display()))?;
        }
        if config.cluster_on == ClusterValues::BackboneCues || config.cue_input_scale > 0.0 {
            let file = cue_head_file.clone().expect("set with --backbone-weights");
            let head = StateDict::load(&file).with_context(|| format!("--cluster-on backbone_cues and --cue-input-scale read the backbone's cue head {}", file.display()))?;
            if config.cue_input_scale > 0.0 {
                let channels = CueHead::value_channels_in(&head).with_context(|| format!("cue head {}", file.display()))?;
                config.slots.input_dim = config.backbone.embed_dim + channels;
            }
            init.cue_head = Some(head);
        }
        init.backbone = Some(dict);
    } else if args.preset == "solv" {
        bail!("the solv preset trains on frozen DINOv2 features: pass --backbone-weights dinov2_vitb14_pretrain.pth");
    } else if args.preset == "sim-default" {
        bail!("the sim-default preset trains on the frozen features of a backbone pretrained by `asolv train-backbone`: pass --backbone-weights OUT/backbone.safetensors (see docs/training.md); --preset sim-scratch trains a backbone from scratch on pixel patches instead");
    }
    if let Some(path) = &args.init {
        init.slots = Some(StateDict::load(path)?);
    }
    // Rendered once the input size is known: a pretrained backbone's is its own.
    let source = videos(args, &config)?;
    let frames = source.total_frames();
    if args.preset == "solv" && args.steps_per_epoch.is_none() {
        config.steps_per_epoch = (frames / config.batch_size).max(1);
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    // OUT's backbone gets its cue head beside it, where there is one, so that the encoder
    // built from OUT (checkpoint scoring included) has the per-pixel cues a readout may need.
    match cue_head_file.as_ref().filter(|f| f.is_file()) {
        Some(file) => {
            let copy = args.out.join(CUE_HEAD_FILE);
            if *file != copy {
                std::fs::copy(file, &copy).with_context(|| format!("copying the cue head {} to {}", file.display(), copy.display()))?;
            }
        }
        None if config.slots.pixels == PixelReadout::MovingColour => bail!("--pixels moving_colour reads the backbone's cue head: pass --backbone-weights of an `asolv train-backbone` run (its cue_head.safetensors beside it, or --cue-head FILE)"),
        None => {}
    }
    tracing::info!(videos = source.videos(), frames, steps = config.steps(), "training the slot model");
    let mut selector = (args.select_frames > 0).then(|| Selector::open(&args.out, criterion, args.select_frames, args.select_first_seed, &args.expert.scene, args.resume, device)).transpose()?;
    let resumed_at = if args.resume { checkpointed_steps(&args.out)? } else { None };
    if let (Some(selector), Some(step)) = (&mut selector, resumed_at) {
        // A kill between a checkpoint and its score would otherwise leave it unscored.
        selector.score(step)?;
    }
    let bar = ProgressBar::new(config.steps() as u64)
        .with_style(ProgressStyle::with_template("train-slots [{bar:30}] {pos}/{len} steps, {msg}, {elapsed}, eta {eta}").expect("valid template"));
    // The callback cannot stop training: a failed score is kept and reported when it ends.
    let mut scoring: Result<()> = Ok(());
    let progress = train_slots(source.as_ref(), &config, &init, &args.out, args.resume, device, |s| {
        bar.set_position(s.step as u64);
        bar.set_message(format!("loss {:.4}, lr {:.1e}, {:.1} frames/s", s.loss, s.lr, s.frames_per_second));
        if let (Some(selector), true, true) = (&mut selector, s.checkpointed, scoring.is_ok()) {
            bar.set_message(format!("scoring step {} on {} validation frames", s.step, args.select_frames));
            scoring = selector.score(s.step);
        }
    })?;
    bar.finish_and_clear();
    scoring?;
    let selection = selector.map(|s| s.finish(progress.steps_done)).transpose()?;

    let curve: Vec<f64> = smoothed(&progress.losses, config.steps_per_epoch.clamp(1, 50));
    line_plot("Slot model training loss", &curve, "steps").save(args.out.join("loss.png")).context("writing loss.png and loss.svg")?;
    let report = serde_json::json!({
        "out": args.out,
        "backbone": args.out.join("backbone.safetensors"),
        "slots": args.out.join("slots.safetensors"),
        "steps": progress.steps_done,
        "videos": source.videos(),
        "frames": frames,
        // The first frame's [height, width] as the videos hold it (simulator videos are
        // rendered at the input size, so each step only normalises them).
        "frame_size": first_frame_size(source.as_ref())?,
        "data": progress.data,
        "first_loss": progress.losses.first(),
        "final_loss": progress.losses.last(),
        "train_seconds": progress.seconds,
        "wall_seconds": started.elapsed().as_secs_f64(),
        // The checkpoint slots.safetensors holds, where it is not the last (--select-frames).
        "checkpoint_selection": selection,
        "config": config,
    });
    let summary = format!(
        "trained {} steps on {frames} frames of {} videos in {:.0} s: loss {:.4} -> {:.4}; weights in {}",
        progress.steps_done,
        source.videos(),
        progress.seconds,
        progress.losses.first().copied().unwrap_or(f32::NAN),
        progress.losses.last().copied().unwrap_or(f32::NAN),
        args.out.display()
    );
    let summary = match &selection {
        Some(s) => format!("{summary}; kept {}", s.summary()),
        None => summary,
    };
    write_report(&args.out, &report, args.json, &summary)?;
    Ok(())
}

/// The sim-default preset on an asolv-pretrained backbone (`asolv train-backbone`): its size,
/// input and what supervised it from the file's metadata, the slot grid its token grid, and
/// (unless a target was given) SOLV's target, its frozen features.
fn use_pretrained_backbone(config: &mut TrainConfig, dict: &StateDict, default_target: bool) -> Result<()> {
    let supervision = Supervision::of(dict).map_err(anyhow::Error::msg)?.context("has no `supervision` metadata (what it was trained on): asolv's sim-default slot model trains on backbones made by `asolv train-backbone`, which records it")?;
    config.backbone = DinoV2Config::of(dict).map_err(anyhow::Error::msg)?;
    let (h, w): (usize, usize) = dict.info.get("input").and_then(|v| serde_json::from_value(v.clone()).ok()).context("has no `input` metadata (its training size)")?;
    let p = config.backbone.patch_size;
    config.slots.grid = (h / p, w / p);
    config.slots.input_dim = config.backbone.embed_dim;
    if default_target {
        config.target = Target::BackboneFeatures;
    }
    config.slots.target_dim = config.target.dim(p, config.backbone.embed_dim);
    // Frozen, the backbone is used as it was trained, position embedding included.
    config.backbone_positions = true;
    config.backbone_supervision = Some(supervision);
    Ok(())
}

fn first_frame_size(source: &dyn VideoSource) -> Result<Option<[u32; 2]>> {
    if source.videos() == 0 || source.frames(0) == 0 {
        return Ok(None);
    }
    let frame = source.frame(0, 0)?;
    Ok(Some([frame.height(), frame.width()]))
}

/// Writes a training run's report as `OUT/train.json` and prints it (`--json`) or `summary`.
pub(crate) fn write_report(out: &Path, report: &serde_json::Value, json: bool, summary: &str) -> Result<()> {
    let text = serde_json::to_string_pretty(report)?;
    asolv_formats::write_atomic(&out.join("train.json"), text.as_bytes())?;
    if json {
        outln!("{text}")?;
    } else {
        outln!("{summary}")?;
    }
    Ok(())
}

/// Running mean over `window` steps (the per-step loss is noisy).
pub(crate) fn smoothed(values: &[f32], window: usize) -> Vec<f64> {
    values.chunks(window).map(|c| c.iter().map(|&v| v as f64).sum::<f64>() / c.len() as f64).collect()
}

fn videos(args: &TrainSlotsArgs, config: &TrainConfig) -> Result<Box<dyn VideoSource>> {
    if args.expert.frame_step == 0 {
        bail!("--frame-step must be at least 1");
    }
    match (&args.videos, &args.dataset, args.sim_episodes) {
        (Some(dir), None, None) => Ok(Box::new(FrameFolders::open(dir)?)),
        (None, Some(dir), None) => dataset_videos(dir, args.expert.frame_step, config).map(|v| Box::new(v) as Box<dyn VideoSource>),
        (None, None, Some(n)) => expert_videos(args, n, config).map(|v| Box::new(v) as Box<dyn VideoSource>),
        _ => bail!("say what to train on: --videos DIR, --dataset DIR or --sim-episodes N"),
    }
}

/// Rendered videos, each frame resized once to the training size (so each step only
/// normalises it), with its depth map or the videos' background where training needs them.
struct Recorder {
    renderer: Renderer,
    size: (usize, usize),
    needs_depth: bool,
    needs_background: bool,
    videos: Vec<Vec<RgbImage>>,
    depths: Vec<Vec<Vec<f32>>>,
}

impl Recorder {
    fn new(env: &PourEnv, config: &TrainConfig) -> Result<Self> {
        let (size, needs_depth, needs_background) = (config.input_size(), config.target.needs_depth(), config.needs_background());
        Ok(Recorder { renderer: Renderer::task_camera(env)?, size, needs_depth, needs_background, videos: vec![], depths: vec![] })
    }

    fn start_video(&mut self) {
        self.videos.push(vec![]);
        if self.needs_depth {
            self.depths.push(vec![]);
        }
    }

    fn record(&mut self, env: &PourEnv) -> Result<()> {
        let (h, w) = self.size;
        let (frame, depth) = if self.needs_depth {
            let (f, d) = self.renderer.render_with_depth(env)?;
            (f, Some(d))
        } else {
            (self.renderer.render(env)?, None)
        };
        let (fw, fh) = (frame.width, frame.height);
        let image = RgbImage::from_raw(fw as u32, fh as u32, frame.rgb).context("a rendered frame has the wrong size")?;
        self.videos.last_mut().context("no video started")?.push(image::imageops::resize(&image, w as u32, h as u32, FilterType::Triangle));
        if let (Some(d), Some(video)) = (depth, self.depths.last_mut()) {
            video.push(resize_plane(&d, (fh, fw), self.size));
        }
        Ok(())
    }

    fn finish(self, label: String) -> InMemoryVideos {
        // The camera is fixed: the median of 500 frames is the empty scene.
        let background = if self.needs_background { median_frame(&self.videos, 500) } else { None };
        InMemoryVideos { videos: self.videos, depths: self.depths, background, label }
    }
}

fn dataset_videos(dir: &Path, frame_step: usize, config: &TrainConfig) -> Result<InMemoryVideos> {
    let index = DatasetIndex::load(dir)?;
    let mut env = PourEnv::new(&Scene::parse(&index.config.scene)?)?;
    let mut recorder = Recorder::new(&env, config)?;
    let bar = ProgressBar::new(index.episodes.len() as u64).with_style(ProgressStyle::with_template("render [{bar:30}] {pos}/{len} episodes, eta {eta}").expect("valid template"));
    for record in &index.episodes {
        let episode = Episode::load(dir, record)?;
        recorder.start_video();
        for t in (0..=episode.len()).step_by(frame_step) {
            env.set_state(&episode.sim_state(t))?;
            recorder.record(&env)?;
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(recorder.finish(format!("dataset {} every {frame_step} steps", dir.display())))
}

fn expert_videos(args: &TrainSlotsArgs, n: usize, config: &TrainConfig) -> Result<InMemoryVideos> {
    let mut env = args.expert.env()?;
    let mut recorder = Recorder::new(&env, config)?;
    args.expert.rollouts(&mut env, n, |env, first| {
        if first {
            recorder.start_video();
        }
        recorder.record(env)
    })?;
    Ok(recorder.finish(args.expert.describe(n)))
}

/// Which scripted-expert rollouts a trainer renders, and how: `train-slots` and
/// `train-baseline` (the embedded default's slot model and the baselines learn from the same
/// videos by default).
#[derive(Args, Debug, Clone)]
pub struct ExpertVideoArgs {
    #[arg(long, default_value_t = 2_000_000)]
    pub first_seed: u64,
    #[arg(long, default_value_t = 3.0)]
    pub max_noise: f64,
    /// Simulator steps (10 ms) between consecutive video frames.
    #[arg(long, default_value_t = 10)]
    pub frame_step: usize,
    #[arg(long, default_value = "asolv")]
    pub scene: String,
}

impl ExpertVideoArgs {
    /// An environment of the scene.
    pub(crate) fn env(&self) -> Result<PourEnv> {
        Ok(PourEnv::new(&Scene::parse(&self.scene)?)?)
    }

    /// [`expert_rollouts`] of `n` rollouts as these arguments say.
    pub(crate) fn rollouts(&self, env: &mut PourEnv, n: usize, record: impl FnMut(&PourEnv, bool) -> Result<()>) -> Result<()> {
        expert_rollouts(env, self.first_seed, n, self.max_noise, self.frame_step, record)
    }

    /// How the videos were made, for records and fingerprints.
    pub(crate) fn describe(&self, n: usize) -> String {
        format!("{n} expert rollouts of scene {} from seed {}, noise <= {}, every {} steps", self.scene, self.first_seed, self.max_noise, self.frame_step)
    }
}

/// `n` scripted-expert rollouts from seeds `first_seed`.., each with noise drawn from
/// [0, max_noise] by its seed, `record(env, first)` called every `frame_step` steps (`first`
/// at a rollout's first frame), with a progress bar. A rollout whose noisy targets are out of
/// reach is skipped, as `collect` does; each runs the plan's steps (after them the arm only
/// holds still) or until the episode ends.
fn expert_rollouts(env: &mut PourEnv, first_seed: u64, n: usize, max_noise: f64, frame_step: usize, mut record: impl FnMut(&PourEnv, bool) -> Result<()>) -> Result<()> {
    let bar = ProgressBar::new(n as u64).with_style(ProgressStyle::with_template("render [{bar:30}] {pos}/{len} expert rollouts, eta {eta}").expect("valid template"));
    for i in 0..n as u64 {
        let seed = first_seed + i;
        let noise = max_noise * rand_chacha::ChaCha8Rng::seed_from_u64(seed).random::<f64>();
        env.reset(seed)?;
        let Ok(mut expert) = Expert::plan(env, &ExpertConfig { noise, ..Default::default() }, seed) else { continue };
        for t in 0..expert.len() {
            if t % frame_step == 0 {
                record(env, t == 0)?;
            }
            if env.step(&expert.act())?.done {
                break;
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(())
}
