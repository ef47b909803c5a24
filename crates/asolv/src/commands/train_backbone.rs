//! `asolv train-backbone`: pretrains the stand-in for DINOv2 on scripted-expert rollouts, to
//! predict each pixel's chromaticity, optical flow, travel and depth from one frame (see
//! `asolv_encoders::training::backbone`). `asolv train-slots --backbone-weights` then trains
//! SOLV's slot model on its frozen features.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use asolv_encoders::burn::tensor::Device;
use asolv_encoders::preprocess::resize_plane;
use asolv_encoders::dinov2::DinoV2Config;
use asolv_encoders::training::backbone::{BackboneStep, BackboneTrainConfig, CUE_HEAD_FILE, Cue, CueFrames, train_backbone, train_cue_head};
use asolv_formats::StateDict;
use asolv_encoders::training::standardised;
use asolv_encoders::training::videos::median_frame;
use asolv_eval::plot::line_plot;
use super::train_slots::{smoothed, write_report};
use asolv_sim::expert::{Expert, ExpertConfig};
use asolv_sim::motion::{BodyPoses, Surface, moving_bodies};
use asolv_sim::{PourEnv, Renderer, Scene, SceneObject};
use clap::Args;
use image::RgbImage;
use image::imageops::FilterType;
use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};

#[derive(Args, Debug)]
pub struct TrainBackboneArgs {
    /// Scripted-expert rollouts (noise drawn from [0, --max-noise]) rendered every --frame-step
    /// steps, from seeds --first-seed.. (far from the collection's, evaluation's, eval-seg's and
    /// train-slots' default seeds).
    #[arg(long, default_value_t = 40)]
    pub sim_episodes: usize,
    #[arg(long, default_value_t = 4_000_000)]
    pub first_seed: u64,
    #[arg(long, default_value_t = 3.0)]
    pub max_noise: f64,
    /// Simulator steps (10 ms) between consecutive video frames.
    #[arg(long, default_value_t = 10)]
    pub frame_step: usize,
    /// Frames ahead that the optical flow looks.
    #[arg(long, default_value_t = 5)]
    pub flow_frames: usize,
    /// Frames ahead over which a point's travel is measured.
    #[arg(long, default_value_t = 20)]
    pub travel_frames: usize,
    #[arg(long, default_value = "asolv")]
    pub scene: String,
    /// The cues to predict, comma-separated: chromaticity, flow, travel, depth, foreground,
    /// foreground_chromaticity, moving, moving_chromaticity, raised, raised_chromaticity (what
    /// stands above the table top, from the surface points' heights, and its colour), and
    /// objects (the ray-cast object ids, one-hot: labels, recorded so in the weights'
    /// supervision; the feature affinity then follows them).
    #[arg(long, value_delimiter = ',', default_value = "raised,raised_chromaticity")]
    pub cues: Vec<String>,
    /// Transformer blocks (default 2).
    #[arg(long)]
    pub depth: Option<usize>,
    /// Leave the position embedding out (zero and untrained).
    #[arg(long)]
    pub no_positions: bool,
    #[arg(long)]
    pub steps: Option<usize>,
    #[arg(long)]
    pub batch_size: Option<usize>,
    #[arg(long)]
    pub lr: Option<f64>,
    /// Weight of the feature-affinity loss (needs the cues moving and moving_chromaticity,
    /// raised and raised_chromaticity, or objects): tokens' features correlate as the colour
    /// of what moves (or stands above the table) in them agrees, or with objects as their
    /// objects do (0: none; the default is 1, and 0 with --frozen-backbone).
    #[arg(long)]
    pub affinity_weight: Option<f64>,
    /// Train only a cue head on this frozen backbone (an `asolv train-backbone` file, e.g. the
    /// embedded default's): OUT gets a copy of it and `cue_head.safetensors` beside it, its
    /// per-pixel cues for `--pixels moving_colour`. The backbone's weights, and the slot models
    /// trained on them, stay as they are.
    #[arg(long, value_name = "FILE")]
    pub frozen_backbone: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long)]
    pub checkpoint_every: Option<usize>,
    /// Continue the run already in --out from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
    #[arg(long, default_value = "out/train-backbone")]
    pub out: PathBuf,
    #[arg(long)]
    pub json: bool,
}

/// Cue maps are computed at half the input size (a ray per pixel) and resized up.
const CUE_DOWNSCALE: usize = 2;

/// Travel is given as ln(1 + d / 1 cm): static points 0, a point that moves 1 m about 4.6.
const TRAVEL_SCALE_M: f32 = 0.01;

/// A body moves when its position changes by more than 1 mm (or a rotation entry by 1e-3)
/// somewhere in the videos: above contact jitter, below any motion of the task.
const MOVING_TOLERANCE: f64 = 1e-3;

/// Where a frame's moving mask goes once every video has been seen: the frame's body map at
/// the cue size (`u16::MAX` for the sky) and the offsets in its maps waiting for the mask.
struct PendingMask {
    frame: usize,
    bodies: Vec<u16>,
    offsets: Vec<usize>,
}

pub fn run(args: &TrainBackboneArgs, device: &Device) -> Result<()> {
    let started = Instant::now();
    let mut config = BackboneTrainConfig::sim_default();
    config.cues = args
        .cues
        .iter()
        .map(|c| serde_json::from_value(serde_json::json!(c.trim())).map_err(|_| anyhow::anyhow!("unknown cue {c:?}: chromaticity, flow, travel, depth, foreground, foreground_chromaticity, moving, moving_chromaticity, raised, raised_chromaticity or objects")))
        .collect::<Result<_>>()?;
    config.backbone.depth = args.depth.unwrap_or(config.backbone.depth);
    config.positions = !args.no_positions;
    config.steps = args.steps.unwrap_or(config.steps);
    config.batch_size = args.batch_size.unwrap_or(config.batch_size);
    config.lr = args.lr.unwrap_or(config.lr);
    config.affinity_weight = args.affinity_weight.unwrap_or(if args.frozen_backbone.is_some() { 0.0 } else { 1.0 });
    let frozen = args.frozen_backbone.as_ref().map(|path| frozen_backbone(path, &mut config)).transpose()?;
    config.seed = args.seed;
    config.checkpoint_every = args.checkpoint_every.unwrap_or(config.checkpoint_every);
    if args.frame_step == 0 || args.flow_frames == 0 || args.travel_frames == 0 {
        bail!("--frame-step, --flow-frames and --travel-frames must be at least 1");
    }
    let frames = render(args, &config)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let bar = ProgressBar::new(config.steps as u64)
        .with_style(ProgressStyle::with_template("train-backbone [{bar:30}] {pos}/{len} steps, {msg}, {elapsed}, eta {eta}").expect("valid template"));
    let on_step = |s: &BackboneStep| {
        bar.set_position(s.step as u64);
        bar.set_message(format!("loss {:.4}, lr {:.1e}", s.loss, s.lr));
    };
    let progress = match (&frozen, &args.frozen_backbone) {
        (Some(dict), Some(path)) => {
            let progress = train_cue_head(&frames, &config, dict, &args.out, args.resume, device, on_step)?;
            let copy = args.out.join("backbone.safetensors");
            std::fs::copy(path, &copy).with_context(|| format!("copying {} to {}", path.display(), copy.display()))?;
            progress
        }
        _ => train_backbone(&frames, &config, &args.out, args.resume, device, on_step)?,
    };
    bar.finish_and_clear();
    let curve = smoothed(&progress.losses, 25);
    line_plot("Backbone pretraining loss (cue MSE, standardised)", &curve, "x25 steps").save(args.out.join("loss.png")).context("writing loss.png and loss.svg")?;
    let report = serde_json::json!({
        "out": args.out,
        "backbone": args.out.join("backbone.safetensors"),
        "cue_head": args.out.join(CUE_HEAD_FILE),
        "frozen_backbone": args.frozen_backbone,
        "steps": progress.steps_done,
        "frames": frames.images.len(),
        "data": progress.data,
        "first_loss": progress.losses.first(),
        "final_loss": progress.losses.last(),
        "train_seconds": progress.seconds,
        "wall_seconds": started.elapsed().as_secs_f64(),
        "config": progress.config,
    });
    let summary = format!(
        "pretrained the {} {} steps on {} frames in {:.0} s: loss {:.4} -> {:.4}; weights in {}",
        if frozen.is_some() { "cue head on the frozen backbone" } else { "backbone" },
        progress.steps_done,
        frames.images.len(),
        progress.seconds,
        progress.losses.first().copied().unwrap_or(f32::NAN),
        progress.losses.last().copied().unwrap_or(f32::NAN),
        args.out.join("backbone.safetensors").display()
    );
    write_report(&args.out, &report, args.json, &summary)?;
    Ok(())
}

/// The frozen backbone's weights, with its configuration, input size and position embedding
/// (from the metadata `asolv train-backbone` writes) set in `config`.
fn frozen_backbone(path: &std::path::Path, config: &mut BackboneTrainConfig) -> Result<StateDict> {
    let dict = StateDict::load(path).with_context(|| format!("--frozen-backbone {}", path.display()))?;
    let not_ours = |what: &str| format!("--frozen-backbone {}: no {what} metadata; a cue head trains on a backbone from `asolv train-backbone`", path.display());
    config.backbone = DinoV2Config::of(&dict).map_err(anyhow::Error::msg).with_context(|| not_ours("backbone_config"))?;
    config.input = dict.info.get("input").and_then(|v| serde_json::from_value(v.clone()).ok()).with_context(|| not_ours("input"))?;
    config.positions = dict.info.get("positions").and_then(serde_json::Value::as_bool).unwrap_or(true);
    if !dict.info.contains_key("backbone_config") {
        bail!(not_ours("backbone_config"));
    }
    Ok(dict)
}

/// [`Cue::Objects`]'s planes from a ray-cast surface at `from` (row-major), its bodies grouped
/// into objects as eval-seg's ground truth is ([`PourEnv::object_of_body`]; the sky is
/// background): one plane per object but the stage, 1 where the pixel shows it, resized to `to`.
fn object_planes(env: &PourEnv, surface: &Surface, from: (usize, usize), to: (usize, usize)) -> Vec<f32> {
    let map: Vec<SceneObject> = surface.points.iter().map(|p| p.as_ref().map_or(SceneObject::Background, |p| env.object_of_body(p.body))).collect();
    [SceneObject::Robot, SceneObject::Cup, SceneObject::Container, SceneObject::Spheres]
        .into_iter()
        .flat_map(|object| resize_plane(&map.iter().map(|&o| f32::from(u8::from(o == object))).collect::<Vec<_>>(), from, to))
        .collect()
}

/// Renders the rollouts with the cues the configuration asks for.
fn render(args: &TrainBackboneArgs, config: &BackboneTrainConfig) -> Result<CueFrames> {
    let (h, w) = config.input;
    let cue_size = (h / CUE_DOWNSCALE, w / CUE_DOWNSCALE);
    let mut env = PourEnv::new(&Scene::parse(&args.scene)?)?;
    let mut camera = Renderer::task_camera(&env)?;
    let mut rays = Renderer::new(&env, asolv_sim::render::CAMERA, cue_size.1, cue_size.0)?;
    let needs_moving = config.cues.iter().any(|c| matches!(c, Cue::Moving | Cue::MovingChromaticity));
    let needs_objects = config.cues.contains(&Cue::Objects);
    // One ray cast per frame gives both the motion cues' surface points and the objects they lie on.
    let needs_surface = needs_moving || needs_objects || config.cues.iter().any(|c| matches!(c, Cue::Flow | Cue::Travel | Cue::Raised | Cue::RaisedChromaticity));
    let (mut tracks, mut pending) = (Vec::<BodyPoses>::new(), Vec::<PendingMask>::new());
    let needs_depth = config.cues.contains(&Cue::Depth);
    let mut out = CueFrames { images: vec![], maps: vec![], background: None, label: String::new() };
    let bar = ProgressBar::new(args.sim_episodes as u64).with_style(ProgressStyle::with_template("render [{bar:30}] {pos}/{len} expert rollouts, eta {eta}").expect("valid template"));
    for i in 0..args.sim_episodes as u64 {
        let seed = args.first_seed + i;
        let noise = args.max_noise * rand_chacha::ChaCha8Rng::seed_from_u64(seed).random::<f64>();
        env.reset(seed)?;
        // Noisy targets can be out of reach: such a rollout is skipped, as `collect` does.
        let Ok(mut expert) = Expert::plan(&env, &ExpertConfig { noise, ..Default::default() }, seed) else { continue };
        let (mut surfaces, mut depths) = (Vec::<Surface>::new(), Vec::<Vec<f32>>::new());
        let first_frame = out.images.len();
        for t in 0..expert.len() {
            if t % args.frame_step == 0 {
                let (frame, depth) = if needs_depth { camera.render_with_depth(&env).map(|(f, d)| (f, Some(d)))? } else { (camera.render(&env)?, None) };
                let image = RgbImage::from_raw(frame.width as u32, frame.height as u32, frame.rgb).context("a rendered frame has the wrong size")?;
                out.images.push(image::imageops::resize(&image, w as u32, h as u32, FilterType::Triangle));
                if let Some(d) = depth {
                    depths.push(resize_plane(&d, (frame.height, frame.width), (h, w)));
                }
                if needs_surface {
                    surfaces.push(rays.surface(&env)?);
                }
            }
            if env.step(&expert.act())?.done {
                break;
            }
        }
        let frames_here = out.images.len() - first_frame;
        for t in 0..frames_here {
            let mut maps = Vec::new();
            let mut offsets = Vec::new();
            // Both raised cues store the same mask: made once per frame.
            let mut raised: Option<Vec<f32>> = None;
            for &cue in &config.cues {
                match cue {
                    Cue::Chromaticity | Cue::Foreground | Cue::ForegroundChromaticity => {}
                    Cue::Moving | Cue::MovingChromaticity => {
                        offsets.push(maps.len());
                        maps.extend(std::iter::repeat_n(0.0, h * w));
                    }
                    Cue::Depth => maps.extend(standardised(&depths[t])),
                    Cue::Objects => maps.extend(object_planes(&env, &surfaces[t], cue_size, (h, w))),
                    Cue::Raised | Cue::RaisedChromaticity => maps.extend_from_slice(raised.get_or_insert_with(|| {
                        let plane: Vec<f32> = surfaces[t].raised().into_iter().map(|r| f32::from(u8::from(r))).collect();
                        resize_plane(&plane, cue_size, (h, w))
                    })),
                    Cue::Flow => {
                        let later = &surfaces[(t + args.flow_frames).min(frames_here - 1)].poses;
                        let flow = surfaces[t].flow_to(later);
                        for c in 0..2 {
                            let plane: Vec<f32> = flow.iter().map(|f| f[c] * CUE_DOWNSCALE as f32).collect();
                            maps.extend(resize_plane(&plane, cue_size, (h, w)));
                        }
                    }
                    Cue::Travel => {
                        let ahead: Vec<_> = surfaces[t + 1..(t + 1 + args.travel_frames).min(frames_here)].iter().map(|s| s.poses.clone()).collect();
                        let plane: Vec<f32> = surfaces[t].travel(&ahead).into_iter().map(|d| (1.0 + d / TRAVEL_SCALE_M).ln()).collect();
                        maps.extend(resize_plane(&plane, cue_size, (h, w)));
                    }
                }
            }
            if needs_moving {
                let bodies = surfaces[t].points.iter().map(|p| p.map_or(u16::MAX, |p| p.body as u16)).collect();
                pending.push(PendingMask { frame: out.maps.len(), bodies, offsets });
                tracks.push(surfaces[t].poses.clone());
            }
            out.maps.push(maps);
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    // Which bodies move is known only once every video is seen.
    let moving = moving_bodies(&tracks, MOVING_TOLERANCE);
    for p in pending {
        let plane: Vec<f32> = p.bodies.iter().map(|&b| f32::from(u8::from(moving.get(b as usize).copied().unwrap_or(false)))).collect();
        let mask = resize_plane(&plane, cue_size, (h, w));
        for at in p.offsets {
            out.maps[p.frame][at..at + h * w].copy_from_slice(&mask);
        }
    }
    // The camera is fixed: the median of 500 frames is the empty scene.
    if config.cues.iter().any(|c| matches!(c, Cue::Foreground | Cue::ForegroundChromaticity)) {
        out.background = median_frame(std::slice::from_ref(&out.images), 500);
    }
    out.label = format!(
        "{} expert rollouts of scene {} from seed {}, noise <= {}, every {} steps; flow {} frames ahead, travel over {}",
        args.sim_episodes, args.scene, args.first_seed, args.max_noise, args.frame_step, args.flow_frames, args.travel_frames
    );
    Ok(out)
}
