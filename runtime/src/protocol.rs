//! The control messages between a client (the scheduler) and a worker, and the service names.
//!
//! Tensors never travel in these messages: they sit in shared-memory samples behind the wire
//! header (`drivingagent_schemas::wire`) on tensor services, and a [`Command`] only names them
//! by (source, sequence, tensor index). Every message is `#[repr(C)]` + `Pod` and a whole number
//! of `u64` words, so it crosses iceoryx2 as a `[u64]` payload and any language can read it.

use bytemuck::{Pod, Zeroable};

pub const MAX_INPUTS: usize = 8;
pub const MESSAGE_BYTES: usize = 240;

/// Which tensor service an input comes from.
pub const SOURCE_CLIENT: u32 = 0;
/// The stack's frames service (`da/<stack>/frames`): each frame's stream fields, published once
/// and read in place by every tool that reads a stream field.
pub const SOURCE_FRAMES: u32 = u32::MAX;
/// Source `1 + i` is the output service of the stack's tool `i`.
pub fn source_of_tool(index: usize) -> u32 {
    index as u32 + 1
}

#[repr(u32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CommandKind {
    Run = 1,
    /// Ask the worker to exit cleanly.
    Stop = 2,
}

impl CommandKind {
    /// The kind a command's `kind` field names (None: no kind; the worker answers `BadCommand`).
    pub fn from_code(c: u32) -> Option<CommandKind> {
        match c {
            1 => Some(CommandKind::Run),
            2 => Some(CommandKind::Stop),
            _ => None,
        }
    }
}

/// A tensor to read: sample `sequence` on `source`, tensor `tensor` within it.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Pod, Zeroable)]
pub struct InputRef {
    pub source: u32,
    pub tensor: u32,
    pub sequence: u64,
}

/// Client → worker: run the model once. Input `i` feeds the model's input `i` (profile order).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Pod, Zeroable)]
pub struct Command {
    pub request_id: u64,
    pub frame_id: u64,
    pub event_time_ns: u64,
    pub kind: u32,
    pub input_count: u32,
    pub inputs: [InputRef; MAX_INPUTS],
}

/// Why a call failed, as carried in a [`Completion`].
#[repr(u32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Status {
    Ok = 0,
    /// An input's dtype or shape does not match the profile.
    ShapeRejected = 1,
    /// An input sample is not (or no longer) held by the worker.
    InputMissing = 2,
    /// ONNX Runtime failed.
    ModelError = 3,
    /// No shared memory left for the output sample.
    OutputExhausted = 4,
    /// The command itself is malformed.
    BadCommand = 5,
    /// The tool runs on another host and its answer did not come back in time
    /// (`worker.remote.timeout_ms`); the bridge answers for it.
    Timeout = 6,
}

impl Status {
    pub fn from_code(c: u32) -> Status {
        match c {
            0 => Status::Ok,
            1 => Status::ShapeRejected,
            2 => Status::InputMissing,
            3 => Status::ModelError,
            4 => Status::OutputExhausted,
            6 => Status::Timeout,
            _ => Status::BadCommand,
        }
    }
}

/// Flag (in a response's wire header): the call was padded to its latency-table value.
pub const FLAG_PADDED: u32 = 1;
/// Frame input: the first frame of a scene (a new stream: cached outputs are forgotten).
pub const FLAG_FIRST_OF_SCENE: u32 = 2;
/// Frame input: no more frames (the sample carries no tensors).
pub const FLAG_END_OF_STREAM: u32 = 4;
/// Control output: no control field was available; this is the previous output, held.
pub const FLAG_FALLBACK: u32 = 8;

/// Worker → client: a call failed. (A successful call is announced by its output sample,
/// whose wire header carries the request id and the timings.)
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Pod, Zeroable)]
pub struct Completion {
    pub request_id: u64,
    /// Command received to this message published.
    pub service_ns: u64,
    pub status: u32,
    pub message_len: u32,
    pub message: [u8; MESSAGE_BYTES],
}

impl Completion {
    pub fn message(&self) -> &str {
        text_of(&self.message, self.message_len)
    }
    pub fn set_message(&mut self, text: &str) {
        self.message_len = set_text(&mut self.message, text);
    }
}

/// The UTF-8 text held in a fixed message buffer.
fn text_of(buf: &[u8; MESSAGE_BYTES], len: u32) -> &str {
    let n = (len as usize).min(MESSAGE_BYTES);
    std::str::from_utf8(&buf[..n]).unwrap_or("(invalid UTF-8)")
}

/// Store `text` in a fixed message buffer, cut on a char boundary; returns the stored length.
fn set_text(buf: &mut [u8; MESSAGE_BYTES], text: &str) -> u32 {
    let mut end = text.len().min(MESSAGE_BYTES);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    buf[..end].copy_from_slice(&text.as_bytes()[..end]);
    end as u32
}

#[repr(u32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WorkerState {
    Starting = 1,
    Ready = 2,
    Failed = 3,
    Stopped = 4,
}

impl WorkerState {
    pub fn from_code(c: u32) -> Option<WorkerState> {
        Some(match c {
            1 => WorkerState::Starting,
            2 => WorkerState::Ready,
            3 => WorkerState::Failed,
            4 => WorkerState::Stopped,
            _ => return None,
        })
    }
}

/// Worker → supervisor and client, every heartbeat period and on each state change.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
pub struct Health {
    pub pid: u32,
    pub state: u32,
    pub beats: u64,
    pub calls: u64,
    /// Model load time (ms), measured by the worker.
    pub load_ms: f64,
    /// When the worker sent this report: CLOCK_MONOTONIC in ns (one clock for every process
    /// of the machine), so the supervisor knows when the last heartbeat was without reading
    /// each one as it comes.
    pub sent_ns: u64,
    pub message_len: u32,
    /// Messages on the worker's command service that were not a command (another size): they
    /// cannot be answered, so they are counted here.
    pub malformed: u32,
    pub message: [u8; MESSAGE_BYTES],
}

impl Health {
    pub fn new(pid: u32, state: WorkerState) -> Health {
        Health { pid, state: state as u32, ..Zeroable::zeroed() }
    }
    /// Stamp the report with the time it is sent.
    pub fn stamp(&mut self) {
        self.sent_ns = monotonic_ns();
    }
    pub fn message(&self) -> &str {
        text_of(&self.message, self.message_len)
    }
    pub fn set_message(&mut self, text: &str) {
        self.message_len = set_text(&mut self.message, text);
    }
}

/// CLOCK_MONOTONIC in nanoseconds: the same clock in every process of the machine (and the
/// one `std::time::Instant` reads on Linux).
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// What the supervisor knows of one worker process (it is the process's parent, so an exit is
/// certain and a reused PID cannot be mistaken for it).
#[repr(u32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ProcessState {
    /// Spawned and not known to have exited.
    Running = 1,
    /// Exited, or killed by the supervisor as hung; a restart follows.
    Exited = 2,
    /// Could not start (bad model, profile mismatch); not restarted.
    FailedStart = 3,
    /// Stopped with the stack.
    Stopped = 4,
}

impl ProcessState {
    pub fn from_code(c: u32) -> Option<ProcessState> {
        Some(match c {
            1 => ProcessState::Running,
            2 => ProcessState::Exited,
            3 => ProcessState::FailedStart,
            4 => ProcessState::Stopped,
            _ => return None,
        })
    }
}

/// Supervisor → client, on every change of a worker process (history 1: a client that
/// connects later sees the current state). The client's liveness check: no signal to a PID.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Pod, Zeroable)]
pub struct WorkerStatus {
    pub pid: u32,
    /// A [`ProcessState`] code.
    pub state: u32,
    /// How many processes the supervisor has started for this tool (1 for the first).
    pub incarnation: u32,
    pub restarts: u32,
}

impl WorkerStatus {
    pub fn state(&self) -> Option<ProcessState> {
        ProcessState::from_code(self.state)
    }
    /// Whether process `pid` is this tool's live worker.
    pub fn is_running(&self, pid: u32) -> bool {
        self.pid == pid && self.state == ProcessState::Running as u32
    }
}

const _: () = assert!(std::mem::size_of::<Command>().is_multiple_of(8));
const _: () = assert!(std::mem::size_of::<Completion>().is_multiple_of(8));
const _: () = assert!(std::mem::size_of::<Health>().is_multiple_of(8));
const _: () = assert!(std::mem::size_of::<WorkerStatus>().is_multiple_of(8));

/// The iceoryx2 service names of one stack. Everything is under `da/<stack>/`, so two stacks
/// on one machine never share a service.
#[derive(Clone, Debug)]
pub struct Names {
    prefix: String,
}

impl Names {
    pub fn new(stack: &str) -> Names {
        Names { prefix: format!("da/{stack}") }
    }
    pub fn prefix(&self) -> &str {
        &self.prefix
    }
    /// Tensors the client writes for a tool's inputs.
    pub fn input(&self, tool: &str) -> String {
        format!("{}/{tool}/in", self.prefix)
    }
    /// Tensors a tool's worker writes.
    pub fn output(&self, tool: &str) -> String {
        format!("{}/{tool}/out", self.prefix)
    }
    pub fn command(&self, tool: &str) -> String {
        format!("{}/{tool}/cmd", self.prefix)
    }
    pub fn completion(&self, tool: &str) -> String {
        format!("{}/{tool}/done", self.prefix)
    }
    /// Event: wakes the worker.
    pub fn worker_wake(&self, tool: &str) -> String {
        format!("{}/{tool}/wake", self.prefix)
    }
    /// The worker's own reports: state, heartbeats, calls.
    pub fn health(&self, tool: &str) -> String {
        format!("{}/{tool}/health", self.prefix)
    }
    /// The supervisor's reports on the worker's process ([`WorkerStatus`]).
    pub fn status(&self, tool: &str) -> String {
        format!("{}/{tool}/status", self.prefix)
    }
    /// Frames an external process (a simulator) publishes into the scheduler.
    pub fn frames(&self) -> String {
        format!("{}/frames", self.prefix)
    }

    /// The scheduler's control output, one sample per input frame.
    pub fn control(&self) -> String {
        format!("{}/control", self.prefix)
    }

    /// What a running stack is doing (a JSON snapshot ~10 times a second; `drivingagent top`).
    pub fn diagnostics(&self) -> String {
        format!("{}/diagnostics", self.prefix)
    }

    /// Event: wakes the supervisor (a worker's state changed: starting, ready, failed, stopped).
    pub fn supervisor_wake(&self) -> String {
        format!("{}/supervisor/wake", self.prefix)
    }
    /// Event: wakes the client (any tool completed).
    pub fn client_wake(&self) -> String {
        format!("{}/client/wake", self.prefix)
    }

    /// Event service: a worker's state changed, or the supervisor published a status (the
    /// client reads a ready tool's reports only then; heartbeats notify nobody).
    pub fn client_reports(&self) -> String {
        format!("{}/client/reports", self.prefix)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_carry_text_truncated_on_a_char_boundary() {
        let mut c = Completion::zeroed();
        c.set_message("input `x`: expected (B, 16)");
        assert_eq!(c.message(), "input `x`: expected (B, 16)");
        let long = "é".repeat(200); // 400 bytes
        c.set_message(&long);
        assert_eq!(c.message().len(), 240);
        assert!(c.message().chars().all(|ch| ch == 'é'));
    }

    #[test]
    fn names_are_scoped_by_stack() {
        let a = Names::new("a");
        let b = Names::new("b");
        assert_ne!(a.output("t"), b.output("t"));
        assert_eq!(a.command("planner"), "da/a/planner/cmd");
    }
}
