//! `asolv bench-table`: the paper's protocol. For each encoder row, A agents (BC policies with
//! seeds s, s+1, ...) are trained on the same dataset and each is evaluated on the same M
//! rollouts; the table gives success rate and reward as mean +- std over agents. Every agent's
//! policy and evaluation are kept under `OUT/agents/ROW/seed_S/`, so a killed run resumes where
//! it stopped. Reports: `table.md`, `table.csv`, `report.json`, `success_rate.png` and
//! `reward.png` (each with an SVG beside it), and for the first slot-encoder row `rollout.gif`
//! and `masks.png`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use asolv_encoders::burn::tensor::Device;
use asolv_encoders::masks::PALETTE;
use asolv_eval::plot::bar_plot;
use asolv_eval::table::{AgentResult, Row, csv, markdown};
use clap::Args;
use serde::Serialize;

use super::encoder_args::{BaselineArgs, EncoderArgs, ReprSpec, baseline_names};
use asolv_encoders::Baseline;
use asolv_encoders::global;
use super::policy::{Algo, BcArgs, ChunkArgs, IqlArgs, RolloutArgs, evaluate_policy, train_policy, write_gif};

#[derive(Args, Debug, Clone)]
pub struct BenchTableArgs {
    /// Dataset folder (made by `asolv collect`).
    #[arg(long, default_value = "out/dataset")]
    pub dataset: PathBuf,
    /// Comma-separated rows: joints, privileged, asolv-kK (K = 4/6/8), asolv-kK-what (what
    /// vectors only), backbone-global (the asolv rows' backbone without slots, its tokens
    /// averaged), and the baselines resnet50, moco, byol, clip, dinov2 (or "baselines" for all
    /// five); the asolv and backbone-global rows share the encoder options below, the baselines
    /// --baseline-weights.
    #[arg(long, default_value = "joints,asolv-k4")]
    pub rows: String,
    #[command(flatten)]
    pub encoder: EncoderArgs,
    #[command(flatten)]
    pub baselines: BaselineArgs,
    /// Train and evaluate baseline rows given no --baseline-weights on randomly initialised
    /// networks (for tests: such figures mean nothing). Without it those rows are reported as
    /// "weights needed", with no figures.
    #[arg(long)]
    pub random_baselines: bool,
    /// Policy learning: bc (TOTO's behaviour cloning) or iql (implicit Q-learning).
    #[arg(long, default_value = "bc")]
    pub algo: String,
    #[command(flatten)]
    pub chunk: ChunkArgs,
    #[command(flatten)]
    pub bc: BcArgs,
    #[command(flatten)]
    pub iql: IqlArgs,
    /// Agents per row (paper: 5), with seeds first-agent-seed, +1, ...
    #[arg(long, default_value_t = 5)]
    pub agents: usize,
    #[arg(long, default_value_t = 0)]
    pub first_agent_seed: u64,
    #[command(flatten)]
    pub rollout: RolloutArgs,
    #[arg(long, default_value = "out/cache")]
    pub cache: PathBuf,
    /// Report folder.
    #[arg(long, default_value = "out/table")]
    pub out: PathBuf,
    /// Print report.json instead of the Markdown table.
    #[arg(long)]
    pub json: bool,
}

/// A row as asked for: its label and representation.
fn parse_rows(rows: &str, encoder: &EncoderArgs, baselines: &BaselineArgs) -> Result<Vec<(String, ReprSpec)>> {
    let mut out = Vec::new();
    let names: Vec<&str> = rows
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .flat_map(|name| if name == "baselines" { Baseline::ALL.map(Baseline::name).to_vec() } else { vec![name] })
        .collect();
    // A weight file for a baseline that is not a row is a mistake, found before any training.
    for (kind, path) in baselines.files()? {
        if !names.iter().any(|n| Baseline::parse(n) == Some(kind)) {
            bail!("--baseline-weights gives {} for {}, which is not in --rows {rows:?}", path.display(), kind.name());
        }
    }
    for name in names {
        let spec = match name {
            "joints" | "privileged" | global::NAME => ReprSpec::new(name, encoder, baselines)?,
            _ if Baseline::parse(name).is_some() => ReprSpec::new(name, encoder, baselines)?,
            _ => {
                let rest = name.strip_prefix("asolv-k").with_context(|| {
                    format!("unknown row {name:?}: joints, privileged, asolv-kK, asolv-kK-what, {}, baselines, {}", global::NAME, baseline_names())
                })?;
                let (k, what_only) = match rest.strip_suffix("-what") {
                    Some(k) => (k, true),
                    None => (rest, false),
                };
                let k: usize = k.parse().with_context(|| format!("row {name:?}: K is not a number"))?;
                ReprSpec::new("asolv", &EncoderArgs { slots: k, what_only, ..encoder.clone() }, baselines)?
            }
        };
        out.push((name.to_string(), spec));
    }
    if out.is_empty() {
        bail!("no rows in --rows {rows:?}");
    }
    Ok(out)
}

#[derive(Serialize)]
pub struct TableReport {
    pub rows: Vec<Row>,
    /// Each row's encoder identity: configuration and weight hashes, or `random_init`.
    pub weights: serde_json::Map<String, serde_json::Value>,
    pub wall_seconds: f64,
    pub mujoco: &'static str,
    pub dataset: PathBuf,
    pub settings: serde_json::Value,
    /// Initial-state seeds of the rollouts (null entries: TOTO's fixed states).
    pub rollout_seeds: Vec<Option<u64>>,
}

pub fn run(args: &BenchTableArgs, device: &Device) -> Result<()> {
    let report = run_quiet(args, device)?;
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&report)?)?;
    } else {
        out!("{}", markdown(&report.rows))?;
        outln!("reports in {} ({:.0} s)", args.out.display(), report.wall_seconds)?;
    }
    Ok(())
}

/// Runs the protocol and writes the reports, printing nothing.
pub fn run_quiet(args: &BenchTableArgs, device: &Device) -> Result<TableReport> {
    let started = Instant::now();
    let rows = parse_rows(&args.rows, &args.encoder, &args.baselines)?;
    if args.agents == 0 {
        bail!("--agents must be at least 1");
    }
    let algo = |seed: u64| match args.algo.as_str() {
        "bc" => Ok(Algo::Bc(args.bc.config(args.chunk.horizon, seed))),
        "iql" => Ok(Algo::Iql(args.iql.config(args.chunk.horizon, seed))),
        other => bail!("unknown --algo {other:?}: bc or iql"),
    };
    algo(0)?;
    let starts = args.rollout.starts()?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let mut table = Vec::new();
    let mut weights = serde_json::Map::new();
    let mut recorded_video = false;
    for (label, spec) in &rows {
        if let Some(b) = spec.baseline.as_ref().filter(|b| b.weights.is_none() && !args.random_baselines) {
            let why = format!("weights needed: --baseline-weights {}=FILE ({})", b.kind.name(), b.kind.weights());
            tracing::warn!(row = %label, "{why}; no agents trained (--random-baselines for random-init figures)");
            table.push(Row::not_run(b.kind.name().into(), b.kind.dim(), why));
            continue;
        }
        let built = spec.build(device)?;
        let repr = built.representation();
        weights.insert(label.clone(), repr.identity());
        let mut agents = Vec::new();
        for a in 0..args.agents {
            let seed = args.first_agent_seed + a as u64;
            let dir = args.out.join("agents").join(label).join(format!("seed_{seed}"));
            let eval_path = dir.join("eval.json");
            // The first rollouts this run makes of a row that reads frames record the video; a
            // finished agent is not rolled out again for it (its weights may be gone).
            let saved = read_eval(&eval_path)?;
            let record = !recorded_video && repr.needs_frames() && saved.is_none();
            tracing::info!(row = %label, seed, "agent");
            let train = if dir.join("policy.json").is_file() {
                check_trained_as(&dir, &algo(seed)?)?;
                None
            } else {
                Some(train_policy(&args.dataset, spec, &built, args.chunk.stride, &algo(seed)?, &dir, &args.cache, device)?)
            };
            let result = match saved {
                Some(r) => r,
                None => {
                    let eval_started = Instant::now();
                    let policy = asolv_policy::load_policy(&dir, device)?;
                    let evaluation = evaluate_policy(policy.as_ref(), &built, &args.rollout, &starts, record)?;
                    if record {
                        write_gif(&args.out.join("rollout.gif"), &evaluation)?;
                        if let Some(first) = evaluation.first_frames.first() {
                            first.save(args.out.join("masks.png")).context("writing masks.png")?;
                        }
                    }
                    let r = SavedEval {
                        success_rate: evaluation.success_rate(),
                        mean_reward: evaluation.mean_reward(),
                        eval_seconds: eval_started.elapsed().as_secs_f64(),
                        train_seconds: train.as_ref().map_or(0.0, |t| t.wall_seconds),
                        rollouts: evaluation.rollouts,
                    };
                    asolv_formats::write_atomic(&eval_path, serde_json::to_string_pretty(&r)?.as_bytes())?;
                    r
                }
            };
            recorded_video |= record;
            agents.push(AgentResult { seed, success_rate: result.success_rate, mean_reward: result.mean_reward, train_seconds: result.train_seconds, eval_seconds: result.eval_seconds });
        }
        table.push(Row::new(repr.name(), repr.dim(), starts.len(), agents));
    }
    let report = TableReport {
        rows: table,
        weights,
        wall_seconds: started.elapsed().as_secs_f64(),
        mujoco: asolv_sim::mujoco_version(),
        dataset: args.dataset.clone(),
        settings: serde_json::json!({
            "agents": args.agents, "first_agent_seed": args.first_agent_seed, "rollouts": args.rollout.rollouts,
            "first_seed": args.rollout.first_seed, "init_positions": args.rollout.init_positions, "scene": args.rollout.scene,
            "algo": args.algo, "stride": args.chunk.stride, "horizon": args.chunk.horizon,
            "training": match algo(args.first_agent_seed)? { Algo::Bc(c) => serde_json::to_value(c)?, Algo::Iql(c) => serde_json::to_value(c)? },
        }),
        rollout_seeds: starts.iter().map(|s| s.seed).collect(),
    };
    write_reports(&args.out, &report)?;
    Ok(report)
}

/// Refuses an agent folder whose policy was trained with other settings than `algo` (another
/// run's, or from before a default changed): its figures would not be this table's.
fn check_trained_as(dir: &Path, algo: &Algo) -> Result<()> {
    let path = dir.join("policy.json");
    let file: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path)?).with_context(|| format!("{}: not a policy file", path.display()))?;
    let config = file.get("config").cloned().with_context(|| format!("{}: no \"config\"", path.display()))?;
    let not_ours = || format!("{}: not a {} policy's settings", path.display(), algo.name());
    let (saved, wanted) = match algo {
        Algo::Bc(c) => (serde_json::to_value(serde_json::from_value::<asolv_policy::BcConfig>(config).with_context(not_ours)?)?, serde_json::to_value(c)?),
        Algo::Iql(c) => (serde_json::to_value(serde_json::from_value::<asolv_policy::IqlConfig>(config).with_context(not_ours)?)?, serde_json::to_value(c)?),
    };
    if saved != wanted {
        bail!("{} was trained with other settings ({saved}) than this run asks for ({wanted}); use another --out, or the settings it was trained with", path.display());
    }
    Ok(())
}

/// An agent's evaluation as stored in its folder.
#[derive(Serialize, serde::Deserialize)]
struct SavedEval {
    success_rate: f64,
    mean_reward: f64,
    train_seconds: f64,
    eval_seconds: f64,
    rollouts: Vec<asolv_eval::RolloutResult>,
}

fn read_eval(path: &Path) -> Result<Option<SavedEval>> {
    if !path.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(path)?;
    Ok(Some(serde_json::from_str(&text).with_context(|| format!("{}: not an evaluation", path.display()))?))
}

pub fn write_reports(out: &Path, report: &TableReport) -> Result<()> {
    let rows = &report.rows;
    let mut md = format!("# A-SOLV evaluation table\n\n{}\n", markdown(rows));
    md += &format!(
        "\nSuccess: final reward > 0. Mean ± std over agents (population std); each agent is evaluated on the same {} rollouts. \
         MuJoCo {}; dataset `{}`; wall time {:.0} s.\n\n## Weights\n\n",
        rows.iter().find(|r| r.not_run.is_none()).map_or(0, |r| r.rollouts),
        report.mujoco,
        report.dataset.display(),
        report.wall_seconds
    );
    for (row, identity) in &report.weights {
        md += &format!("- `{row}`: `{}`\n", identity.get("weights").unwrap_or(identity));
    }
    md += "\n## Per agent\n\n| Encoder | Seed | Success rate | Reward | Train s | Eval s |\n|---|---:|---:|---:|---:|---:|\n";
    for r in rows {
        for a in &r.per_agent {
            md += &format!("| {} | {} | {:.2} | {:.1} | {:.0} | {:.0} |\n", r.encoder, a.seed, a.success_rate, a.mean_reward, a.train_seconds, a.eval_seconds);
        }
    }
    asolv_formats::write_atomic(&out.join("table.md"), md.as_bytes())?;
    asolv_formats::write_atomic(&out.join("table.csv"), csv(rows).as_bytes())?;
    asolv_formats::write_atomic(&out.join("report.json"), serde_json::to_string_pretty(report)?.as_bytes())?;
    let rows: Vec<Row> = rows.iter().filter(|r| r.not_run.is_none()).cloned().collect();
    if rows.is_empty() {
        return Ok(());
    }
    let labels: Vec<String> = rows.iter().map(|r| r.encoder.clone()).collect();
    let pct = |f: &dyn Fn(&Row) -> f64| rows.iter().map(|r| 100.0 * f(r)).collect::<Vec<_>>();
    bar_plot("Success rate (%)", &labels, &pct(&|r| r.success_rate_mean), &pct(&|r| r.success_rate_std), 100.0, &PALETTE)
        .save(out.join("success_rate.png"))
        .context("writing success_rate.png and .svg")?;
    let rewards: Vec<f64> = rows.iter().map(|r| r.reward_mean).collect();
    let reward_std: Vec<f64> = rows.iter().map(|r| r.reward_std).collect();
    bar_plot("Final reward", &labels, &rewards, &reward_std, 100.0, &PALETTE).save(out.join("reward.png")).context("writing reward.png and .svg")?;
    Ok(())
}
