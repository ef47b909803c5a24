//! `asolv train-bc` and `asolv eval`: a policy on [joints, representation] trained offline on a
//! dataset folder, then rolled out in the pouring task.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use asolv_encoders::burn::tensor::Device;
use asolv_eval::cache::{Episodes, dataset_trajectories};
use asolv_eval::plot::{curves_plot, line_plot};
use asolv_eval::rollout::{EvalConfig, Evaluation, RolloutResult, Start, evaluate};
use asolv_policy::{BcConfig, IqlConfig, Policy, Windows, bc_samples, iql_transitions, train_bc, train_iql};
use asolv_sim::Scene;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use super::encoder_args::{BaselineArgs, Built, EncoderArgs, ReprSpec};

/// What `train-bc` and `train-iql` share: the data, the representation, the chunks.
#[derive(Args, Debug, Clone)]
pub struct TrainCommon {
    /// Dataset folder (made by `asolv collect`).
    #[arg(long, default_value = "out/dataset")]
    pub dataset: PathBuf,
    /// What the policy sees beside the joints: joints (nothing), privileged (the container
    /// position), asolv (the A-SOLV representation of the camera frame), backbone-global (the
    /// A-SOLV encoder's backbone without slots, its tokens averaged), or a baseline encoder's
    /// embedding of it (resnet50, moco, byol, clip, dinov2).
    #[arg(long, default_value = "asolv")]
    pub repr: String,
    #[command(flatten)]
    pub encoder: EncoderArgs,
    #[command(flatten)]
    pub baselines: BaselineArgs,
    #[command(flatten)]
    pub chunk: ChunkArgs,
    /// Seed of the initialisation, shuffling and dropout (one agent per seed).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Policy folder: policy.safetensors + policy.json, and train/ (resumable checkpoints).
    #[arg(long, default_value = "out/policy")]
    pub out: PathBuf,
    /// Representation cache (frames encoded once per encoder and dataset).
    #[arg(long, default_value = "out/cache")]
    pub cache: PathBuf,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug, Clone)]
pub struct TrainBcArgs {
    #[command(flatten)]
    pub common: TrainCommon,
    #[command(flatten)]
    pub bc: BcArgs,
}

#[derive(Args, Debug, Clone)]
pub struct TrainIqlArgs {
    #[command(flatten)]
    pub common: TrainCommon,
    #[command(flatten)]
    pub iql: IqlArgs,
}

/// Observation stride and action chunks.
#[derive(Args, Debug, Clone)]
pub struct ChunkArgs {
    /// Observe every N-th step: training samples start there (1 = TOTO's every step; the
    /// policy queries every H steps, so N = H keeps exactly the query steps; IQL needs N | H).
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Actions per chunk H (a policy query every H steps).
    #[arg(long, default_value_t = 10)]
    pub horizon: usize,
}

/// IQL's settings (d3rlpy's defaults, DESIGN §7).
#[derive(Args, Debug, Clone)]
pub struct IqlArgs {
    #[arg(long, default_value_t = 256)]
    pub iql_hidden: usize,
    #[arg(long, default_value_t = 3e-4)]
    pub actor_lr: f64,
    #[arg(long, default_value_t = 3e-4)]
    pub critic_lr: f64,
    #[arg(long, default_value_t = 256)]
    pub iql_batch_size: usize,
    #[arg(long, default_value_t = 0.99)]
    pub gamma: f32,
    #[arg(long, default_value_t = 0.005)]
    pub tau: f32,
    #[arg(long, default_value_t = 0.7)]
    pub expectile: f32,
    /// Inverse temperature of the advantage weights.
    #[arg(long, default_value_t = 3.0)]
    pub beta: f32,
    #[arg(long, default_value_t = 100.0)]
    pub max_weight: f32,
    /// Gradient steps.
    #[arg(long, default_value_t = 100_000)]
    pub iql_steps: usize,
    /// Steps between checkpoints (the resume granularity).
    #[arg(long, default_value_t = 5_000)]
    pub checkpoint_every: usize,
}

impl IqlArgs {
    /// The command-line defaults.
    pub fn defaults() -> Self {
        cli_defaults()
    }

    pub fn config(&self, horizon: usize, seed: u64) -> IqlConfig {
        IqlConfig {
            horizon,
            hidden: self.iql_hidden,
            actor_lr: self.actor_lr,
            critic_lr: self.critic_lr,
            batch_size: self.iql_batch_size,
            gamma: self.gamma,
            tau: self.tau,
            expectile: self.expectile,
            beta: self.beta,
            max_weight: self.max_weight,
            steps: self.iql_steps,
            checkpoint_every: self.checkpoint_every,
            seed,
        }
    }
}

/// A group of options as the command line gives them when none is passed.
fn cli_defaults<T: clap::Args + clap::FromArgMatches>() -> T {
    let matches = T::augment_args(clap::Command::new("asolv")).get_matches_from(["asolv"]);
    T::from_arg_matches(&matches).expect("every option has a default")
}

/// A training algorithm with its settings.
#[derive(Debug, Clone)]
pub enum Algo {
    Bc(BcConfig),
    Iql(IqlConfig),
}

impl Algo {
    pub fn name(&self) -> &'static str {
        match self {
            Algo::Bc(_) => "bc",
            Algo::Iql(_) => "iql",
        }
    }
}

/// TOTO's BC settings (DESIGN §7 defaults; TOTO's `train.py` and `dataset_traj.py`).
#[derive(Args, Debug, Clone)]
pub struct BcArgs {
    #[arg(long, default_value_t = 2048)]
    pub hidden: usize,
    #[arg(long, default_value_t = 0.1)]
    pub dropout: f32,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 128)]
    pub batch_size: usize,
    #[arg(long, default_value_t = 80)]
    pub epochs: usize,
    /// Which windows become samples: toto (starts in range(T - H + 1), a trajectory no longer
    /// than H padded with its last action) or interior (range(T - H), asolv's earlier choice).
    #[arg(long, default_value = "toto")]
    pub windows: Windows,
    /// Normalise by the population std instead of TOTO's unbiased one.
    #[arg(long)]
    pub population_std: bool,
    /// Fraction of the windows held out of training for the held-out loss (TOTO's
    /// random_split: 0.2; 0 trains on all).
    #[arg(long, default_value_t = 0.2)]
    pub holdout_fraction: f64,
}

impl BcArgs {
    /// The command-line defaults.
    pub fn defaults() -> Self {
        cli_defaults()
    }

    pub fn config(&self, horizon: usize, seed: u64) -> BcConfig {
        BcConfig {
            horizon,
            hidden: self.hidden,
            dropout: self.dropout,
            lr: self.lr,
            batch_size: self.batch_size,
            epochs: self.epochs,
            seed,
            windows: self.windows,
            unbiased_std: !self.population_std,
            holdout_fraction: self.holdout_fraction,
        }
    }
}

/// What a trained policy records about its inputs (`policy.json`'s `meta`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PolicyMeta {
    pub representation: ReprSpec,
    /// The encoder's identity (configuration, weight hashes) at training time.
    pub identity: serde_json::Value,
    pub dataset: PathBuf,
    pub stride: usize,
}

#[derive(Serialize)]
pub struct TrainReport {
    pub policy: PathBuf,
    pub representation: String,
    pub repr_dim: usize,
    pub algo: &'static str,
    pub samples: usize,
    /// Epochs (BC) or gradient steps (IQL) done.
    pub trained: usize,
    /// Final loss (BC: MSE; IQL: [value, Q, actor]).
    pub final_loss: serde_json::Value,
    pub frames_encoded: usize,
    pub wall_seconds: f64,
}

fn bar(len: u64, what: &str) -> ProgressBar {
    let style = format!("{what} [{{bar:30}}] {{pos}}/{{len}} {{msg}}, {{elapsed}}, eta {{eta}}");
    ProgressBar::new(len).with_style(ProgressStyle::with_template(&style).expect("valid template"))
}

/// Trains one policy on the dataset seen through `built` (the representation `spec`
/// describes) into `out`, resuming an interrupted run there.
pub fn train_policy(dataset: &Path, spec: &ReprSpec, built: &Built, stride: usize, algo: &Algo, out: &Path, cache: &Path, device: &Device) -> Result<TrainReport> {
    let started = Instant::now();
    let repr = built.representation();
    let progress = bar(0, "representations");
    let episodes = match algo {
        Algo::Bc(_) => Episodes::Successes,
        Algo::Iql(_) => Episodes::All,
    };
    let (trajectories, used) = dataset_trajectories(dataset, &repr, stride, episodes, cache, |done, total| {
        progress.set_length(total as u64);
        progress.set_position(done as u64);
    })?;
    progress.finish_and_clear();
    if used.frames_encoded > 0 {
        tracing::info!(frames = used.frames_encoded, cache = ?used.dir, "encoded dataset frames");
    }
    let meta = serde_json::to_value(PolicyMeta { representation: spec.clone(), identity: repr.identity(), dataset: dataset.to_owned(), stride })?;
    let checkpoint = out.join("train");
    let (samples, trained, final_loss) = match algo {
        Algo::Bc(config) => {
            let samples = bc_samples(&trajectories, config.horizon, config.windows)?;
            let epochs = bar(config.epochs as u64, "train-bc");
            epochs.set_message(format!("epochs ({} samples)", samples.len()));
            let (policy, done) = train_bc(&samples, config, meta, Some(&checkpoint), device, |r| {
                epochs.set_position(r.epoch as u64);
                let held = r.holdout_loss.map_or(String::new(), |l| format!(", held out {l:.5}"));
                epochs.set_message(format!("epochs ({} samples), loss {:.5}{held}", samples.len(), r.loss));
            })?;
            epochs.finish_and_clear();
            policy.save(out)?;
            let curve = |losses: &[f32]| losses.iter().map(|&l| l as f64).collect::<Vec<f64>>();
            let (train, held) = (curve(&done.losses), curve(&done.holdout_losses));
            let curves: Vec<(&str, &[f64])> = if held.is_empty() { vec![("training", &train)] } else { vec![("training", &train), ("held-out windows", &held)] };
            curves_plot("BC loss (MSE)", &curves, "epochs").save(out.join("loss.png")).context("writing loss.png and loss.svg")?;
            (samples.len(), done.epochs_done, serde_json::json!(done.losses.last()))
        }
        Algo::Iql(config) => {
            let data = iql_transitions(&trajectories, config.horizon)?;
            let steps = bar(config.steps as u64, "train-iql");
            steps.set_message(format!("steps ({} transitions)", data.len()));
            let (policy, done) = train_iql(&data, config, meta, Some(&checkpoint), device, |p| {
                steps.set_position(p.steps_done as u64);
                if let Some([v, q, a]) = p.losses.last() {
                    steps.set_message(format!("steps ({} transitions), losses V {v:.4} Q {q:.4} actor {a:.2}", data.len()));
                }
            })?;
            steps.finish_and_clear();
            policy.save(out)?;
            let curve: Vec<f64> = done.losses.iter().map(|l| l[1] as f64).collect();
            line_plot("IQL Q loss", &curve, "blocks of steps").save(out.join("loss.png")).context("writing loss.png and loss.svg")?;
            (data.len(), done.steps_done, serde_json::json!(done.losses.last()))
        }
    };
    Ok(TrainReport {
        policy: out.to_owned(),
        representation: repr.name(),
        repr_dim: repr.dim(),
        algo: algo.name(),
        samples,
        trained,
        final_loss,
        frames_encoded: used.frames_encoded,
        wall_seconds: started.elapsed().as_secs_f64(),
    })
}

fn train(common: &TrainCommon, algo: &Algo, device: &Device) -> Result<TrainReport> {
    let spec = ReprSpec::new(&common.repr, &common.encoder, &common.baselines)?;
    let built = spec.build(device)?;
    let report = train_policy(&common.dataset, &spec, &built, common.chunk.stride, algo, &common.out, &common.cache, device)?;
    if common.json {
        outln!("{}", serde_json::to_string_pretty(&report)?)?;
    } else {
        outln!(
            "{}: {} on joints + {} ({} floats), {} samples, {} {}, final loss {}, {:.0} s",
            report.policy.display(),
            report.algo,
            report.representation,
            report.repr_dim,
            report.samples,
            report.trained,
            if matches!(algo, Algo::Bc(_)) { "epochs" } else { "steps" },
            report.final_loss,
            report.wall_seconds
        )?;
    }
    Ok(report)
}

pub fn run_train_bc(args: &TrainBcArgs, device: &Device) -> Result<()> {
    train(&args.common, &Algo::Bc(args.bc.config(args.common.chunk.horizon, args.common.seed)), device).map(|_| ())
}

pub fn run_train_iql(args: &TrainIqlArgs, device: &Device) -> Result<()> {
    train(&args.common, &Algo::Iql(args.iql.config(args.common.chunk.horizon, args.common.seed)), device).map(|_| ())
}

#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    /// Policy folder (made by `asolv train-bc` or `asolv train-iql`).
    #[arg(long, default_value = "out/policy")]
    pub policy: PathBuf,
    #[command(flatten)]
    pub rollout: RolloutArgs,
    /// Write a GIF of the first rollout (with slot masks for A-SOLV) here.
    #[arg(long)]
    pub gif: Option<PathBuf>,
    /// Write the evaluation JSON here (always printed with --json).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

/// Where and how policies are rolled out.
#[derive(Args, Debug, Clone)]
pub struct RolloutArgs {
    #[arg(long, default_value = "asolv")]
    pub scene: String,
    /// Rollouts (per agent), each from its own random initial state (seeds first-seed,
    /// first-seed + 1, ...; paper: 100).
    #[arg(long, default_value_t = 100)]
    pub rollouts: usize,
    /// Seeds of the initial states (kept apart from collection seeds, which are drawn from the
    /// collection's own generator).
    #[arg(long, default_value_t = 1_000_000)]
    pub first_seed: u64,
    /// Start from TOTO's fixed evaluation states (`init_positions.pickle`) instead of seeds.
    #[arg(long)]
    pub init_positions: Option<PathBuf>,
    /// Threads stepping the environments (default: all cores).
    #[arg(long)]
    pub workers: Option<usize>,
}

impl RolloutArgs {
    /// The starts: seeds from `first_seed`, or the first states of TOTO's
    /// `init_positions.pickle`.
    pub fn starts(&self) -> Result<Vec<Start>> {
        if self.rollouts == 0 {
            bail!("--rollouts must be at least 1");
        }
        match &self.init_positions {
            None => Ok(Start::from_seeds(self.first_seed, self.rollouts)),
            Some(path) => {
                let states = asolv_data::toto::load_init_positions(path)?;
                if states.len() < self.rollouts {
                    bail!("{} holds {} initial states, {} rollouts asked for", path.display(), states.len(), self.rollouts);
                }
                Ok(states.into_iter().take(self.rollouts).map(|s| Start { seed: None, initial_state: s }).collect())
            }
        }
    }
}

#[derive(Serialize)]
pub struct EvalReport {
    pub policy: PathBuf,
    pub representation: String,
    pub mujoco: &'static str,
    pub success_rate: f64,
    pub mean_reward: f64,
    pub rollouts: Vec<RolloutResult>,
    pub gif: Option<PathBuf>,
    pub wall_seconds: f64,
}

/// Loads a policy and rebuilds the representation it was trained on, refusing an encoder
/// whose identity (configuration, weights) differs from the recorded one.
pub fn load_policy(dir: &Path, device: &Device) -> Result<(Box<dyn Policy>, PolicyMeta, Built)> {
    let policy = asolv_policy::load_policy(dir, device)?;
    let meta: PolicyMeta = serde_json::from_value(policy.meta().clone()).with_context(|| format!("{}: no representation recorded", dir.display()))?;
    let built = meta.representation.build(device)?;
    let identity = built.representation().identity();
    if identity != meta.identity {
        bail!("{}: the representation rebuilt now differs from the one the policy was trained on\n  now:     {identity}\n  trained: {}", dir.display(), meta.identity);
    }
    Ok((policy, meta, built))
}

/// Rolls a policy out from `starts` with a progress bar.
pub fn evaluate_policy(policy: &dyn Policy, built: &Built, rollout: &RolloutArgs, starts: &[Start], record_first: bool) -> Result<Evaluation> {
    let workers = rollout.workers.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let progress = bar(0, "eval");
    progress.set_message(format!("policy queries ({} rollouts)", starts.len()));
    let config = EvalConfig { workers, record_first };
    let evaluation = evaluate(policy, &built.representation(), &Scene::parse(&rollout.scene)?, starts, &config, |round, rounds| {
        progress.set_length(rounds as u64);
        progress.set_position(round as u64);
    })?;
    progress.finish_and_clear();
    Ok(evaluation)
}

pub fn run_eval(args: &EvalArgs, device: &Device) -> Result<EvalReport> {
    let started = Instant::now();
    let (policy, _, built) = load_policy(&args.policy, device)?;
    let evaluation = evaluate_policy(policy.as_ref(), &built, &args.rollout, &args.rollout.starts()?, args.gif.is_some())?;
    if let Some(path) = &args.gif {
        write_gif(path, &evaluation)?;
    }
    let report = EvalReport {
        policy: args.policy.clone(),
        representation: built.representation().name(),
        mujoco: asolv_sim::mujoco_version(),
        success_rate: evaluation.success_rate(),
        mean_reward: evaluation.mean_reward(),
        rollouts: evaluation.rollouts,
        gif: args.gif.clone(),
        wall_seconds: started.elapsed().as_secs_f64(),
    };
    let text = serde_json::to_string_pretty(&report)?;
    if let Some(out) = &args.out {
        asolv_formats::write_atomic(out, text.as_bytes())?;
    }
    if args.json {
        outln!("{text}")?;
    } else {
        outln!(
            "{} on joints + {}: success rate {:.2}, mean final reward {:.1} over {} rollouts ({:.0} s)",
            report.policy.display(),
            report.representation,
            report.success_rate,
            report.mean_reward,
            report.rollouts.len(),
            report.wall_seconds
        )?;
    }
    Ok(report)
}

/// The first rollout's frames at its policy queries (every H steps), 10 frames a second.
pub fn write_gif(path: &Path, evaluation: &Evaluation) -> Result<()> {
    use image::codecs::gif::{GifEncoder, Repeat};
    use image::{Delay, Frame};
    if let Some(dir) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let tmp = path.with_extension("gif.tmp");
    let file = std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let mut gif = GifEncoder::new_with_speed(std::io::BufWriter::new(file), 10);
    gif.set_repeat(Repeat::Infinite)?;
    for f in &evaluation.first_frames {
        let rgba = image::DynamicImage::ImageRgb8(f.clone()).into_rgba8();
        gif.encode_frame(Frame::from_parts(rgba, 0, 0, Delay::from_numer_denom_ms(100, 1)))?;
    }
    drop(gif);
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
