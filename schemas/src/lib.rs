//! The contracts of DrivingAgent, as Rust types loaded from RON and validated on load.
//!
//! The design agent (offline) and the scheduling agent (online) meet in these files: the
//! agent-tool profile, the blueprint of the host stack, the fixed latency table, the schedule
//! plan and the stack file, plus the `#[repr(C)]` wire header that fronts tensors in shared
//! memory. Every loader reports *all* problems it finds, each with file, line, column and field.
//!
//! This crate depends on nothing else of the project and must never: it is the vocabulary the
//! other crates share. It does no I/O beyond reading the files it is asked to load.

pub mod blueprint;
pub mod check;
pub mod design;
pub mod diag;
pub mod latency;
pub mod load;
pub mod plan;
pub mod profile;
pub mod source;
pub mod stack;
pub mod tensor;
pub mod validate;
pub mod wire;

pub use blueprint::{AttachmentPoint, Blueprint, CacheField, MetaField, Module};
pub use check::{LoadedStack, ModelInspector, ModelSignature, load_stack, resolve};
pub use design::{DesignSpec, SpecField, SpecRuntime};
pub use diag::{Diagnostic, Diagnostics};
pub use latency::{LatencyEntry, LatencyTable};
pub use load::{Contract, FileKind, Loaded, check_any, check_str, detect_kind, load, load_lenient, parse_str, to_ron};
pub use plan::{Action, SchedulePlan, ToolMode, ToolPlan};
pub use profile::{
    ActivationPolicy, AgentToolProfile, ExecutionClass, ModelBinding, ModelProfile, OutputValidity, ProfileInputs,
    ProfileKind, ProfileOutputs, ProfileStatus, RuntimeContract, Validity,
};
pub use stack::{RemoteWorker, SAMPLE_GROWTH, SchedulerSettings, Stack, StackTool, WorkerSettings};
pub use tensor::{DType, Dim, ModelTensor, Shape, TensorSpec};
