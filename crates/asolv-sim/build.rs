//! Installs MuJoCo 3.17.0 from its PyPI wheel into `<workspace>/.mujoco` when it is not there,
//! makes the `libmujoco.so` link the linker needs, and sets an rpath so binaries find the
//! library at run time. mujoco-rs finds it through `pkgconfig/mujoco.pc`.
//!
//! Dependents with binaries get the folder as `DEP_ASOLV_MUJOCO_LIBDIR` (the `links` key) to
//! emit the same rpath: `rustc-link-arg` only reaches this package's own targets.

use std::path::{Path, PathBuf};
use std::process::Command;

const VERSION: &str = "3.17.0";

fn main() {
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR"));
    let root = manifest.join("../..").canonicalize().expect("workspace root");
    let prefix = root.join(".mujoco");
    let libdir = prefix.join("mujoco");
    let versioned = libdir.join(format!("libmujoco.so.{VERSION}"));
    println!("cargo::rerun-if-changed={}", versioned.display());
    println!("cargo::rerun-if-changed=build.rs");
    if !versioned.is_file() {
        install(&prefix);
    }
    if !versioned.is_file() {
        panic!("the mujoco=={VERSION} wheel installed no {}", versioned.display());
    }
    link(&libdir.join("libmujoco.so"), &versioned);
    println!("cargo::rustc-link-arg=-Wl,-rpath,{}", libdir.display());
    println!("cargo::metadata=libdir={}", libdir.display());
}

fn install(prefix: &Path) {
    let status = Command::new("python3")
        .args(["-m", "pip", "install", "--quiet", "--no-deps", "--disable-pip-version-check", "--target"])
        .arg(prefix)
        .arg(format!("mujoco=={VERSION}"))
        .status();
    match status {
        Ok(s) if s.success() => {}
        Ok(s) => panic!(
            "`python3 -m pip install --target {} mujoco=={VERSION}` failed ({s}); asolv needs MuJoCo {VERSION}'s \
             shared library from that PyPI wheel (or a .pc file for it on PKG_CONFIG_PATH)",
            prefix.display()
        ),
        Err(e) => panic!("cannot run python3 to install the mujoco=={VERSION} wheel: {e}"),
    }
}

fn link(link: &Path, target: &Path) {
    if std::fs::read_link(link).is_ok_and(|t| t == target) {
        return;
    }
    let _ = std::fs::remove_file(link);
    std::os::unix::fs::symlink(target, link).unwrap_or_else(|e| panic!("linking {}: {e}", link.display()));
}
