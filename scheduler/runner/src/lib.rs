//! The runner: what glues a stream, a stack and the scheduling agent into a run. The
//! `drivingagent` binary (`main.rs`, argument parsing only) and the benchmarks both call it.
//!
//! - [`source`]: where frames come from (`--source` text → [`Source`]);
//! - [`workers`]: the supervisor a kernel-mode run starts;
//! - [`closed`]: closed loop — the world's ego driven by the control output;
//! - [`run`]: the run itself — executor, live or replay loop (with the oracle's windows),
//!   scoring, logs and the summary.

pub mod closed;
pub mod describe;
pub mod design;
pub mod diag;
pub mod export_stream;
pub mod run;
pub mod source;
pub mod top;
pub mod trace;
pub mod train;
pub mod workers;

pub use run::{Mode, RunOpts, RunReport, metric, run, summary_md, to_stream};
pub use source::Source;
pub use workers::Workers;
