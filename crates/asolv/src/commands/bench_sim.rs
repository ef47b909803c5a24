//! `asolv bench-sim`: environment steps/s and rendered frames/s, beside TOTO's loop in MuJoCo's
//! Python bindings (scripts/bench_mujoco_python.py) on the same scene file, run in the same
//! invocation where `mujoco` is importable. A benchmark, not a test.

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use asolv_sim::{PourEnv, Renderer, Scene};
use clap::Args;
use serde::{Deserialize, Serialize};

#[derive(Args, Debug)]
pub struct BenchSimArgs {
    #[arg(long, default_value = "asolv")]
    pub scene: String,
    /// Environment steps timed (5 physics steps each).
    #[arg(long, default_value_t = 2000)]
    pub steps: usize,
    /// Frames rendered (320x240, task camera).
    #[arg(long, default_value_t = 50)]
    pub frames: usize,
    #[arg(long, default_value = "python3")]
    pub python: String,
    #[arg(long)]
    pub no_python: bool,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Serialize, Deserialize)]
struct Speed {
    env_steps_per_second: f64,
    ms_per_frame: f64,
}

#[derive(Serialize)]
struct Report {
    scene: String,
    mujoco: &'static str,
    asolv: Speed,
    python: Option<Speed>,
    /// asolv steps/s over Python's, and Python's ms/frame over asolv's: above 1 = asolv faster.
    step_ratio: Option<f64>,
    frame_ratio: Option<f64>,
}

fn time_asolv(scene: &Scene, args: &BenchSimArgs) -> Result<Speed> {
    let mut env = PourEnv::new(scene)?;
    env.reset(0)?;
    let t = Instant::now();
    for i in 0..args.steps {
        let a: [f64; 7] = std::array::from_fn(|k| ((i * 7 + k) as f64 * 0.37).sin() * 0.5);
        if env.step(&a)?.done {
            env.reset(i as u64)?;
        }
    }
    let env_steps_per_second = args.steps as f64 / t.elapsed().as_secs_f64();
    let mut renderer = Renderer::task_camera(&env)?;
    renderer.render(&mut env)?; // warm-up
    let t = Instant::now();
    for _ in 0..args.frames {
        renderer.render(&mut env)?;
    }
    Ok(Speed { env_steps_per_second, ms_per_frame: 1000.0 * t.elapsed().as_secs_f64() / args.frames.max(1) as f64 })
}

fn time_python(scene: &Scene, args: &BenchSimArgs) -> Result<Option<Speed>> {
    let importable = Command::new(&args.python).args(["-c", "import mujoco"]).output().map(|o| o.status.success()).unwrap_or(false);
    if !importable {
        tracing::warn!("MuJoCo's Python bindings are not importable by {}: no ratios", args.python);
        return Ok(None);
    }
    let scratch = std::env::temp_dir();
    let xml = scene.xml_file(&scratch)?;
    let script = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../scripts/bench_mujoco_python.py"));
    let out = Command::new(&args.python)
        .arg(&script)
        .arg("--xml")
        .arg(&xml)
        .args(["--steps", &args.steps.to_string(), "--frames", &args.frames.to_string()])
        .output()
        .with_context(|| format!("running {}", script.display()))?;
    if !out.status.success() {
        bail!("{} failed: {}", script.display(), String::from_utf8_lossy(&out.stderr));
    }
    Ok(Some(serde_json::from_slice(&out.stdout).context("reading the Python script's JSON")?))
}

pub fn run(args: &BenchSimArgs) -> Result<()> {
    if args.steps == 0 || args.frames == 0 {
        bail!("--steps and --frames must be at least 1");
    }
    let scene = Scene::parse(&args.scene)?;
    let asolv = time_asolv(&scene, args)?;
    let python = if args.no_python { None } else { time_python(&scene, args)? };
    let report = Report {
        scene: args.scene.clone(),
        mujoco: asolv_sim::mujoco_version(),
        step_ratio: python.as_ref().map(|p| asolv.env_steps_per_second / p.env_steps_per_second),
        frame_ratio: python.as_ref().map(|p| p.ms_per_frame / asolv.ms_per_frame),
        asolv,
        python,
    };
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&report)?)?;
        return Ok(());
    }
    let opt = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.2}"));
    outln!("| {} (MuJoCo {}) | asolv | Python bindings | asolv / Python |", report.scene, report.mujoco)?;
    outln!("|---|---|---|---|")?;
    outln!(
        "| env steps/s | {:.0} | {} | {} |",
        report.asolv.env_steps_per_second,
        report.python.as_ref().map_or("-".into(), |p| format!("{:.0}", p.env_steps_per_second)),
        opt(report.step_ratio)
    )?;
    outln!(
        "| ms per frame (320x240) | {:.1} | {} | {} |",
        report.asolv.ms_per_frame,
        report.python.as_ref().map_or("-".into(), |p| format!("{:.1}", p.ms_per_frame)),
        opt(report.frame_ratio)
    )?;
    Ok(())
}
