//! The world's integration tests, one binary (five links instead of one).

#[path = "../common/mod.rs"]
mod common;
mod nuscenes;
mod nuscenes_devkit;
mod streams;
mod vad_reference;
mod world;
