//! `asolv replay`: recorded action sequences replayed with TOTO's reset and step semantics.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use asolv_data::replay_input::load_replay_input;
use asolv_sim::replay::{ReplayResult, replay};
use asolv_sim::{PourEnv, Renderer, Scene, SimError};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

#[derive(Args, Debug, Clone)]
pub struct ReplayArgs {
    /// Scene: asolv, toto:DIR (TOTO's original files, the mug's 2.3.7 inertial pinned) to compare with
    /// TOTO's environment, or toto-as-loaded:DIR (the same files exactly as this MuJoCo reads them).
    #[arg(long, default_value = "asolv")]
    pub scene: String,
    /// The episodes: replay JSON ({"episodes": [{"tank_pos", "init_joints", "init_qvel",
    /// "actions"}]}), a pickle holding the same, or an `asolv collect` dataset folder.
    #[arg(long)]
    pub input: PathBuf,
    /// Write the camera image after each step: DIR/episode_NNN/step_NNNNN.png (YouTube-VIS's
    /// layout, which `train-slots --videos` reads).
    #[arg(long)]
    pub frames: Option<PathBuf>,
    /// With --frames: only every K-th step's image (steps 0, K, 2K ...).
    #[arg(long, value_name = "K", default_value_t = 1)]
    pub frame_every: usize,
    /// With --frames: png (lossless) or jpg (lossy, about a fifth of the size; YouTube-VIS's).
    #[arg(long, default_value = "png", value_parser = ["png", "jpg"])]
    pub frame_format: String,
    /// Print {"mujoco", "episodes": [{"joints", "rewards", "final_particles"}]} as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
pub struct ReplayReport {
    pub mujoco: &'static str,
    pub episodes: Vec<ReplayResult>,
}

pub fn run(args: &ReplayArgs) -> Result<()> {
    if args.frame_every == 0 {
        bail!("--frame-every must be at least 1");
    }
    let episodes = load_replay_input(&args.input)?;
    let mut env = PourEnv::new(&Scene::parse(&args.scene)?)?;
    let mut renderer = match &args.frames {
        Some(_) => Some(Renderer::task_camera(&env)?),
        None => None,
    };
    let steps: usize = episodes.iter().map(|e| e.actions.len()).sum();
    let bar = ProgressBar::new(steps as u64).with_style(ProgressStyle::with_template("replay [{bar:30}] {pos}/{len} steps, {per_sec}, eta {eta}").expect("valid template"));
    let mut results = Vec::with_capacity(episodes.len());
    for (i, episode) in episodes.iter().enumerate() {
        let dir = args.frames.as_ref().map(|d| d.join(format!("episode_{i:03}")));
        if let Some(dir) = &dir {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let result = replay(&mut env, episode, |env, t| {
            bar.inc(1);
            if let (Some(renderer), Some(dir)) = (renderer.as_mut(), &dir)
                && t % args.frame_every == 0
            {
                let frame = renderer.render(env)?;
                let path = dir.join(format!("step_{t:05}.{}", args.frame_format));
                image::save_buffer(&path, &frame.rgb, frame.width as u32, frame.height as u32, image::ColorType::Rgb8)
                    .map_err(|e| SimError::Render(format!("writing {}: {e}", path.display())))?;
            }
            Ok(())
        })
        .with_context(|| format!("episode {i}"))?;
        results.push(result);
    }
    bar.finish_and_clear();
    let report = ReplayReport { mujoco: asolv_sim::mujoco_version(), episodes: results };
    if args.json {
        outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        outln!("| episode | steps | final reward | max reward |\n|---:|---:|---:|---:|")?;
        for (i, e) in report.episodes.iter().enumerate() {
            let max = e.rewards.iter().copied().fold(0.0, f64::max);
            outln!("| {i} | {} | {:.1} | {max:.1} |", e.rewards.len(), e.rewards.last().copied().unwrap_or(0.0))?;
        }
    }
    Ok(())
}
