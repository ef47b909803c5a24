//! Where the tests find reference files, one rule for every test crate (each includes this file
//! with `#[path]`):
//! - the reference fixtures (the original implementations' outputs): `$ASOLV_FIXTURES` when it
//!   is set, which must then be a folder; otherwise the subset committed in
//!   `tests/fixtures/reference/` (see its README);
//! - TOTO's original files, which the repository cannot hold: `$ASOLV_TOTO_SIM`, otherwise
//!   `../shared/toto-sim` beside the repository. Tests that need them are `#[ignore]`d, so a
//!   plain `cargo test` reports them as ignored; `-- --include-ignored` runs them, and then a
//!   missing folder fails and says what to set.

// Each test crate uses the part it needs.
#![allow(dead_code)]

use std::path::PathBuf;

fn repository() -> PathBuf {
    // Every test crate is `crates/NAME` in the workspace.
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

pub fn fixtures_dir() -> PathBuf {
    match std::env::var_os("ASOLV_FIXTURES") {
        Some(dir) => {
            let dir = PathBuf::from(dir);
            assert!(dir.is_dir(), "ASOLV_FIXTURES={} is not a folder", dir.display());
            dir
        }
        None => repository().join("tests/fixtures/reference"),
    }
}

pub fn toto_sim_dir() -> PathBuf {
    let dir = std::env::var_os("ASOLV_TOTO_SIM").map(PathBuf::from).unwrap_or_else(|| repository().join("../shared/toto-sim"));
    assert!(
        dir.join("franka_panda_pouring_expanded.xml").is_file() && dir.join("init_positions.pickle").is_file(),
        "TOTO's original files are not in {}: set ASOLV_TOTO_SIM to the folder holding franka_panda_pouring_expanded.xml and init_positions.pickle",
        dir.display()
    );
    dir
}
