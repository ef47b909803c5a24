//! `asolv conformance`: this build, on this `--device`, against the original implementations'
//! outputs (the reference fixtures). The check that tests/conformance.rs makes on the CPU, made
//! where no test binary can go: a GPU machine with only the asolv binary on it.

use std::path::PathBuf;

use anyhow::{Result, bail};
use asolv_encoders::burn::tensor::Device;
use asolv_encoders::conformance::{COMPONENTS, Check, check};
use clap::Args;
use serde::Serialize;

#[derive(Args, Debug, Clone)]
pub struct ConformanceArgs {
    /// Folder of reference fixtures (`*.safetensors` made by scripts/make_toto_fixtures.py; the
    /// repository holds a subset in tests/fixtures/reference; SOLV's needs the full set).
    #[arg(long, env = "ASOLV_FIXTURES", default_value = "tests/fixtures/reference")]
    pub fixtures: PathBuf,
    /// Print the checks as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Report {
    fixtures: PathBuf,
    device: String,
    /// The components with no fixture in the folder, so not checked.
    not_checked: Vec<&'static str>,
    /// The largest relative error over the checks, and how many failed.
    max_relative_error: Option<f64>,
    failed: usize,
    checks: Vec<Check>,
}

pub fn run(args: &ConformanceArgs, device: &Device) -> Result<()> {
    let (mut checks, mut not_checked) = (Vec::new(), Vec::new());
    for component in COMPONENTS {
        let found = check(&args.fixtures, component, device)?;
        if found.is_empty() {
            not_checked.push(component);
        }
        checks.extend(found);
    }
    if checks.is_empty() {
        bail!("no fixtures of {} in {}", COMPONENTS.join(", "), args.fixtures.display());
    }
    let max_relative_error = checks.iter().filter_map(|c| c.relative_error).reduce(f64::max);
    let failed = checks.iter().filter(|c| !c.passed).count();
    let device_name = asolv_encoders::Compute::of(device).to_string();
    let report = Report { fixtures: args.fixtures.clone(), device: device_name, not_checked, max_relative_error, failed, checks };
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&report)?)?;
    } else {
        outln!("| fixture | output | relative error | tolerance | |\n|---|---|---:|---:|---|")?;
        for c in &report.checks {
            let error = c.relative_error.map_or("exact".to_string(), |e| format!("{e:.2e}"));
            outln!("| {} | {} | {error} | {:.0e} | {} |", c.fixture, c.output, c.tolerance, if c.passed { "ok" } else { "FAILED" })?;
        }
        let not = if report.not_checked.is_empty() { String::new() } else { format!("; no fixtures of {}", report.not_checked.join(", ")) };
        outln!(
            "--device {}: {} of {} checks passed, largest relative error {}{not}",
            report.device,
            report.checks.len() - failed,
            report.checks.len(),
            max_relative_error.map_or("-".into(), |e| format!("{e:.2e}"))
        )?;
    }
    if failed > 0 {
        bail!("{failed} of {} checks against the original implementations failed on --device {}", report.checks.len(), report.device);
    }
    Ok(())
}
