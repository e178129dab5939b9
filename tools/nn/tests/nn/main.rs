//! The model toolchain's integration tests, one binary (two links instead of one).

mod clearance;
mod demo_models;
