//! `asolv train-baseline byol|moco`: a self-supervised baseline trained on the same simulator
//! videos as the embedded default's slot model (scripted-expert rollouts from seeds
//! 2,000,000.., never the collection's or the evaluation's), as TOTO trained its BYOL ResNet-18
//! on its own pouring data (issue 23). It writes `OUT/byol.safetensors` or
//! `OUT/moco.safetensors`, which `--baseline-weights byol=FILE` or `moco=FILE` reads in
//! `encode`, `train-bc` and `bench-table`.

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use asolv_encoders::baselines::INPUT_SIZE_KEY;
use asolv_encoders::burn::tensor::Device;
use asolv_encoders::training::augment::Augmentations;
use asolv_encoders::training::byol::{BYOL_FILE, ByolConfig, train_byol};
use asolv_encoders::training::moco::{MOCO_FILE, MocoConfig, train_moco};
use asolv_encoders::training::two_view::RunStep;
use asolv_eval::plot::line_plot;
use asolv_sim::Renderer;
use clap::{Args, ValueEnum};
use image::RgbImage;
use image::imageops::FilterType;
use indicatif::{ProgressBar, ProgressStyle};

use super::train_slots::{ExpertVideoArgs, smoothed, write_report};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum BaselineMethod {
    /// BYOL on a ResNet-18 (512-d), the `byol` baseline's architecture.
    Byol,
    /// MoCo v2 on a ResNet-18 (512-d; the paper's MoCo is a ResNet-50, 2048-d, which does not
    /// train in the budget on 2 cores): `--baseline-weights moco=OUT/moco.safetensors`.
    Moco,
}

impl BaselineMethod {
    fn name(self) -> &'static str {
        match self {
            BaselineMethod::Byol => "byol",
            BaselineMethod::Moco => "moco",
        }
    }
}

#[derive(Args, Debug)]
pub struct TrainBaselineArgs {
    pub method: BaselineMethod,
    /// Scripted-expert rollouts (noise drawn from [0, --max-noise]) rendered every --frame-step
    /// steps from seeds --first-seed..: by default the videos the embedded default's slot
    /// model was trained on.
    #[arg(long, default_value_t = 40)]
    pub sim_episodes: usize,
    #[command(flatten)]
    pub expert: ExpertVideoArgs,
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
    /// MoCo only: groups each batch norm splits the batch into, MoCo's shuffle BN on one device
    /// (default 4, as 4 GPUs; each group needs at least 2 samples). 1 turns shuffle BN off.
    #[arg(long)]
    pub bn_groups: Option<usize>,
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

fn progress_bar(method: &str, steps: usize) -> ProgressBar {
    ProgressBar::new(steps as u64).with_style(ProgressStyle::with_template(&format!("train-baseline {method} [{{bar:30}}] {{pos}}/{{len}} steps, {{msg}}, {{elapsed}}, eta {{eta}}")).expect("valid template"))
}

fn show(bar: &ProgressBar, s: &RunStep) {
    bar.set_position(s.step as u64);
    bar.set_message(format!("loss {:.4}", s.loss));
}

/// What a run gives back, whichever the method.
struct Trained {
    steps_done: usize,
    losses: Vec<f32>,
    seconds: f64,
    data: String,
    config: serde_json::Value,
}

/// A method's configuration from the defaults and the flags, checked before any frame is rendered.
enum Plan {
    Byol(ByolConfig),
    Moco(MocoConfig),
}

impl Plan {
    fn new(args: &TrainBaselineArgs) -> Result<Plan> {
        if args.bn_groups.is_some() && args.method != BaselineMethod::Moco {
            bail!("--bn-groups applies to moco only (BYOL's batch norms see the whole batch)");
        }
        let plan = match args.method {
            BaselineMethod::Byol => {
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
                config.validate()?;
                Plan::Byol(config)
            }
            BaselineMethod::Moco => {
                let defaults = MocoConfig::resnet18_sim();
                let batch_size = args.batch_size.unwrap_or(defaults.batch_size);
                let config = MocoConfig {
                    augment: Augmentations::moco_v2(args.image_side.unwrap_or(defaults.augment.side)),
                    steps: args.steps.unwrap_or(defaults.steps),
                    batch_size,
                    // MoCo's rule: 0.03 per 256 samples; the queue follows a smaller batch.
                    lr: args.lr.unwrap_or(0.03 * batch_size as f64 / 256.0),
                    queue: defaults.queue.div_ceil(batch_size) * batch_size,
                    bn_groups: args.bn_groups.unwrap_or(defaults.bn_groups),
                    seed: args.seed,
                    checkpoint_every: args.checkpoint_every.unwrap_or(defaults.checkpoint_every),
                    ..defaults
                };
                config.validate().map_err(|e| anyhow::anyhow!("{e} (choose them with --batch-size and --bn-groups; --bn-groups 1 turns shuffle BN off)"))?;
                Plan::Moco(config)
            }
        };
        Ok(plan)
    }

    fn steps(&self) -> usize {
        match self {
            Plan::Byol(c) => c.steps,
            Plan::Moco(c) => c.steps,
        }
    }
}

pub fn run(args: &TrainBaselineArgs, device: &Device) -> Result<()> {
    let started = Instant::now();
    if args.expert.frame_step == 0 || args.sim_episodes == 0 {
        bail!("--frame-step and --sim-episodes must be at least 1");
    }
    let plan = Plan::new(args)?;
    let mut env = args.expert.env()?;
    let mut renderer = Renderer::task_camera(&env)?;
    let mut frames = Vec::new();
    args.expert.rollouts(&mut env, args.sim_episodes, |env, _| {
        let f = renderer.render(env)?;
        let image = RgbImage::from_raw(f.width as u32, f.height as u32, f.rgb).context("a rendered frame has the wrong size")?;
        frames.push(image::imageops::resize(&image, KEPT_SIZE.0, KEPT_SIZE.1, FilterType::Triangle));
        Ok(())
    })?;
    let data = format!("{} frames of {}", frames.len(), args.expert.describe(args.sim_episodes));
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let method = args.method.name();
    let (label, file, loss_title) = match args.method {
        BaselineMethod::Byol => ("BYOL", BYOL_FILE, "BYOL loss (2 - 2 cos, both views)"),
        BaselineMethod::Moco => ("MoCo v2", MOCO_FILE, "MoCo v2 loss (InfoNCE against the queue)"),
    };
    let metadata = |side: usize| HashMap::from([(INPUT_SIZE_KEY.to_string(), format!("[{side},{side}]")), ("supervision".to_string(), format!("{label} (self-supervised, no labels) on {data}"))]);
    let bar = progress_bar(method, plan.steps());
    let trained = match &plan {
        Plan::Byol(config) => {
            let p = train_byol(&frames, &data, config, &args.out, args.resume, &metadata(config.augment.side), device, |s| show(&bar, s))?;
            Trained { steps_done: p.steps_done, losses: p.losses, seconds: p.seconds, data: p.data, config: serde_json::to_value(&p.config)? }
        }
        Plan::Moco(config) => {
            let p = train_moco(&frames, &data, config, &args.out, args.resume, &metadata(config.augment.side), device, |s| show(&bar, s))?;
            Trained { steps_done: p.steps_done, losses: p.losses, seconds: p.seconds, data: p.data, config: serde_json::to_value(&p.config)? }
        }
    };
    bar.finish_and_clear();
    let window = (trained.losses.len() / 100).max(1);
    line_plot(loss_title, &smoothed(&trained.losses, window), &format!("x{window} steps")).save(args.out.join("loss.png")).context("writing loss.png and loss.svg")?;
    let weights = args.out.join(file);
    let report = serde_json::json!({
        "method": method,
        "weights": weights,
        "use_with": format!("--baseline-weights {method}={}", weights.display()),
        "steps": trained.steps_done,
        "frames": frames.len(),
        "data": trained.data,
        "first_loss": trained.losses.first(),
        "final_loss": trained.losses.last(),
        "train_seconds": trained.seconds,
        "wall_seconds": started.elapsed().as_secs_f64(),
        "config": trained.config,
    });
    let summary = format!(
        "trained {label} {} steps on {} frames in {:.0} s: loss {:.4} -> {:.4}; weights in {} (--baseline-weights {method}={})",
        trained.steps_done,
        frames.len(),
        trained.seconds,
        trained.losses.first().copied().unwrap_or(f32::NAN),
        trained.losses.last().copied().unwrap_or(f32::NAN),
        weights.display(),
        weights.display()
    );
    write_report(&args.out, &report, args.json, &summary)
}
