//! `asolv`: object-centric action-enhanced representations for robot visuo-motor policies.

/// `println!` and `print!` that return a failed write as a [`StdoutError`] instead of
/// panicking: `asolv ... --json | head` closes the pipe, and the command then ends quietly.
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*).map_err($crate::StdoutError)
    }};
}

macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        write!(std::io::stdout().lock(), $($arg)*).map_err($crate::StdoutError)
    }};
}

mod commands;
#[cfg(test)]
mod doc_commands;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "asolv", version, about = "A-SOLV: object-centric visual state for robot policies")]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// How the encoders' matrix products are computed: f32, or bf16 (inputs rounded to bf16,
    /// f32 sums, about 3 significant digits: faster on AMX and on AVX-512 BF16; slower than f32
    /// on CPUs with neither).
    #[arg(long, global = true, default_value = "f32", value_parser = str::parse::<asolv_encoders::Matmul>)]
    matmul: asolv_encoders::Matmul,
    /// Where the tensors are computed: cpu (asolv's kernels), or cuda / vulkan in a build with
    /// that feature (docs/gpu.md). Checked by a small computation before the command starts.
    #[arg(long, global = true, default_value = "cpu", value_parser = str::parse::<asolv_encoders::Compute>)]
    device: asolv_encoders::Compute,
}

#[derive(Subcommand)]
enum Command {
    /// Encode images (PNG/JPEG files or folders) into A-SOLV representations (.npy + JSON sidecar).
    Encode(commands::encode::EncodeArgs),
    /// List the encoders (A-SOLV variants and the Table I baselines): dimension and weight file.
    Encoders(commands::encoders::EncodersArgs),
    /// The main job: collect, encode, train BC agents, evaluate, and write the report (small counts).
    Demo(commands::demo::DemoArgs),
    /// Record scripted-expert demonstrations until N successes and M failures are kept.
    Collect(commands::collect::CollectArgs),
    /// Export a dataset folder as a TOTO-format pickle (list of dicts of NumPy arrays).
    ExportToto(commands::collect::ExportArgs),
    /// Evaluate the scripted expert over random initial states.
    Expert(commands::collect::ExpertArgs),
    /// Check a scene against the figures measured on TOTO's original.
    SimCheck(commands::render::SimCheckArgs),
    /// Replay recorded action sequences with TOTO's reset and step semantics (joints, rewards, frames).
    Replay(commands::replay::ReplayArgs),
    /// Render the pouring task's camera for a seed (PNG), optionally with object ids.
    Render(commands::render::RenderArgs),
    /// Train TOTO's behaviour cloning on [joints, representation] from a dataset folder.
    TrainBc(commands::policy::TrainBcArgs),
    /// Train implicit Q-learning (d3rlpy's defaults) on all trajectories of a dataset folder.
    TrainIql(commands::policy::TrainIqlArgs),
    /// Roll a trained policy out from random (or TOTO's fixed) initial states.
    Eval(commands::policy::EvalArgs),
    /// The paper's protocol: A agents per encoder row x M rollouts -> table, JSON, CSV, plots.
    BenchTable(commands::table::BenchTableArgs),
    /// Segmentation quality of the slot masks on held-out sim frames (FG-ARI, mIoU).
    EvalSeg(commands::seg::EvalSegArgs),
    /// Pretrain the stand-in for DINOv2 on expert rollouts (chromaticity, flow, travel, depth).
    TrainBackbone(commands::train_backbone::TrainBackboneArgs),
    /// Train SOLV's slot model on videos (frame folders, a dataset, or expert rollouts).
    TrainSlots(commands::train_slots::TrainSlotsArgs),
    /// Train a self-supervised baseline (BYOL on a ResNet-18) on expert rollouts' frames.
    TrainBaseline(commands::train_baseline::TrainBaselineArgs),
    /// Benchmark the encoder (frames/s), beside PyTorch where it is installed.
    Bench(commands::bench::BenchArgs),
    /// Benchmark the simulator (env steps/s, ms per frame), beside MuJoCo's Python bindings.
    BenchSim(commands::bench_sim::BenchSimArgs),
    /// Check this build on --device against the original implementations' outputs (fixtures).
    Conformance(commands::conformance::ConformanceArgs),
}

/// Every layer allocates and frees tensors of megabytes, a training step's decoder activations
/// hundreds. glibc serves blocks above its mmap threshold (128 KiB at first, 32 MiB at most)
/// with their own mappings and unmaps them on free, so the next layer pays page faults and the
/// zeroing of fresh pages: under perf, a fifth of a ViT forward's CPU time and a third of a slot
/// training step's (29 s -> 16.5 s once gone). Serving every block from the heap, and never
/// trimming it, reuses freed memory instead, the way a caching allocator does: the process
/// keeps its peak footprint until it exits.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn keep_freed_memory() {
    // SAFETY: mallopt only changes allocator parameters; it is called before any thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn keep_freed_memory() {}

/// A write to standard output that failed. Kept apart from other I/O errors so that only a
/// closed standard output (not, say, a dead subprocess's pipe) ends a command quietly.
#[derive(Debug)]
struct StdoutError(std::io::Error);

impl std::fmt::Display for StdoutError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "writing to standard output: {}", self.0)
    }
}

impl std::error::Error for StdoutError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        Some(&self.0)
    }
}

fn run(command: Command, device: &asolv_encoders::burn::tensor::Device) -> anyhow::Result<()> {
    match command {
        Command::Encode(args) => commands::encode::run(&args, device).map(|_| ()),
        Command::Encoders(args) => commands::encoders::run(&args),
        Command::Demo(args) => commands::demo::run(&args, device),
        Command::Bench(args) => commands::bench::run(&args, device),
        Command::BenchSim(args) => commands::bench_sim::run(&args),
        Command::Conformance(args) => commands::conformance::run(&args, device),
        Command::Replay(args) => commands::replay::run(&args),
        Command::Render(args) => commands::render::run(&args),
        Command::SimCheck(args) => commands::render::run_sim_check(&args),
        Command::Collect(args) => commands::collect::run(&args),
        Command::ExportToto(args) => commands::collect::run_export(&args),
        Command::TrainBc(args) => commands::policy::run_train_bc(&args, device),
        Command::TrainIql(args) => commands::policy::run_train_iql(&args, device),
        Command::Eval(args) => commands::policy::run_eval(&args, device).map(|_| ()),
        Command::BenchTable(args) => commands::table::run(&args, device),
        Command::EvalSeg(args) => commands::seg::run(&args, device),
        Command::TrainBackbone(args) => commands::train_backbone::run(&args, device),
        Command::TrainBaseline(args) => commands::train_baseline::run(&args, device),
        Command::TrainSlots(args) => commands::train_slots::run(&args, device),
        Command::Expert(args) => commands::collect::run_expert(&args),
    }
}

fn main() -> std::process::ExitCode {
    keep_freed_memory();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    asolv_encoders::set_matmul(cli.matmul);
    if cli.matmul == asolv_encoders::Matmul::Bf16 && !asolv_encoders::bf16_hardware() {
        // Measured on an Ice Lake Xeon: the ViTs 2.2-2.4x slower than in f32.
        tracing::warn!("this CPU has neither AMX nor AVX-512 BF16: --matmul bf16 rounds the inputs and multiplies on FMAs, slower than f32");
    }
    if cli.matmul == asolv_encoders::Matmul::Bf16 && cli.device != asolv_encoders::Compute::Cpu {
        tracing::warn!("--matmul bf16 chooses the CPU kernels' products; on --device {} burn's own f32 kernels run", cli.device);
    }
    let result = asolv_encoders::device::open(cli.device).map_err(anyhow::Error::from).and_then(|device| run(cli.command, &device));
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        // The reader stopped reading (`| head`): the work is done and nobody wants the rest.
        Err(e) if e.downcast_ref::<StdoutError>().is_some_and(|StdoutError(io)| io.kind() == std::io::ErrorKind::BrokenPipe) => {
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
