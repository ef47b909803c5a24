//! The asolv binaries link MuJoCo (through asolv-sim): give them the rpath asolv-sim's build
//! script found, since `rustc-link-arg` from a dependency does not reach this package.

fn main() {
    let libdir = std::env::var("DEP_ASOLV_MUJOCO_LIBDIR").expect("asolv-sim exports its MuJoCo folder");
    println!("cargo::rustc-link-arg=-Wl,-rpath,{libdir}");
}
