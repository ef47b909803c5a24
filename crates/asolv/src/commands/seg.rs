//! `asolv eval-seg`: how well the merged slot masks segment held-out simulator frames into the
//! scene's objects (robot, cup, container, spheres; table and floor are background), by FG-ARI
//! and Hungarian-matched mIoU against the ray-cast ground truth, each object's IoU with the slot
//! the matching gives it, and mask-overlay PNGs.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use asolv_encoders::burn::tensor::Device;
use asolv_encoders::masks::{block_labels_per_pixel, kmeans, kmeans_labels, overlay};
use asolv_encoders::training::backbone::{CUE_HEAD_FILE, CueHead};
use asolv_encoders::encoder::AsolvConfig;
use asolv_encoders::head::HeadConfig;
use asolv_encoders::{AsolvEncoder, Encoder};
use asolv_formats::StateDict;
use asolv_encoders::slots::{PixelReadout, Segmentation};
use asolv_eval::repr::render;
use asolv_eval::seg::{adjusted_rand_index, fg_ari, matched_segments, mean_iou};
use asolv_sim::expert::Expert;
use asolv_sim::{PourEnv, Renderer, Scene, SceneObject};
use clap::Args;
use image::RgbImage;
use serde::Serialize;

use super::encoder_args::{EncoderArgs, parse_size};

#[derive(Args, Debug)]
pub struct EvalSegArgs {
    #[command(flatten)]
    pub encoder: EncoderArgs,
    #[arg(long, default_value = "asolv")]
    pub scene: String,
    /// Held-out frames: frame i is step (i * 97) mod 1400 of the clean expert's episode from seed
    /// first-seed + i (seeds far from the collection's and the evaluation's).
    #[arg(long, default_value_t = 20)]
    pub frames: usize,
    #[arg(long, default_value_t = 3_000_000)]
    pub first_seed: u64,
    /// Mask overlays are written here.
    #[arg(long, default_value = "out/eval-seg")]
    pub out: PathBuf,
    /// Segment by these masks instead of the model's own (decoder or binder).
    #[arg(long)]
    pub segmentation: Option<Segmentation>,
    /// Read each pixel's slot this way instead of the model's own (upsampled, chromaticity, or
    /// moving_colour, which needs the backbone's cue head).
    #[arg(long)]
    pub pixels: Option<PixelReadout>,
    /// Score a non-learned reference instead of the encoder: k-means of pixel chromaticity
    /// with this many clusters (what colour alone separates).
    #[arg(long, value_name = "K")]
    pub kmeans: Option<usize>,
    /// The k-means reference clusters the mean colours of this grid's blocks (HxW), each pixel
    /// taking its block's cluster; the default is the frame's own pixels.
    #[arg(long, default_value = "240x320", value_name = "HxW")]
    pub kmeans_grid: String,
    /// With --kmeans, cluster the encoder's backbone features token by token instead of
    /// colours (what the backbone's features separate, before any slot model).
    #[arg(long, requires = "kmeans")]
    pub kmeans_features: bool,
    /// With --kmeans-features, cluster the cues that an `asolv train-backbone` backbone
    /// predicts for each token (its cue_head.safetensors, beside --backbone-weights) instead of
    /// its raw features.
    #[arg(long, requires = "kmeans_features")]
    pub kmeans_cues: bool,
    /// The objects scored, comma-separated (robot, cup, container, spheres); the others count
    /// as background (e.g. leave out the spheres, a few pixels inside the cup).
    #[arg(long, value_delimiter = ',', default_value = "robot,cup,container,spheres")]
    pub objects: Vec<String>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct FrameScore {
    seed: u64,
    step: usize,
    fg_ari: Option<f64>,
    miou: Option<f64>,
    /// The objects in view, each with its matched slot's IoU.
    per_object: BTreeMap<&'static str, f64>,
    /// The objects matched to a slot, each with how far (in cells of the 10x10 grid) the
    /// centroid of that slot's "where" vector is from the centroid of the object's pixels
    /// (empty for the k-means references, which have no "where").
    where_error: BTreeMap<&'static str, f64>,
}

/// An object's IoU with its matched slot, averaged over the frames it is in view in.
#[derive(Serialize)]
struct ObjectScore {
    iou: Option<f64>,
    frames: usize,
    /// Mean over the frames it is matched in of its slot's "where" error, in grid cells.
    where_error: Option<f64>,
}

#[derive(Serialize)]
struct SegReport {
    fg_ari: f64,
    miou: f64,
    frames: usize,
    encoder: String,
    weights: serde_json::Value,
    /// Which masks segmented the frames and how pixels were read from them (null for the
    /// k-means reference, which has no masks).
    segmentation: Option<Segmentation>,
    pixels: Option<PixelReadout>,
    /// The objects scored (robot, cup, container and spheres unless --objects says otherwise).
    per_object: BTreeMap<&'static str, ObjectScore>,
    per_frame: Vec<FrameScore>,
}

fn mean(xs: impl Iterator<Item = Option<f64>>) -> f64 {
    let v: Vec<f64> = xs.flatten().collect();
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// What segments the frames: the encoder's merged slots, or a non-learned k-means reference of
/// the pixels' chromaticity (which needs no encoder) or of the encoder's backbone features.
enum Segmenter {
    Slots(Box<AsolvEncoder>),
    KMeans { k: usize, grid: (usize, usize) },
    FeatureKMeans { k: usize, encoder: Box<AsolvEncoder>, cue_head: Option<Box<CueHead>> },
}

impl Segmenter {
    fn of(args: &EvalSegArgs, device: &Device) -> Result<Self> {
        Ok(match args.kmeans {
            Some(k) if !(1..=255).contains(&k) => anyhow::bail!("--kmeans {k}: 1 to 255 clusters"),
            Some(k) if args.kmeans_features => {
                let encoder = Box::new(args.encoder.build(device)?);
                let cue_head = args.kmeans_cues.then(|| cue_head_of(args, &encoder, device).map(Box::new)).transpose()?;
                Segmenter::FeatureKMeans { k, encoder, cue_head }
            }
            Some(k) => Segmenter::KMeans { k, grid: parse_size("--kmeans-grid", &args.kmeans_grid, 1)? },
            None => Segmenter::Slots(Box::new(args.encoder.build(device)?.with_readout(args.segmentation, args.pixels)?)),
        })
    }

    /// Each pixel's segment, the number of segments and, for the encoder, its "where" grid's
    /// side with each slot's centroid on it ([`where_centroids`]).
    fn labels(&self, frame: &RgbImage, seed: u64) -> Result<(Vec<u8>, usize, Option<WhereCentroids>)> {
        match self {
            Segmenter::KMeans { k, grid } => Ok((kmeans_labels(frame, *k, *grid, seed), *k, None)),
            Segmenter::FeatureKMeans { k, encoder, cue_head } => Ok((feature_kmeans_labels(encoder, cue_head.as_deref(), *k, frame, seed)?, *k, None)),
            Segmenter::Slots(encoder) => slot_labels(encoder, frame),
        }
    }
}

/// The encoder's segmentation of `frame` into its K merged slots, with its "where" centroids.
fn slot_labels(encoder: &AsolvEncoder, frame: &RgbImage) -> Result<(Vec<u8>, usize, Option<WhereCentroids>)> {
    let config = encoder.config();
    let mut segmented = encoder.segment(std::slice::from_ref(frame))?;
    let representation: Vec<f32> = segmented.output.representation.try_into_vec_as::<f32>().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    Ok((segmented.labels.swap_remove(0), config.head.k, where_centroids(&representation, config)))
}

/// k-means (K = `k`) of the encoder's backbone features of `frame` token by token, or of the
/// values its cue head gives them ([`CueHead::clustering_values`]), each pixel labelled by its
/// token's cluster.
fn feature_kmeans_labels(encoder: &AsolvEncoder, cue_head: Option<&CueHead>, k: usize, frame: &RgbImage, seed: u64) -> Result<Vec<u8>> {
    let features = encoder.backbone_features(std::slice::from_ref(frame))?;
    let features = match cue_head {
        Some(head) => head.clustering_values(features),
        None => features,
    };
    let d = features.dims()[2];
    let values: Vec<f32> = features.try_into_vec_as::<f32>().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let tokens: Vec<Vec<f32>> = values.chunks(d).map(<[f32]>::to_vec).collect();
    let size = (frame.height() as usize, frame.width() as usize);
    Ok(block_labels_per_pixel(&kmeans(&tokens, k, seed), encoder.config().slots.grid, size))
}

/// A "where" grid's side and each merged slot's centroid (row, column) on it, in cells.
type WhereCentroids = (usize, Vec<[f64; 2]>);

/// [`WhereCentroids`] from one frame's representation; None for a what-only head.
fn where_centroids(representation: &[f32], config: &AsolvConfig) -> Option<WhereCentroids> {
    let head = &config.head;
    let (d, g) = (config.slots.slot_dim, head.where_grid);
    let centroids = (!head.what_only).then(|| {
        representation
            .chunks(d + g * g)
            .map(|slot| {
                let weights = &slot[d..];
                let at = |axis: fn(usize, usize) -> usize| weights.iter().enumerate().map(|(i, &w)| w as f64 * (axis(i, g) as f64 + 0.5)).sum::<f64>();
                [at(|i, g| i / g), at(|i, g| i % g)]
            })
            .collect()
    });
    centroids.map(|c| (g, c))
}

/// The centroid (row, column) of `object`'s pixels in a `size` frame, in cells of a g x g grid.
fn object_centroid(truth: &[u32], object: u32, (h, w): (usize, usize), g: usize) -> Option<[f64; 2]> {
    let (mut sum, mut n) = ([0.0f64; 2], 0usize);
    for (i, _) in truth.iter().enumerate().filter(|&(_, &t)| t == object) {
        sum[0] += ((i / w) as f64 + 0.5) * g as f64 / h as f64;
        sum[1] += ((i % w) as f64 + 0.5) * g as f64 / w as f64;
        n += 1;
    }
    (n > 0).then(|| sum.map(|s| s / n as f64))
}

/// The cue head beside --backbone-weights, checked against that backbone.
fn cue_head_of(args: &EvalSegArgs, encoder: &AsolvEncoder, device: &Device) -> Result<CueHead> {
    let backbone = args.encoder.backbone_weights.as_ref().context("--kmeans-cues reads the cue head of a backbone from `asolv train-backbone`: pass --backbone-weights")?;
    let path = backbone.with_file_name(CUE_HEAD_FILE);
    let head = StateDict::load(&path).with_context(|| format!("--kmeans-cues reads the backbone's cue head {}", path.display()))?;
    let config = &encoder.config().backbone;
    Ok(CueHead::from_dict(&head, &StateDict::load(backbone)?, config.embed_dim, config.patch_size, device)?)
}

/// The objects named, in [`SceneObject::ALL`]'s order; an unknown name is an error that lists
/// the known ones.
fn scored_objects(names: &[String]) -> Result<Vec<SceneObject>> {
    let known = &SceneObject::ALL[1..];
    let mut chosen = Vec::new();
    for name in names {
        let name = name.trim();
        let object = known.iter().find(|o| o.name() == name).copied();
        let list = known.iter().map(|o| o.name()).collect::<Vec<_>>().join(", ");
        chosen.push(object.with_context(|| format!("--objects: no object {name:?} in the scene; its objects are {list}"))?);
    }
    Ok(known.iter().copied().filter(|o| chosen.contains(o)).collect())
}

/// Scores `segmenter` on `frames` held-out frames of `scene` from `first_seed` (frame i: step
/// (i * 97) mod 1400 of the clean expert's episode from seed first-seed + i), the objects not
/// `scored` counting as background; each frame's overlay goes to `overlays` when given.
fn score_frames(segmenter: &Segmenter, held_out: &[HeldOut], scored: &[SceneObject], overlays: Option<&Path>) -> Result<Vec<FrameScore>> {
    if let Some(dir) = overlays {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let background = |t: u32| t == 0;
    let mut scores = Vec::with_capacity(held_out.len());
    for (i, HeldOut { seed, step, frame, objects }) in held_out.iter().enumerate() {
        let (seed, frame) = (*seed, frame);
        let truth = truth_ids(objects, scored);
        let (labels, k, wheres) = segmenter.labels(frame, seed)?;
        if let Some(dir) = overlays {
            overlay(&frame, &labels, k).save(dir.join(format!("frame_{i:03}.png"))).context("writing an overlay")?;
        }
        let pred: Vec<u32> = labels.into_iter().map(u32::from).collect();
        let matched = matched_segments(&truth, &pred, background);
        let ious: Vec<(u32, f64)> = matched.iter().map(|&(id, _, iou)| (id, iou)).collect();
        let miou = mean_iou(&ious);
        let per_object = ious.iter().map(|&(id, iou)| (SceneObject::ALL[id as usize].name(), iou)).collect();
        let size = (frame.height() as usize, frame.width() as usize);
        let where_error = matched
            .iter()
            .filter_map(|&(id, slot, _)| {
                let (grid, centroids) = wheres.as_ref()?;
                let centroid = centroids.get(slot? as usize)?;
                let truth_at = object_centroid(&truth, id, size, *grid)?;
                Some((SceneObject::ALL[id as usize].name(), (centroid[0] - truth_at[0]).hypot(centroid[1] - truth_at[1])))
            })
            .collect();
        scores.push(FrameScore { seed, step: *step, fg_ari: fg_ari(&truth, &pred, background), miou, per_object, where_error });
    }
    Ok(scores)
}

/// One held-out frame with its ground truth: each pixel's object, ray-cast.
pub(crate) struct HeldOut {
    seed: u64,
    /// The episode's step it shows.
    step: usize,
    frame: RgbImage,
    objects: Vec<SceneObject>,
}

/// `frames` held-out frames of `scene` from `first_seed`, as eval-seg scores them: frame i is
/// step (i * 97) mod 1400 of the clean expert's episode from seed first-seed + i, or its last
/// if the episode ends before.
pub(crate) fn held_out_frames(scene: &str, frames: usize, first_seed: u64) -> Result<Vec<HeldOut>> {
    let mut env = PourEnv::new(&Scene::parse(scene)?)?;
    let mut renderer = Renderer::task_camera(&env)?;
    (0..frames)
        .map(|i| -> Result<HeldOut> {
            let seed = first_seed + i as u64;
            env.reset(seed)?;
            let mut expert = Expert::plan(&env, &Default::default(), seed)?;
            for _ in 0..(i * 97) % 1400 {
                if env.step(&expert.act())?.done {
                    break;
                }
            }
            Ok(HeldOut { seed, step: env.steps(), frame: render(&mut renderer, &mut env)?, objects: renderer.object_map(&env)? })
        })
        .collect()
}

/// The validation scores of one checkpoint (the slot model in `slots` on `backbone`, K merged
/// slots), each frame segmented once.
pub(crate) struct ValidationScores {
    /// eval-seg's mIoU (all four objects, the model's own segmentation): what
    /// `train-slots --select-frames` keeps a checkpoint by.
    pub miou: f64,
    /// With a cue head, a label-free score: the adjusted Rand index, over every pixel, between
    /// the segmentation and the k-means (K) of the cue values that the backbone's cue head
    /// predicts for each token, the clustering that the slot model's loss pulls it towards. No
    /// object id is read.
    pub cue_agreement: Option<f64>,
}

/// [`ValidationScores`] on `held_out`, the agreement only with a `cue_head` file.
pub(crate) fn validation_scores(backbone: &Path, slots: &Path, cue_head: Option<&Path>, k: usize, held_out: &[HeldOut], device: &Device) -> Result<ValidationScores> {
    let encoder = AsolvEncoder::from_files(backbone, slots, HeadConfig { k, ..Default::default() }, device)?;
    let b = encoder.config().backbone;
    let cues = cue_head
        .map(|path| CueHead::from_dict(&StateDict::load(path)?, &StateDict::load(backbone)?, b.embed_dim, b.patch_size, device).with_context(|| format!("cue head {}", path.display())))
        .transpose()?;
    let (mut miou, mut agreement) = (Vec::with_capacity(held_out.len()), Vec::new());
    for HeldOut { seed, frame, objects, .. } in held_out {
        let ids = |labels: Vec<u8>| labels.into_iter().map(u32::from).collect::<Vec<_>>();
        let ours = ids(slot_labels(&encoder, frame)?.0);
        let ious: Vec<(u32, f64)> = matched_segments(&truth_ids(objects, &SceneObject::ALL[1..]), &ours, |t| t == 0).iter().map(|&(id, _, iou)| (id, iou)).collect();
        miou.push(mean_iou(&ious));
        if let Some(cues) = &cues {
            let theirs = ids(feature_kmeans_labels(&encoder, Some(cues), k, frame, *seed)?);
            agreement.push(Some(adjusted_rand_index(&theirs, &ours)));
        }
    }
    Ok(ValidationScores { miou: mean(miou.into_iter()), cue_agreement: cues.is_some().then(|| mean(agreement.into_iter())) })
}

/// Each pixel's object id, 0 (background) for the objects not `scored`.
fn truth_ids(objects: &[SceneObject], scored: &[SceneObject]) -> Vec<u32> {
    objects.iter().map(|&o| if scored.contains(&o) { o as u32 } else { 0 }).collect()
}

pub fn run(args: &EvalSegArgs, device: &Device) -> Result<()> {
    let scored = scored_objects(&args.objects)?;
    let segmenter = Segmenter::of(args, device)?;
    let scores = score_frames(&segmenter, &held_out_frames(&args.scene, args.frames, args.first_seed)?, &scored, Some(&args.out))?;
    let per_object = scored
        .iter()
        .map(|o| {
            let seen: Vec<f64> = scores.iter().filter_map(|s| s.per_object.get(o.name()).copied()).collect();
            let placed: Vec<f64> = scores.iter().filter_map(|s| s.where_error.get(o.name()).copied()).collect();
            let where_error = (!placed.is_empty()).then(|| placed.iter().sum::<f64>() / placed.len() as f64);
            (o.name(), ObjectScore { iou: (!seen.is_empty()).then(|| seen.iter().sum::<f64>() / seen.len() as f64), frames: seen.len(), where_error })
        })
        .collect();
    let (encoder, weights, segmentation, pixels) = match &segmenter {
        Segmenter::KMeans { k, grid: (rows, cols) } => {
            (format!("kmeans-chromaticity (K = {k}, {rows}x{cols} blocks, not learned)"), serde_json::Value::Null, None, None)
        }
        Segmenter::FeatureKMeans { k, encoder, cue_head } => {
            let (rows, cols) = encoder.config().slots.grid;
            let what = if cue_head.is_some() { "cues" } else { "features" };
            (format!("kmeans-backbone-{what} (K = {k}, {rows}x{cols} tokens, not learned)"), encoder.identity()["weights"].clone(), None, None)
        }
        Segmenter::Slots(e) => (e.name(), e.identity()["weights"].clone(), Some(e.config().slots.segmentation), Some(e.config().slots.pixels)),
    };
    let report = SegReport {
        fg_ari: mean(scores.iter().map(|s| s.fg_ari)),
        miou: mean(scores.iter().map(|s| s.miou)),
        frames: scores.len(),
        encoder,
        weights,
        segmentation,
        pixels,
        per_object,
        per_frame: scores,
    };
    let text = serde_json::to_string_pretty(&report)?;
    asolv_formats::write_atomic(&args.out.join("eval-seg.json"), text.as_bytes())?;
    if args.json {
        outln!("{text}")?;
    } else {
        let objects: Vec<String> = report
            .per_object
            .iter()
            .map(|(name, s)| {
                let placed = s.where_error.map_or(String::new(), |e| format!(", \"where\" {e:.2} cells off"));
                format!("{name} {} ({} frames{placed})", s.iou.map_or("-".to_string(), |iou| format!("{iou:.3}")), s.frames)
            })
            .collect();
        outln!(
            "{} (weights {}): FG-ARI {:.3}, mIoU {:.3} over {} held-out frames; IoU {}; overlays in {}",
            report.encoder,
            report.weights,
            report.fg_ari,
            report.miou,
            report.frames,
            objects.join(", "),
            args.out.display()
        )?;
    }
    Ok(())
}
