//! `asolv train-baseline byol`: a self-supervised baseline trained on the same simulator
//! videos as the embedded default's slot model (scripted-expert rollouts from seeds
//! 2,000,000.., never the collection's or the evaluation's), as TOTO trained its BYOL ResNet-18
//! on its own pouring data (issue 23). It writes `OUT/byol.safetensors`, which
//! `--baseline-weights byol=OUT/byol.safetensors` reads in `encode`, `train-bc` and
//! `bench-table`. (MoCo v2 is not implemented yet.)

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use asolv_encoders::baselines::INPUT_SIZE_KEY;
use asolv_encoders::burn::tensor::Device;
use asolv_encoders::training::augment::Augmentations;
use asolv_encoders::training::byol::{BYOL_FILE, ByolConfig, ByolStep, train_byol};
use asolv_eval::plot::line_plot;
use asolv_sim::{PourEnv, Renderer, Scene};
use clap::{Args, ValueEnum};
use image::RgbImage;
use image::imageops::FilterType;
use indicatif::{ProgressBar, ProgressStyle};

use super::train_slots::{expert_rollouts, smoothed, write_report};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum BaselineMethod {
    /// BYOL on a ResNet-18 (512-d), the `byol` baseline's architecture.
    Byol,
}

#[derive(Args, Debug)]
pub struct TrainBaselineArgs {
    pub method: BaselineMethod,
    /// Scripted-expert rollouts (noise drawn from [0, --max-noise]) rendered every --frame-step
    /// steps from seeds --first-seed..: by default the videos the embedded default's slot
    /// model was trained on.
    #[arg(long, default_value_t = 40)]
    pub sim_episodes: usize,
    #[arg(long, default_value_t = 2_000_000)]
    pub first_seed: u64,
    #[arg(long, default_value_t = 3.0)]
    pub max_noise: f64,
    #[arg(long, default_value_t = 10)]
    pub frame_step: usize,
    #[arg(long, default_value = "asolv")]
    pub scene: String,
    /// Side of the square augmented views, and the input the baseline then encodes frames at
    /// (default 112: a quarter of 224x224's cost).
    #[arg(long)]
    pub image_side: Option<usize>,
    #[arg(long)]
    pub steps: Option<usize>,
    #[arg(long)]
    pub batch_size: Option<usize>,
    #[arg(long)]
    pub lr: Option<f64>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long)]
    pub checkpoint_every: Option<usize>,
    /// Continue the run already in --out from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
    #[arg(long, default_value = "out/train-baseline")]
    pub out: PathBuf,
    #[arg(long)]
    pub json: bool,
}

/// Frames are kept at half the camera's 320x240: a view's crop is at most the whole frame and
/// is resized down to the view's side.
const KEPT_SIZE: (u32, u32) = (160, 120);

pub fn run(args: &TrainBaselineArgs) -> Result<()> {
    let started = Instant::now();
    let BaselineMethod::Byol = args.method;
    let defaults = ByolConfig::resnet18_sim();
    let config = ByolConfig {
        augment: Augmentations { side: args.image_side.unwrap_or(defaults.augment.side), ..defaults.augment },
        steps: args.steps.unwrap_or(defaults.steps),
        batch_size: args.batch_size.unwrap_or(defaults.batch_size),
        lr: args.lr.unwrap_or(defaults.lr),
        seed: args.seed,
        checkpoint_every: args.checkpoint_every.unwrap_or(defaults.checkpoint_every),
        ..defaults
    };
    if args.frame_step == 0 || args.sim_episodes == 0 {
        bail!("--frame-step and --sim-episodes must be at least 1");
    }
    let mut env = PourEnv::new(&Scene::parse(&args.scene)?)?;
    let mut renderer = Renderer::task_camera(&env)?;
    let mut frames = Vec::new();
    expert_rollouts(&mut env, args.first_seed, args.sim_episodes, args.max_noise, args.frame_step, |env, _| {
        let f = renderer.render(env)?;
        let image = RgbImage::from_raw(f.width as u32, f.height as u32, f.rgb).context("a rendered frame has the wrong size")?;
        frames.push(image::imageops::resize(&image, KEPT_SIZE.0, KEPT_SIZE.1, FilterType::Triangle));
        Ok(())
    })?;
    let data = format!("{} frames of {} expert rollouts of scene {} from seed {}, noise <= {}, every {} steps", frames.len(), args.sim_episodes, args.scene, args.first_seed, args.max_noise, args.frame_step);
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let side = config.augment.side;
    let supervision = format!("BYOL (self-supervised, no labels) on {data}");
    let metadata = HashMap::from([(INPUT_SIZE_KEY.to_string(), format!("[{side},{side}]")), ("supervision".to_string(), supervision)]);
    let bar = ProgressBar::new(config.steps as u64).with_style(ProgressStyle::with_template("train-baseline byol [{bar:30}] {pos}/{len} steps, {msg}, {elapsed}, eta {eta}").expect("valid template"));
    let progress = train_byol(&frames, &data, &config, &args.out, args.resume, &metadata, &Device::flex(), |s: &ByolStep| {
        bar.set_position(s.step as u64);
        bar.set_message(format!("loss {:.4}", s.loss));
    })?;
    bar.finish_and_clear();
    let window = (progress.losses.len() / 100).max(1);
    line_plot("BYOL loss (2 - 2 cos, both views)", &smoothed(&progress.losses, window), &format!("x{window} steps")).save(args.out.join("loss.png")).context("writing loss.png and loss.svg")?;
    let weights = args.out.join(BYOL_FILE);
    let report = serde_json::json!({
        "method": "byol",
        "weights": weights,
        "use_with": format!("--baseline-weights byol={}", weights.display()),
        "steps": progress.steps_done,
        "frames": frames.len(),
        "data": progress.data,
        "first_loss": progress.losses.first(),
        "final_loss": progress.losses.last(),
        "train_seconds": progress.seconds,
        "wall_seconds": started.elapsed().as_secs_f64(),
        "config": progress.config,
    });
    let summary = format!(
        "trained BYOL {} steps on {} frames in {:.0} s: loss {:.4} -> {:.4}; weights in {} (--baseline-weights byol={})",
        progress.steps_done,
        frames.len(),
        progress.seconds,
        progress.losses.first().copied().unwrap_or(f32::NAN),
        progress.losses.last().copied().unwrap_or(f32::NAN),
        weights.display(),
        weights.display()
    );
    write_report(&args.out, &report, args.json, &summary)
}
