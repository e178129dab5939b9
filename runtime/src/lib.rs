//! The DrivingAgent microkernel: ONNX Runtime loading, the shared-memory tensor transport over
//! iceoryx2, the ORT worker process, the supervisor, and the client handles the scheduler
//! calls tools through.
//!
//! It must never block the scheduler's control path on a tool and never copy a tensor payload
//! where a view will do; where a library forces a copy (ORT's outputs, see `worker`), the code
//! says so and the transport benchmark measures it.

pub mod client;
pub mod direct;
pub mod ipc;
pub mod onnx;
pub mod profile;
pub mod protocol;
pub mod reports;
pub mod supervisor;
pub mod up;
pub mod worker;

pub use client::{CallError, CallOutput, Client, ClientSettings, Input, Ticket};
pub use onnx::{OrtError, OrtInspector, OrtModel, environment, find_library, keep_telemetry_off};
pub use supervisor::Supervisor;
pub use worker::{Engine, Failure, OrtEngine, OutTensor, Publish, WorkerSpec, fail, serve, serve_with};
