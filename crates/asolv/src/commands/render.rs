use std::path::PathBuf;

use anyhow::{Context, Result};
use asolv_encoders::masks::PALETTE;
use asolv_sim::env::action_for_targets;
use asolv_sim::render::{CAMERA, HEIGHT, WIDTH};
use asolv_sim::{PourEnv, Renderer, Scene};
use clap::Args;
use serde::Serialize;

#[derive(Args, Debug)]
pub struct RenderArgs {
    /// `asolv` (asolv's own scene), `toto:DIR` (TOTO's original files in DIR, the mug's MuJoCo-2.3.7
    /// inertial pinned) or `toto-as-loaded:DIR` (the same files exactly as this MuJoCo reads them).
    #[arg(long, default_value = "asolv")]
    pub scene: String,
    /// Episode seed: the initial state drawn from TOTO's reset distribution.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Hold the reset pose this many environment steps (10 ms each) before rendering.
    #[arg(long, default_value_t = 0)]
    pub steps: usize,
    #[arg(long, default_value = CAMERA)]
    pub camera: String,
    #[arg(long, default_value_t = WIDTH)]
    pub width: usize,
    #[arg(long, default_value_t = HEIGHT)]
    pub height: usize,
    /// Output PNG.
    #[arg(long, default_value = "out/render.png")]
    pub out: PathBuf,
    /// Also write the ground-truth object ids (ray cast), one colour per body, to this PNG.
    #[arg(long)]
    pub ids: Option<PathBuf>,
    /// Print what was rendered as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Rendered {
    mujoco: &'static str,
    scene: String,
    seed: u64,
    steps: usize,
    reward: f64,
    image: PathBuf,
    ids: Option<PathBuf>,
}

pub fn run(args: &RenderArgs) -> Result<()> {
    let mut env = PourEnv::new(&Scene::parse(&args.scene)?)?;
    let q = env.reset(args.seed)?;
    let hold = action_for_targets(&q);
    for _ in 0..args.steps {
        env.step(&hold)?;
    }
    let mut renderer = Renderer::new(&env, &args.camera, args.width, args.height)?;
    let frame = renderer.render(&mut env)?;
    if let Some(dir) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let (w, h) = (frame.width as u32, frame.height as u32);
    image::RgbImage::from_raw(w, h, frame.rgb)
        .context("frame size")?
        .save(&args.out)
        .with_context(|| format!("writing {}", args.out.display()))?;
    if let Some(path) = &args.ids {
        let ids = renderer.object_ids(&env)?;
        let img = image::RgbImage::from_fn(w, h, |x, y| match ids[(y * w + x) as usize] {
            None => image::Rgb([0, 0, 0]),
            Some(b) => image::Rgb(PALETTE[b % PALETTE.len()]),
        });
        img.save(path).with_context(|| format!("writing {}", path.display()))?;
    }
    let out = Rendered {
        mujoco: asolv_sim::mujoco_version(),
        scene: args.scene.clone(),
        seed: args.seed,
        steps: args.steps,
        reward: env.reward(),
        image: args.out.clone(),
        ids: args.ids.clone(),
    };
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&out)?)?;
    } else {
        outln!("wrote {} ({}x{}, camera {}, seed {}, MuJoCo {})", args.out.display(), w, h, args.camera, args.seed, out.mujoco)?;
    }
    Ok(())
}

#[derive(Args, Debug)]
pub struct SimCheckArgs {
    #[arg(long, default_value = "asolv")]
    pub scene: String,
    /// Print `{"ok", "checks": [{"name", "ok", "value", "expected"}]}`.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct SimCheckReport {
    ok: bool,
    scene: String,
    mujoco: &'static str,
    checks: Vec<asolv_sim::checks::Check>,
}

/// Runs the scene checks (drop-in, hold, servo step responses, reward counting, reset ranges,
/// determinism); fails when any check fails.
pub fn run_sim_check(args: &SimCheckArgs) -> Result<()> {
    let mut env = PourEnv::new(&Scene::parse(&args.scene)?)?;
    let checks = asolv_sim::checks::run_all(&mut env)?;
    let report = SimCheckReport { ok: checks.iter().all(|c| c.ok), scene: args.scene.clone(), mujoco: asolv_sim::mujoco_version(), checks };
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&report)?)?;
    } else {
        for c in &report.checks {
            outln!("{} {:<20} {} (expected {})", if c.ok { "ok  " } else { "FAIL" }, c.name, c.value, c.expected)?;
        }
    }
    if !report.ok {
        anyhow::bail!("sim-check failed on scene {}", args.scene);
    }
    Ok(())
}
