//! The model toolchain: a small typed graph definition that writes ONNX files, and an ONNX
//! reader that tells what a model file declares (inputs, outputs, parameter count).
//!
//! One definition serves deployment (its ONNX export) and training (candle, [`train`]),
//! so a trained model and its exported file cannot drift apart. This crate never runs models
//! for inference: ONNX Runtime lives in the runtime crate.

pub mod demo;
mod export;
#[cfg(feature = "fixtures")]
pub mod fixtures;
mod import;
mod inspect;
mod shape;
pub mod train;

pub use export::{ModelDef, NodeDef, Op, Weights};
pub use import::{import_bytes, import_file};
pub use inspect::{OnnxInspector, inspect_bytes, inspect_file};
pub use shape::elements;

/// What can go wrong building or reading a model file.
#[derive(Debug, thiserror::Error)]
pub enum NnError {
    #[error("model `{model}`: {message}")]
    Definition { model: String, message: String },
    #[error("cannot read ONNX file `{path}`: {message}")]
    Read { path: String, message: String },
    #[error("cannot write ONNX file `{path}`: {source}")]
    Write { path: String, source: std::io::Error },
}
