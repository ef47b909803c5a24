//! This crate's tests link MuJoCo through asolv-sim: give them the rpath it found.

fn main() {
    let libdir = std::env::var("DEP_ASOLV_MUJOCO_LIBDIR").expect("asolv-sim exports its MuJoCo folder");
    println!("cargo::rustc-link-arg=-Wl,-rpath,{libdir}");
}
