//! `asolv demo`, the README's main job: the whole pipeline at a size that runs on two CPU cores
//! in minutes, with nothing but what asolv embeds. It collects a small expert dataset, encodes
//! its frames, trains BC agents per representation, evaluates them in the simulator, and writes
//! the report (table.md, report.json, table.csv, PNG plots, a rollout GIF with slot masks).
//!
//! The A-SOLV row uses asolv's embedded default encoder (trained by asolv on simulator videos;
//! no DINOv2/SOLV weights can be downloaded here), and the report says so. Joints-only and
//! privileged (joints + the container's position, the expert's knowledge) rows frame it.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use asolv_data::{CollectConfig, collect};
use asolv_encoders::burn::tensor::Device;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use super::encoder_args::{BaselineArgs, EncoderArgs};
use super::policy::{BcArgs, ChunkArgs, IqlArgs, RolloutArgs};
use super::table::{self, BenchTableArgs};

#[derive(Args, Debug)]
pub struct DemoArgs {
    /// Report folder (the dataset, cache and agents go inside it).
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Successful / failed demonstrations to collect (TOTO's set: 82 / 21).
    #[arg(long, default_value_t = 16)]
    pub successes: usize,
    #[arg(long, default_value_t = 4)]
    pub failures: usize,
    /// Agents per representation (paper: 5).
    #[arg(long, default_value_t = 2)]
    pub agents: usize,
    /// Rollouts per agent (paper: 100).
    #[arg(long, default_value_t = 10)]
    pub rollouts: usize,
    /// BC epochs (TOTO: 80).
    #[arg(long, default_value_t = 20)]
    pub epochs: usize,
    /// Print report.json instead of the table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: &DemoArgs, device: &Device) -> Result<()> {
    let started = Instant::now();
    let dataset = args.out.join("dataset");
    let config = CollectConfig { successes: args.successes, failures: args.failures, ..Default::default() };
    let bar = ProgressBar::new((args.successes + args.failures) as u64)
        .with_style(ProgressStyle::with_template("collect [{bar:30}] {pos}/{len} episodes kept, eta {eta}").expect("valid template"));
    let collected = collect(&dataset, &config, |index, _, _| bar.set_position(index.episodes.len() as u64))?;
    bar.finish_and_clear();
    tracing::info!(episodes = collected.index.episodes.len(), dir = %dataset.display(), "dataset");
    let encoder = EncoderArgs {
        backbone_weights: None,
        slot_weights: None,
        random_init: None,
        backbone: "demo".into(),
        image_size: "112x112".into(),
        slots: 4,
        what_only: false,
        where_scale: None,
    };
    let bc = BcArgs { epochs: args.epochs, ..BcArgs::defaults() };
    let table_args = BenchTableArgs {
        dataset,
        rows: "joints,privileged,asolv-k4".into(),
        encoder,
        baselines: BaselineArgs::default(),
        random_baselines: false,
        algo: "bc".into(),
        chunk: ChunkArgs { stride: 10, horizon: 10 },
        bc,
        iql: IqlArgs::defaults(),
        agents: args.agents,
        first_agent_seed: 0,
        rollout: RolloutArgs { scene: "asolv".into(), rollouts: args.rollouts, first_seed: 1_000_000, init_positions: None, workers: None },
        cache: args.out.join("cache"),
        out: args.out.clone(),
        json: false,
    };
    let mut report = table::run_quiet(&table_args, device)?;
    report.wall_seconds = started.elapsed().as_secs_f64();
    report.settings["demo"] = serde_json::json!({
        "successes": args.successes, "failures": args.failures,
        "note": "smaller than the paper's protocol (103 trajectories, 5 agents x 100 rollouts, 80 epochs, every step observed) to run on 2 CPU cores; \
                 the A-SOLV row's encoder is asolv's embedded default (a 2-block ViT/8 at 192x256 pretrained by `asolv train-backbone` \
                 on simulator videos to predict what moves and its colour, no labels, and SOLV's slot model on its frozen features, \
                 trained by `asolv train-slots --preset sim-default`), not DINOv2 + SOLV",
    });
    table::write_reports(&args.out, &report)?;
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&report)?)?;
    } else {
        out!("{}", asolv_eval::table::markdown(&report.rows))?;
        outln!(
            "\nweights: A-SOLV row = asolv's embedded default encoder (SOLV's slot model on a ViT/8 pretrained on simulator videos without labels), not DINOv2 + SOLV.\n\
             counts: {} + {} demonstrations, {} agents x {} rollouts, {} epochs, observations every 10 steps (the paper: 82 + 21, 5 x 100, 80, every step).\n\
             report: {}/table.md, report.json, table.csv, success_rate.png/.svg, reward.png/.svg, rollout.gif, masks.png ({:.0} s)",
            args.successes,
            args.failures,
            args.agents,
            args.rollouts,
            args.epochs,
            args.out.display(),
            report.wall_seconds
        )?;
    }
    Ok(())
}
