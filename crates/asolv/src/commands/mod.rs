pub mod bench;
pub mod demo;
pub mod encode;
pub mod render;
