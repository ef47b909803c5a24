//! DINOv2's reference-fixture checks on burn's own ops, the path a GPU backend takes: asolv's CPU
//! kernels run only on untracked flex tensors, so on an autodiff device, whose parameters are
//! tracked, every product falls to burn. The kernels' FLOP counter shows that none of them ran.
//! A binary of its own, because the counter is process-wide.
//!
//! Not the A-SOLV head's fixture: on an autodiff device its binder's MLP dropout is active
//! (training), so the outputs differ by design; spatial.rs's unit tests compare its burn-op
//! path with its fused one, dropout off.

use asolv_encoders::burn::tensor::Device;
use asolv_encoders::conformance::check;
use asolv_encoders::matmul_flops;

#[path = "../../../tests/support/reference_files.rs"]
mod reference_files;
use reference_files::fixtures_dir;

#[test]
fn dinov2_matches_the_reference_on_burns_ops_alone() {
    let device = Device::flex().autodiff();
    let before = matmul_flops();
    let checks = check(&fixtures_dir(), "dinov2", &device).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(matmul_flops(), before, "asolv's kernels ran; burn's ops were to");
    assert!(!checks.is_empty(), "no dinov2 fixtures");
    for c in &checks {
        eprintln!("{}:{}: relative error {:?}", c.fixture, c.output, c.relative_error);
    }
    let failed: Vec<_> = checks.iter().filter(|c| !c.passed).collect();
    assert!(failed.is_empty(), "{} of {} checks failed on burn's ops: {failed:#?}", failed.len(), checks.len());
}
