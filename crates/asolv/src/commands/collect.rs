use std::path::PathBuf;

use anyhow::{Result, bail};
use asolv_data::{CollectConfig, collect};
use asolv_sim::expert::{ExpertConfig, run_episode};
use asolv_sim::{PourEnv, Scene};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

#[derive(Args, Debug)]
pub struct CollectArgs {
    /// Dataset folder (created; an interrupted collection there is resumed).
    #[arg(long, default_value = "out/dataset")]
    pub out: PathBuf,
    #[arg(long, default_value = "asolv")]
    pub scene: String,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Successful demonstrations to keep (final reward > 0).
    #[arg(long, default_value_t = 82)]
    pub successes: usize,
    /// Failed demonstrations to keep (final reward 0).
    #[arg(long, default_value_t = 21)]
    pub failures: usize,
    /// Each candidate's expert noise is drawn from U(0, max-noise).
    #[arg(long, default_value_t = 4.0)]
    pub max_noise: f64,
    #[arg(long, default_value_t = 2000)]
    pub max_candidates: usize,
    /// Also store the camera frame of every K-th step in frames.npy (230 kB a frame; frames can
    /// always be re-rendered exactly from the stored states instead).
    #[arg(long, value_name = "K", default_value_t = 0)]
    pub frame_every: usize,
    /// Print the dataset summary as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct DatasetSummary {
    dir: PathBuf,
    mujoco: String,
    episodes: usize,
    successes: usize,
    failures: usize,
    candidates: usize,
    mean_length: f64,
    mean_final_reward: f64,
}

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// asolv dataset folder (made by `asolv collect`).
    #[arg(long, default_value = "out/dataset")]
    pub dataset: PathBuf,
    /// TOTO-format pickle to write.
    #[arg(long, default_value = "out/dataset.pickle")]
    pub out: PathBuf,
    /// Include every step's camera frame as `images` (re-rendered exactly from the stored states;
    /// about 370 MB per 1,600-step episode).
    #[arg(long)]
    pub images: bool,
}

pub fn run_export(args: &ExportArgs) -> Result<()> {
    let bar = ProgressBar::new(0).with_style(ProgressStyle::with_template("export [{bar:30}] {pos}/{len} episodes, eta {eta}").expect("valid template"));
    let n = asolv_data::toto::export_dataset(&args.dataset, &args.out, args.images, |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })?;
    bar.finish_and_clear();
    outln!("{}: {n} trajectories in TOTO's format{}", args.out.display(), if args.images { ", with images" } else { "" })?;
    Ok(())
}

pub fn run(args: &CollectArgs) -> Result<()> {
    let config = CollectConfig {
        scene: args.scene.clone(),
        seed: args.seed,
        successes: args.successes,
        failures: args.failures,
        max_noise: args.max_noise,
        max_candidates: args.max_candidates,
        frame_every: args.frame_every,
    };
    let bar = ProgressBar::new((args.successes + args.failures) as u64).with_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} kept, {elapsed} elapsed, eta {eta}").expect("valid template"),
    );
    let done = collect(&args.out, &config, |index, e, kept| {
        bar.set_position(index.episodes.len() as u64);
        bar.set_message(format!("collect: {} ok / {} failed (candidate {}: reward {:.0}{})", index.successes(), index.failures(), e.candidate, e.final_reward, if kept { "" } else { ", not needed" }));
    })?;
    bar.finish();
    let index = done.index;
    let n = index.episodes.len().max(1) as f64;
    let summary = DatasetSummary {
        dir: args.out.clone(),
        mujoco: index.mujoco.clone(),
        episodes: index.episodes.len(),
        successes: index.successes(),
        failures: index.failures(),
        candidates: index.next_candidate,
        mean_length: index.episodes.iter().map(|e| e.length as f64).sum::<f64>() / n,
        mean_final_reward: index.episodes.iter().map(|e| e.final_reward).sum::<f64>() / n,
    };
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&summary)?)?;
    } else {
        outln!(
            "{}: {} episodes ({} successes, {} failures) from {} candidates; mean length {:.0} steps, mean final reward {:.1}",
            args.out.display(),
            summary.episodes,
            summary.successes,
            summary.failures,
            summary.candidates,
            summary.mean_length,
            summary.mean_final_reward
        )?;
    }
    Ok(())
}

#[derive(Args, Debug)]
pub struct ExpertArgs {
    #[arg(long, default_value = "asolv")]
    pub scene: String,
    /// Episodes, with seeds first-seed, first-seed + 1, ...
    #[arg(long, default_value_t = 100)]
    pub episodes: u64,
    #[arg(long, default_value_t = 0)]
    pub first_seed: u64,
    /// Expert noise scale (0 = clean).
    #[arg(long, default_value_t = 0.0)]
    pub noise: f64,
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct ExpertReport {
    scene: String,
    mujoco: &'static str,
    noise: f64,
    episodes: u64,
    success_rate: f64,
    mean_reward: f64,
    mean_length: f64,
    rewards: Vec<f64>,
    seeds: Vec<u64>,
}

pub fn run_expert(args: &ExpertArgs) -> Result<()> {
    if args.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let scene = Scene::parse(&args.scene)?;
    let seeds: Vec<u64> = (args.first_seed..args.first_seed + args.episodes).collect();
    let workers = std::thread::available_parallelism().map_or(1, |n| n.get()).min(seeds.len());
    let bar = ProgressBar::new(args.episodes).with_style(
        ProgressStyle::with_template("expert [{bar:30}] {pos}/{len} episodes, eta {eta}").expect("valid template"),
    );
    let config = ExpertConfig { noise: args.noise, ..Default::default() };
    // Episodes are independent: one environment per worker thread.
    let results: Vec<Result<Vec<(u64, f64, usize)>>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..workers)
            .map(|w| {
                let (seeds, scene, config, bar) = (&seeds, &scene, &config, &bar);
                s.spawn(move || -> Result<Vec<(u64, f64, usize)>> {
                    let mut env = PourEnv::new(scene)?;
                    let mut out = Vec::new();
                    for &seed in seeds.iter().skip(w).step_by(workers) {
                        env.reset(seed)?;
                        // An expert that cannot plan (noise pushed a target out of reach) failed.
                        let (reward, len) = match run_episode(&mut env, config, seed) {
                            Err(asolv_sim::SimError::Unreachable(why)) => {
                                tracing::warn!(seed, "{why}");
                                (0.0, 0)
                            }
                            other => other?,
                        };
                        out.push((seed, reward, len));
                        bar.inc(1);
                    }
                    Ok(out)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().expect("worker panicked")).collect()
    });
    bar.finish();
    let mut all = Vec::new();
    for r in results {
        all.extend(r?);
    }
    all.sort_by_key(|r| r.0);
    let n = all.len() as f64;
    let report = ExpertReport {
        scene: args.scene.clone(),
        mujoco: asolv_sim::mujoco_version(),
        noise: args.noise,
        episodes: args.episodes,
        success_rate: all.iter().filter(|r| r.1 > 0.0).count() as f64 / n,
        mean_reward: all.iter().map(|r| r.1).sum::<f64>() / n,
        mean_length: all.iter().map(|r| r.2 as f64).sum::<f64>() / n,
        rewards: all.iter().map(|r| r.1).collect(),
        seeds: all.iter().map(|r| r.0).collect(),
    };
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&report)?)?;
    } else {
        outln!(
            "expert on {} (noise {}): success rate {:.2}, mean final reward {:.1}, mean length {:.0} steps over {} episodes (seeds {}..{})",
            report.scene,
            report.noise,
            report.success_rate,
            report.mean_reward,
            report.mean_length,
            report.episodes,
            args.first_seed,
            args.first_seed + args.episodes
        )?;
    }
    Ok(())
}
