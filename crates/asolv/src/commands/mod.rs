pub mod bench;
pub mod collect;
pub mod demo;
pub mod encode;
pub mod render;
