pub mod bench;
pub mod bench_sim;
pub mod collect;
pub mod demo;
pub mod encode;
pub mod render;
