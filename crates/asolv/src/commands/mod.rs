pub mod demo;
pub mod encode;
