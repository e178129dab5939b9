//! The DrivingAgent microkernel: ONNX Runtime loading and in-process model runs today; the
//! shared-memory tensor transport, the ORT worker process and the supervisor build on it.
//!
//! It must never block the scheduler's control path on a tool and never copy a tensor payload
//! where a view will do; where a library forces a copy, the code says so and a benchmark
//! measures it.

pub mod onnx;

pub use onnx::{OrtError, OrtInspector, OrtModel, environment, find_library};
