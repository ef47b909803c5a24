//! `asolv bench`: frames/s of the backbone, of the whole A-SOLV encoder, of the Table I
//! baselines, and of a SOLV slot-model training step, beside the same models in PyTorch
//! (scripts/bench_pytorch.py) run in the same invocation where PyTorch is importable.
//! A benchmark, not a test: it asserts nothing.

use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use asolv_encoders::burn::optim::{GradientsParams, ModuleOptimizer};
use asolv_encoders::training::adam::adam;
use asolv_encoders::burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use asolv_encoders::dinov2::{DinoV2, DinoV2Config};
use asolv_encoders::head::HeadConfig;
use asolv_encoders::slots::SlotConfig;
use asolv_encoders::slots::solv::{MergeMode, Solv, reconstruction_loss};
use asolv_encoders::training::schedule::clip_global_norm;
use asolv_encoders::weights::ParamLoader;
use asolv_encoders::{AsolvConfig, AsolvEncoder, Baseline, BaselineEncoder, Compute, Matmul};
use clap::Args;
use rand::seq::index::sample;
use rand::{Rng, SeedableRng};
use serde::Serialize;

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Timed runs per configuration (the median is reported).
    #[arg(long, default_value_t = 5)]
    pub runs: usize,
    /// Untimed warm-up runs per configuration.
    #[arg(long, default_value_t = 1)]
    pub warmup: usize,
    /// Only configurations whose name contains this text.
    #[arg(long)]
    pub only: Option<String>,
    /// Python interpreter for the PyTorch side.
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// The PyTorch script (default: scripts/bench_pytorch.py of the source tree).
    #[arg(long)]
    pub pytorch_script: Option<PathBuf>,
    /// Skip the PyTorch side.
    #[arg(long)]
    pub no_pytorch: bool,
    /// The machine's peak GFLOP/s for the products' precision (cores x GHz x FLOPs per cycle per
    /// core: 64 in f32 with two AVX-512 FMA units, 32 with two AVX2 ones), for a fraction-of-peak
    /// column. asolv does not guess it: a VM's CPU rarely says its clock or its FMA units. On a
    /// GPU, its f32 peak (an H100 SXM: 67 000 on its FP32 units, 495 000 as TF32 on tensor cores).
    #[arg(long)]
    pub peak_gflops: Option<f64>,
    /// Print the results as JSON.
    #[arg(long)]
    pub json: bool,
}

/// One benchmarked configuration; the PyTorch script reads the same fields.
#[derive(Debug, Clone, Serialize)]
pub struct BenchConfig {
    pub name: String,
    /// "backbone" (DINOv2 forward), "encoder" (DINOv2 -> slots -> merge -> what/where; backbone
    /// "default": asolv's embedded default, its trained weights),
    /// "baseline" (a Table I encoder, named by `backbone`) or "train-step" (one optimizer step
    /// of SOLV's slot model on `backbone` features: `batch` windows of 5 frames).
    pub model: &'static str,
    pub backbone: &'static str,
    pub height: usize,
    pub width: usize,
    pub batch: usize,
    /// "f32", or "bf16" when asolv runs with `--matmul bf16` on the CPU (not for the training
    /// step): PyTorch then runs under bf16 autocast.
    pub precision: &'static str,
    /// `--device`: "cpu", "cuda" or "vulkan". PyTorch runs on the same device ("vulkan": not
    /// at all).
    pub device: &'static str,
}

#[derive(Debug, Serialize)]
pub struct BenchRow {
    pub name: String,
    pub asolv_seconds: f64,
    pub asolv_frames_per_second: f64,
    pub pytorch_seconds: Option<f64>,
    /// PyTorch time / asolv time: above 1 means asolv is faster.
    pub speed_ratio: Option<f64>,
    /// Floating-point operations of one run's matrix products (2 m n k each), on the backbone and
    /// baseline rows, whose products all run in asolv's kernels (`matmul_flops`); the slot
    /// model's small products and the training step run in burn and are not counted. On a GPU,
    /// where asolv's kernels do not run, the backbone rows' count worked out from the
    /// architecture (`DinoV2Config::forward_flops`), the others none.
    pub flops: Option<u64>,
    pub asolv_gflops_per_second: Option<f64>,
    /// GFLOP/s over `--peak-gflops`.
    pub fraction_of_peak: Option<f64>,
    /// How asolv computed its matrix products (`--matmul`, or the GPU backend).
    pub matmul: &'static str,
    /// With `--matmul bf16`: |output - f32 output| / |f32 output| (Frobenius norms).
    pub relative_error_vs_f32: Option<f64>,
}

fn configs(compute: Compute) -> Vec<BenchConfig> {
    let c = |model, backbone, height, width, batch| BenchConfig {
        name: format!("{model} {backbone} {height}x{width} batch {batch}"),
        model,
        backbone,
        height,
        width,
        batch,
        // A training step runs burn's autodiff ops, in f32 whatever `--matmul` says, and so
        // does everything on a GPU.
        precision: if asolv_encoders::matmul_mode() == Matmul::Bf16 && model != "train-step" && compute == Compute::Cpu { "bf16" } else { "f32" },
        device: compute.name(),
    };
    if compute != Compute::Cpu {
        // The paper's sizes: the ViT-B/14 encoder at 336x504 from one frame to a dataset's
        // batch, SOLV's training step at its batch of 48 windows, and the encoder evaluation runs.
        let vitb = [1, 16, 64].into_iter().flat_map(|b| ["backbone", "encoder"].map(|model| c(model, "vitb14", 336, 504, b)));
        return vitb.chain([c("encoder", "default", 192, 256, 32), c("train-step", "vitb14", 336, 504, 48)]).collect();
    }
    // The backbone alone, the slot model alone (on random backbone features) and the whole
    // encoder, for each of the three backbone inputs.
    let vits = [("vits14", 224, 224, 8), ("vitb14", 336, 504, 1), ("vitb14", 336, 504, 8)];
    let vit_rows = vits.into_iter().flat_map(|(backbone, h, w, b)| ["backbone", "slots", "encoder"].map(|model| c(model, backbone, h, w, b)));
    vit_rows.chain([
        // The embedded default (a 2-block, 128-wide ViT/8 at 192x256 and the slot model on its
        // 24x32 tokens), at the batch evaluation encodes: the cost of every A-SOLV row here.
        c("encoder", "default", 192, 256, 32),
        c("baseline", "resnet50", 224, 224, 8),
        c("baseline", "byol", 224, 224, 8),
        c("baseline", "clip", 224, 224, 8),
        c("baseline", "dinov2", 224, 224, 8),
        c("baseline", "resnet50", 224, 224, 1),
        c("train-step", "vitb14", 336, 504, 16),
    ])
    .collect()
}

impl BenchConfig {
    /// Frames one run processes: a training step's windows hold 5 frames each.
    fn frames(&self) -> usize {
        if self.model == "train-step" { self.batch * SlotConfig::solv().window() } else { self.batch }
    }

    /// Whether `matmul_flops` counts all of a run's products (tests/flop_count.rs checks a ViT's
    /// and a ResNet's against their hand counts).
    fn flops_counted(&self) -> bool {
        matches!(self.model, "backbone" | "baseline")
    }

    /// One run's matrix-product FLOPs where asolv's kernels do not count them: the backbone's.
    fn flops_worked_out(&self) -> Option<u64> {
        let backbone = DinoV2Config::named(self.backbone).filter(|_| self.model == "backbone")?;
        Some(backbone.forward_flops(self.batch, self.height, self.width))
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Values uniform in [-2, 2), the same for a shape every run.
fn random_tensor<const D: usize>(shape: [usize; D], device: &Device) -> Tensor<D> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let v: Vec<f32> = (0..shape.iter().product()).map(|_| rng.random_range(-2.0..2.0)).collect();
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// One configuration's workload on asolv, run once per call: its output (empty for a
/// training step), to compare precisions.
type Runner = Box<dyn FnMut() -> Result<Vec<f32>>>;

fn asolv_runner(c: &BenchConfig, device: &Device) -> Result<Runner> {
    if c.model == "train-step" {
        return train_step(c, device);
    }
    let images = random_tensor([c.batch, 3, c.height, c.width], device);
    Ok(if c.model == "baseline" {
        let encoder = BaselineEncoder::random(Baseline::parse(c.backbone).context("unknown baseline")?, 0, device);
        let device = device.clone();
        Box::new(move || output(encoder.forward(images.clone())?, &device))
    } else if c.backbone == "default" {
        let encoder = AsolvEncoder::embedded_default(HeadConfig::default(), device)?;
        let device = device.clone();
        Box::new(move || output(encoder.forward(images.clone())?.representation, &device))
    } else {
        let backbone = DinoV2Config::named(c.backbone).context("unknown backbone")?;
        let device = device.clone();
        match c.model {
            "backbone" => {
                let model = DinoV2::load(&mut ParamLoader::random(0, &device), &backbone);
                Box::new(move || output(model.forward(images.clone()).patch_prenorm, &device))
            }
            model => {
                let grid = (c.height / backbone.patch_size, c.width / backbone.patch_size);
                let slots = SlotConfig::for_backbone(backbone.embed_dim, grid);
                let enc = AsolvEncoder::random(AsolvConfig { backbone, slots, head: HeadConfig::default() }, 0, &device)?;
                if model == "slots" {
                    let features = random_tensor([c.batch, grid.0 * grid.1, backbone.embed_dim], &device);
                    Box::new(move || output(enc.forward_features(features.clone())?.representation, &device))
                } else {
                    Box::new(move || output(enc.forward(images.clone())?.representation, &device))
                }
            }
        }
    })
}

/// With `--matmul bf16`, the output's error against f32: the norm of the difference over the
/// f32 output's norm, from one more run in f32.
fn error_vs_f32(run: &mut Runner, out: &[f32]) -> Result<Option<f64>> {
    let mode = asolv_encoders::matmul_mode();
    if mode == Matmul::F32 {
        return Ok(None);
    }
    asolv_encoders::set_matmul(Matmul::F32);
    let exact = run();
    asolv_encoders::set_matmul(mode);
    let exact = exact?;
    Ok(Some(asolv_encoders::conformance::relative_error(out, &exact)))
}

/// A run's output, read back on the CPU (to compare precisions). On a GPU only waited for:
/// reading it back would time the copy to the host as well.
fn output<const D: usize>(t: Tensor<D>, device: &Device) -> Result<Vec<f32>> {
    if Compute::of(device) != Compute::Cpu {
        drop(t);
        return device.sync().map(|()| Vec::new()).map_err(|e| anyhow::anyhow!("waiting for the {device:?}: {e:?}"));
    }
    t.into_data().try_into_vec::<f32>().map_err(|e| anyhow::anyhow!("reading an output: {e:?}"))
}

/// One optimizer step of SOLV's slot model as it trains on frozen backbone features: B windows
/// of 5 frames with half of each frame's tokens kept, spatial and temporal binders, the merger
/// (never skipped), the decoder over all tokens, MSE to the middle frame's features, backward,
/// gradient clipping at 1 and Adam. The features are random: the backbone is not timed.
fn train_step(c: &BenchConfig, device: &Device) -> Result<Runner> {
    let backbone = DinoV2Config::named(c.backbone).context("unknown backbone")?;
    let ad = device.clone().autodiff();
    let slots = SlotConfig::for_backbone(backbone.embed_dim, (c.height / backbone.patch_size, c.width / backbone.patch_size));
    let (b, f, n, d) = (c.batch, slots.window(), slots.tokens(), backbone.embed_dim);
    let kept = n / 2;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut random = |len: usize| -> Vec<f32> { (0..len).map(|_| rng.random_range(-1.0..1.0)).collect() };
    let features = Tensor::<3>::from_data(TensorData::new(random(b * f * kept * d), [b * f, kept, d]), &ad);
    let target = Tensor::<3>::from_data(TensorData::new(random(b * n * d), [b, n, d]), &ad);
    let mut indices = Vec::with_capacity(b * f * kept);
    for _ in 0..b * f {
        let mut frame: Vec<i64> = sample(&mut rng, n, kept).into_iter().map(|i| i as i64).collect();
        frame.sort_unstable();
        indices.extend(frame);
    }
    let indices = Tensor::<2, Int>::from_data(TensorData::new(indices, [b * f, kept]), &ad);
    let present = Tensor::<2, Bool>::from_data(TensorData::new(vec![true; b * f], [b, f]), &ad);
    let mode = MergeMode::Threshold { distance: 0.12, skip: vec![false; b] };
    let mut model = Some(Solv::load(&mut ParamLoader::random(0, &ad), &slots));
    let mut optim: ModuleOptimizer = adam();
    Ok(Box::new(move || {
        let solv = model.take().context("the model is returned by every step")?;
        let out = solv.forward(features.clone(), indices.clone(), present.clone(), &mode, None);
        let loss = reconstruction_loss(out.reconstruction, target.clone());
        let mut grads = GradientsParams::from_grads(loss.backward(), &solv);
        clip_global_norm(&solv, &mut grads, 1.0);
        model = Some(optim.step(4e-4, solv, grads));
        ad.sync().map_err(|e| anyhow::anyhow!("waiting for the step: {e:?}"))?;
        Ok(Vec::new())
    }))
}

/// The PyTorch script (scripts/bench_pytorch.py) as a server: it builds one configuration's
/// model at a time and times one run per request, so that asolv's and PyTorch's runs can
/// alternate and both see the same load on a shared machine.
struct PyTorch {
    child: Child,
    input: ChildStdin,
    output: BufReader<ChildStdout>,
}

impl PyTorch {
    /// The server, or None (with a warning) where PyTorch is not importable.
    fn start(args: &BenchArgs) -> Result<Option<Self>> {
        let has_torch = Command::new(&args.python).args(["-c", "import torch"]).output().map(|o| o.status.success()).unwrap_or(false);
        if !has_torch {
            tracing::warn!("PyTorch is not importable by {}: no ratios", args.python);
            return Ok(None);
        }
        let script = args
            .pytorch_script
            .clone()
            .unwrap_or_else(|| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../scripts/bench_pytorch.py")));
        if !script.is_file() {
            bail!("no PyTorch script at {} (--pytorch-script)", script.display());
        }
        let mut child = Command::new(&args.python)
            .arg(&script)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting {}", script.display()))?;
        let (input, output) = (child.stdin.take().context("the script's stdin")?, child.stdout.take().context("the script's stdout")?);
        Ok(Some(PyTorch { child, input, output: BufReader::new(output) }))
    }

    fn ask(&mut self, request: serde_json::Value) -> Result<serde_json::Value> {
        writeln!(self.input, "{request}").and_then(|()| self.input.flush()).context("writing to the PyTorch script")?;
        let mut line = String::new();
        if self.output.read_line(&mut line).context("reading the PyTorch script")? == 0 {
            bail!("the PyTorch script exited (its error is above)");
        }
        serde_json::from_str(&line).with_context(|| format!("the PyTorch script's reply {line:?}"))
    }

    /// Builds the configuration's model; false where its library (torchvision) is missing.
    fn load(&mut self, c: &BenchConfig) -> Result<bool> {
        let reply = self.ask(serde_json::json!({ "config": c }))?;
        reply["ready"].as_bool().context("the PyTorch script's reply to a configuration")
    }

    /// Seconds of one run of the loaded model.
    fn run(&mut self) -> Result<f64> {
        self.ask(serde_json::json!({ "run": true }))?["seconds"].as_f64().context("the PyTorch script's reply to a run")
    }
}

impl Drop for PyTorch {
    fn drop(&mut self) {
        // The script would otherwise wait for requests that never come.
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Seconds of one call of `f`, and its result.
fn timed<T>(f: impl FnOnce() -> Result<T>) -> Result<(f64, T)> {
    let t = Instant::now();
    let out = f()?;
    Ok((t.elapsed().as_secs_f64(), out))
}

pub fn run(args: &BenchArgs, device: &Device) -> Result<()> {
    if args.runs == 0 {
        bail!("--runs must be at least 1");
    }
    if args.peak_gflops.is_some_and(|p| !(p.is_finite() && p > 0.0)) {
        bail!("--peak-gflops must be a positive number of GFLOP/s");
    }
    let compute = Compute::of(device);
    let configs: Vec<BenchConfig> = configs(compute)
        .into_iter()
        .filter(|c| args.only.as_ref().is_none_or(|o| c.name.contains(o.as_str())))
        .collect();
    // asolv's and PyTorch's runs alternate, and each side's median is taken, so that both see
    // the same load on a shared machine (timings there drift by tens of percent over minutes).
    let mut pytorch = if args.no_pytorch { None } else { PyTorch::start(args)? };
    let mut asolv = Vec::new();
    let mut torch = Vec::new();
    for c in &configs {
        tracing::info!(config = %c.name, "timing asolv and PyTorch, alternating");
        let mut run = asolv_runner(c, device)?;
        let mut side = match pytorch.as_mut() {
            Some(p) => p.load(c)?.then_some(p),
            None => None,
        };
        for _ in 0..args.warmup {
            run()?;
            side.as_mut().map(|p| p.run()).transpose()?;
        }
        let (mut mine, mut theirs, mut out, mut flops) = (Vec::new(), Vec::new(), Vec::new(), 0);
        for _ in 0..args.runs {
            let before = asolv_encoders::matmul_flops();
            let (seconds, o) = timed(&mut run)?;
            flops = asolv_encoders::matmul_flops() - before;
            mine.push(seconds);
            out = o;
            if let Some(p) = side.as_mut() {
                theirs.push(p.run()?);
            }
        }
        let flops = if compute == Compute::Cpu { c.flops_counted().then_some(flops) } else { c.flops_worked_out() };
        asolv.push((median(mine), error_vs_f32(&mut run, &out)?, flops));
        torch.push((!theirs.is_empty()).then(|| median(theirs)));
    }
    let rows: Vec<BenchRow> = configs
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let (pt, (seconds, error, flops)) = (torch[i], asolv[i]);
            let gflops = flops.map(|f| f as f64 / seconds / 1e9);
            BenchRow {
                name: c.name.clone(),
                asolv_seconds: seconds,
                asolv_frames_per_second: c.frames() as f64 / seconds,
                pytorch_seconds: pt,
                speed_ratio: pt.map(|p| p / seconds),
                flops,
                asolv_gflops_per_second: gflops,
                fraction_of_peak: gflops.zip(args.peak_gflops).map(|(g, peak)| g / peak),
                matmul: match (compute, c.precision) {
                    (Compute::Cpu, "bf16") => asolv_encoders::matmul_description(),
                    (Compute::Cpu, _) => "f32 (FMA)",
                    (Compute::Cuda, _) => "burn's CUDA kernels (f32)",
                    (Compute::Vulkan, _) => "burn's wgpu kernels (f32)",
                },
                relative_error_vs_f32: error,
            }
        })
        .collect();
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&rows)?)?;
        return Ok(());
    }
    if asolv_encoders::matmul_mode() == Matmul::Bf16 {
        outln!("asolv's matrix products in {} (the training step's slot model stays f32); PyTorch under bf16 autocast beside them", asolv_encoders::matmul_description())?;
    }
    let peak = args.peak_gflops.is_some();
    outln!("| configuration | precision | asolv s | frames/s | GFLOP/s |{} PyTorch s | PyTorch / asolv | error vs f32 |", if peak { " of peak |" } else { "" })?;
    outln!("|---|---|---|---|---|{}---|---|---|", if peak { "---|" } else { "" })?;
    let opt = |v: Option<f64>, p: usize| v.map_or("-".to_string(), |x| format!("{x:.p$}"));
    for (r, c) in rows.iter().zip(&configs) {
        outln!(
            "| {} | {} | {:.3} | {:.2} | {} |{} {} | {} | {} |",
            r.name,
            c.precision,
            r.asolv_seconds,
            r.asolv_frames_per_second,
            opt(r.asolv_gflops_per_second, 0),
            if peak { format!(" {} |", opt(r.fraction_of_peak, 2)) } else { String::new() },
            opt(r.pytorch_seconds, 3),
            opt(r.speed_ratio, 2),
            r.relative_error_vs_f32.map_or("-".to_string(), |e| format!("{e:.1e}"))
        )?;
    }
    match compute {
        Compute::Cpu => outln!("median of {} runs after {} warm-up; {} threads", args.runs, args.warmup, std::thread::available_parallelism().map_or(1, |n| n.get()))?,
        gpu => outln!("median of {} runs after {} warm-up; on --device {gpu}", args.runs, args.warmup)?,
    }
    let resnets = rows.iter().any(|r| r.name.starts_with("baseline resnet") || r.name.starts_with("baseline byol"));
    if resnets && compute == Compute::Cpu && asolv_encoders::matmul_mode() == Matmul::F32 {
        outln!("asolv's ResNets run their 3x3 stride-1 convolutions as Winograd F(2x2, 3x3), PyTorch's direct; GFLOP/s counts the direct sum's multiply-adds")?;
    }
    Ok(())
}
