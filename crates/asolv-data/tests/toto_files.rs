//! TOTO's `init_positions.pickle`. TOTO's files are not in the repository: these tests are
//! ignored unless asked for (see tests/support/reference_files.rs).

use std::path::PathBuf;

use asolv_data::toto::load_init_positions;
use asolv_sim::env::{JOINT_HIGH, JOINT_LOW, TANK_HIGH, TANK_LOW};

#[path = "../../../tests/support/reference_files.rs"]
mod reference_files;

fn file() -> PathBuf {
    reference_files::toto_sim_dir().join("init_positions.pickle")
}

#[test]
#[ignore = "needs TOTO's original files: set ASOLV_TOTO_SIM (default ../shared/toto-sim) and run with --include-ignored"]
fn totos_hundred_starts_load_and_lie_in_its_reset_ranges() {
    let p = file();
    let starts = load_init_positions(&p).unwrap();
    assert_eq!(starts.len(), 100);
    for s in &starts {
        for k in 0..3 {
            assert!(s.tank_pos[k] >= TANK_LOW[k] - 1e-9 && s.tank_pos[k] <= TANK_HIGH[k] + 1e-9, "{s:?}");
        }
        for i in 0..7 {
            let (lo, hi) = (JOINT_LOW[i].min(JOINT_HIGH[i]), JOINT_LOW[i].max(JOINT_HIGH[i]));
            assert!(s.joints[i] >= lo - 1e-9 && s.joints[i] <= hi + 1e-9, "joint {i}: {s:?}");
        }
    }
}

#[test]
#[ignore = "needs TOTO's original files: set ASOLV_TOTO_SIM (default ../shared/toto-sim) and run with --include-ignored"]
fn damaged_pickles_are_errors() {
    let p = file();
    let bytes = std::fs::read(&p).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let q = dir.path().join("x.pickle");
    for cut in [bytes.len() - 1, bytes.len() / 2, 40, 1] {
        std::fs::write(&q, &bytes[..cut]).unwrap();
        assert!(load_init_positions(&q).is_err(), "{cut} bytes loaded");
    }
    // A flipped length byte inside an array's raw data.
    let mut b = bytes.clone();
    let at = b.windows(2).position(|w| w == b"C\x18").expect("a 24-byte SHORT_BINBYTES (3 x f8)");
    b[at + 1] = 0x10;
    std::fs::write(&q, &b).unwrap();
    assert!(load_init_positions(&q).is_err());
}
