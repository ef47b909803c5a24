//! Conformance against the original implementations' outputs (see the fixtures' README), on
//! the CPU: `asolv_encoders::conformance` computes every check, and `asolv conformance --device
//! cuda` runs the same ones on a GPU.
//!
//! Reads every fixture in `$ASOLV_FIXTURES` (default: the subset committed in
//! tests/fixtures/reference, see tests/support/reference_files.rs) and fails, not passes, when
//! the directory is missing or holds no fixtures of a component. Nothing here depends on
//! particular values: shapes, settings and tolerances come from each file.

use asolv_encoders::burn::tensor::Device;
use asolv_encoders::conformance::check;

#[path = "../../../tests/support/reference_files.rs"]
mod reference_files;
use reference_files::fixtures_dir;

/// Every check of `component`'s fixtures passes, and there is at least one.
fn assert_conforms(component: &str) {
    let dir = fixtures_dir();
    let checks = check(&dir, component, &Device::flex()).unwrap_or_else(|e| panic!("{e}"));
    assert!(!checks.is_empty(), "no {component} fixtures in {}: set ASOLV_FIXTURES to the full reference set", dir.display());
    for c in &checks {
        eprintln!("{}:{}: relative error {:?} (tolerance {:.0e}){}", c.fixture, c.output, c.relative_error, c.tolerance, if c.passed { "" } else { " FAILED" });
    }
    let failed: Vec<_> = checks.iter().filter(|c| !c.passed).collect();
    assert!(failed.is_empty(), "{} of {} {component} checks failed: {failed:#?}", failed.len(), checks.len());
}

#[test]
fn dinov2_matches_reference_from_safetensors_and_pth() {
    assert_conforms("dinov2");
}

#[test]
#[ignore = "needs the full reference set (SOLV's 23 MB checkpoint is not in the repository): set ASOLV_FIXTURES=DIR and run with --include-ignored"]
fn solv_forward_matches_reference_from_solv_checkpoint() {
    assert_conforms("solv");
}

#[test]
fn asolv_head_matches_reference_labels_and_representations() {
    assert_conforms("asolv_head");
}
