//! Client handles: how the scheduler calls tools.
//!
//! `submit` never blocks: it writes the call's own tensors once into a loaned sample of the
//! tool's input service (or names tensors already in shared memory, such as another tool's
//! held output), publishes a small command and wakes the worker. `poll`/`try_take` collect
//! completions; `wait` spins briefly, then blocks. Every call has a deadline and a request id,
//! so a late or duplicate reply is recognised and dropped, and every failure is a typed
//! [`CallError`].

use std::time::{Duration, Instant};

use bytemuck::Zeroable;
use drivingagent_schemas::wire::WireKind;
use drivingagent_schemas::{DType, LoadedStack, TensorSpec};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;

use crate::ipc::{self, HeldSample, MsgPublisher, MsgSubscriber, SampleMeta, TensorPublisher, TensorSubscriber};
use crate::protocol::*;
use crate::reports::ReportGeneration;
use crate::worker::{input_sizing, stack_sizing};

/// How often the client looks for shared memory to commit ([`Client::commit_shared_memory`]).
const COMMIT_EVERY: Duration = Duration::from_millis(250);

/// Why a call did not produce outputs.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CallError {
    #[error("tool `{tool}`: worker is gone (the supervisor reports process {pid} ended); the call was lost")]
    WorkerGone { tool: String, pid: u32 },
    #[error("tool `{tool}`: worker is not ready ({state})")]
    NotReady { tool: String, state: String },
    #[error("tool `{tool}`: no reply within {after:?}")]
    Timeout { tool: String, after: Duration },
    #[error("tool `{tool}` rejected the inputs: {message}")]
    ShapeRejected { tool: String, message: String },
    #[error("tool `{tool}`: {message}")]
    InputMissing { tool: String, message: String },
    #[error("tool `{tool}`: model error: {message}")]
    ModelError { tool: String, message: String },
    #[error("tool `{tool}`: output memory exhausted: {message}")]
    OutputExhausted { tool: String, message: String },
    #[error("tool `{tool}`: bad command: {message}")]
    BadCommand { tool: String, message: String },
    #[error("no tool `{0}` in this stack")]
    UnknownTool(String),
    #[error("too many calls in flight for tool `{0}`")]
    Busy(String),
    #[error(
        "max_in_flight {asked} is not what a tool's input service carries (1 to {carried} undelivered samples): a further call published before the worker drains its inputs would overwrite the oldest one"
    )]
    InFlightLimit { asked: usize, carried: usize },
    #[error("transport: {0}")]
    Transport(#[from] ipc::TransportError),
    #[error(
        "stack `{stack}` already has a scheduler (process {pid}, lock `{}`): two clients of one stack would be answered with each other's replies; stop that one first",
        lock.display()
    )]
    StackInUse { stack: String, pid: u32, lock: std::path::PathBuf },
    #[error("cannot take the scheduler lock `{}` of stack `{stack}`: {message}", lock.display())]
    Lock { stack: String, lock: std::path::PathBuf, message: String },
}

/// The one-scheduler-per-stack lock: an exclusive `flock` on a file named for the stack, held
/// as long as the [`Client`] lives and dropped by the kernel when its process dies (even by
/// SIGKILL), so no stale lock outlives a crash. The file holds the holder's pid, for the error;
/// a holder that stops normally removes it (one killed leaves it, free, for the next to take).
pub struct StackLock {
    _file: std::fs::File,
    pub path: std::path::PathBuf,
}

impl StackLock {
    /// Where the lock of `stack` lives: `$DRIVINGAGENT_LOCK_DIR`, else the temp folder.
    pub fn path(stack: &str) -> std::path::PathBuf {
        let dir =
            std::env::var_os("DRIVINGAGENT_LOCK_DIR").map(std::path::PathBuf::from).unwrap_or_else(std::env::temp_dir);
        dir.join(format!("drivingagent-{stack}.scheduler.lock"))
    }

    pub fn acquire(stack: &str) -> Result<StackLock, CallError> {
        use std::io::{Read, Seek, Write};
        use std::os::fd::AsRawFd;
        use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
        let path = Self::path(stack);
        let err = |message: String| CallError::Lock { stack: stack.to_string(), lock: path.clone(), message };
        // The holder removes the file when it lets go (else every stack name ever run would
        // leave one behind; the benchmarks name stacks by pid). So a lock taken on a file that
        // its holder removed meanwhile is a lock on nothing: check that the path is still the
        // file locked, else start again.
        for _ in 0..100 {
            let mut file = std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .mode(0o600)
                .open(&path)
                .map_err(|e| err(e.to_string()))?;
            // SAFETY: flock on a descriptor this function owns.
            if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
                let e = std::io::Error::last_os_error();
                if e.raw_os_error() != Some(libc::EWOULDBLOCK) {
                    return Err(err(e.to_string()));
                }
                let mut text = String::new();
                let _ = file.read_to_string(&mut text);
                let pid = text.trim().parse().unwrap_or(0);
                return Err(CallError::StackInUse { stack: stack.to_string(), pid, lock: path });
            }
            let held = file.metadata().map_err(|e| err(e.to_string()))?;
            match std::fs::metadata(&path) {
                Ok(now) if now.dev() == held.dev() && now.ino() == held.ino() => {}
                _ => continue,
            }
            file.set_len(0).and_then(|_| file.rewind()).map_err(|e| err(e.to_string()))?;
            write!(file, "{}", std::process::id()).and_then(|_| file.flush()).map_err(|e| err(e.to_string()))?;
            return Ok(StackLock { _file: file, path });
        }
        Err(err("the lock file kept being replaced while it was taken".into()))
    }
}

impl Drop for StackLock {
    /// Remove the file while still holding the lock (a process that opened it meanwhile sees
    /// that its path is gone or another file, and opens again), then let the lock go with the
    /// descriptor.
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// One input of a call.
#[derive(Clone, Copy, Debug)]
pub enum Input<'a> {
    /// Bytes to write into this call's input sample (the one write of the payload).
    Tensor { dtype: DType, dims: &'a [u64], data: &'a [u8] },
    /// Tensor `tensor` of another tool's output sample `sequence`, already in shared memory
    /// (chaining without a copy: the worker reads it in place).
    Output { tool: usize, sequence: u64, tensor: u32 },
    /// Tensor `tensor` of an input sample this client already published for this tool.
    Published { sequence: u64, tensor: u32 },
    /// Tensor `tensor` of frame sample `sequence` on the stack's frames service (a stream
    /// field, published once per frame and read in place by every tool that needs it).
    Frame { sequence: u64, tensor: u32 },
}

impl<'a> Input<'a> {
    pub fn f32(dims: &'a [u64], data: &'a [f32]) -> Input<'a> {
        Input::Tensor { dtype: DType::F32, dims, data: bytemuck::cast_slice(data) }
    }
}

/// A submitted call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Ticket {
    pub request_id: u64,
    pub tool: usize,
}

/// A finished call: its outputs are sample `out_sequence` of the tool's output service.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CallOutput {
    pub tool: usize,
    pub out_sequence: u64,
    pub compute_ns: u64,
    pub copy_ns: u64,
    pub service_ns: u64,
    /// `CLOCK_MONOTONIC` (ns) when the worker took the command ([`crate::protocol::monotonic_ns`]).
    pub started_ns: u64,
    /// The worker process that served it.
    pub pid: u32,
    pub padded: bool,
}

#[derive(Clone, Copy, Debug)]
pub struct ClientSettings {
    /// Spin this long waiting before blocking.
    pub spin: Duration,
    /// Most calls in flight per tool: 1 up to what a tool's input service buffers per subscriber
    /// ([`stack_sizing`]'s `buffer`, 2); [`Client::connect`] refuses more. A further call
    /// published before the worker drains its inputs would overwrite the oldest undelivered
    /// input, and that call would be answered [`CallError::InputMissing`].
    pub max_in_flight: usize,
    /// Block only until shortly before the reply is expected (from the tool's last service
    /// times), then spin for it (see [`Client::wait`]); off: spin `spin`, then block.
    pub wake_before_reply: bool,
}

impl Default for ClientSettings {
    fn default() -> Self {
        ClientSettings { spin: Duration::from_micros(50), max_in_flight: 2, wake_before_reply: true }
    }
}

struct Pending {
    ticket: Ticket,
    /// The worker process the call went to (from its last health report; 0: none yet).
    pid: u32,
    deadline: Instant,
    timeout: Duration,
    result: Option<Result<CallOutput, CallError>>,
}

struct ToolHandle {
    name: String,
    inputs: Vec<TensorSpec>,
    input_pub: TensorPublisher,
    out: TensorSubscriber,
    cmd: MsgPublisher<Command>,
    done: MsgSubscriber<Completion>,
    wake: Notifier<ipc::Svc>,
    health_sub: MsgSubscriber<Health>,
    health: Option<Health>,
    /// The supervisor's word on the worker's process (None: no supervisor has spoken).
    status_sub: MsgSubscriber<WorkerStatus>,
    status: Option<WorkerStatus>,
    /// A report may have come since the last read: set by a report event (and at the start),
    /// cleared by the read ([`Client::refresh_health`]).
    reports_unread: bool,
    /// Calls that timed out and whose reply has not come (request id, worker pid): the worker
    /// is still busy with them (or hung), so a new call would only wait out its deadline too.
    overdue: Vec<(u64, u32)>,
    /// Running estimate of the worker's service time (ns; 0 until the first reply): how long
    /// `wait` may block before it starts to spin.
    expected_ns: u64,
}

/// Counters a benchmark or the scheduler's log reads.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ClientStats {
    pub submitted: u64,
    /// Tensors written into input samples, and their bytes: each is a write of a payload the
    /// workers could not read where it already was (0 for a stack whose inputs all come from
    /// shared memory: the frames service and other tools' outputs).
    pub tensors_written: u64,
    pub bytes_written: u64,
    pub completed: u64,
    pub failed: u64,
    pub timed_out: u64,
    /// Replies for calls that had already timed out or been answered.
    pub dropped_replies: u64,
    /// Reads of a tool's reports (its worker's health and the supervisor's status, two
    /// receives): one per tool after each report event (and at each look at a tool not ready),
    /// not one per readiness check.
    pub report_reads: u64,
    /// Looks for report events on the event service (`Client::poll`'s one system call): none
    /// under a supervisor (its report generation is read instead, an atomic load), none while
    /// a waited-for reply is due, else one per poll.
    pub report_looks: u64,
    /// Receives made for replies (a tool's outputs and its failure messages, found or not):
    /// one for a reply that is waiting, none while nothing is owed (see `collect`).
    pub reply_receives: u64,
}

/// The scheduler's connection to the workers of one stack. Not `Send`: it lives on the thread
/// that owns the control path.
pub struct Client {
    _lock: StackLock,
    _node: iceoryx2::node::Node<ipc::Svc>,
    tools: Vec<ToolHandle>,
    listener: Listener<ipc::Svc>,
    /// Woken by a worker's state change and by each status the supervisor publishes.
    reports: Listener<ipc::Svc>,
    /// The stack supervisor's report generation, when there is one: a look is then an atomic
    /// load, not a system call on `reports` (see [`ReportGeneration`]).
    generation: Option<ReportGeneration>,
    /// The generation as of the last look; when the client last tried to open one.
    generation_seen: u64,
    generation_tried: Instant,
    stack: String,
    pending: Vec<Pending>,
    next_request: u64,
    settings: ClientSettings,
    /// Running estimate of how late a timed wake-up returns (ns), for `wait`.
    wake_late_ns: u64,
    /// When this process's shared memory was last committed ([`ipc::commit_shared_memory`]).
    last_commit: Instant,
    pub stats: ClientStats,
}

impl Client {
    pub fn connect(stack: &LoadedStack, settings: ClientSettings) -> Result<Client, CallError> {
        let terr = CallError::Transport;
        let sizing = stack_sizing(stack);
        let carried = input_sizing(sizing).buffer;
        if settings.max_in_flight == 0 || settings.max_in_flight > carried {
            return Err(CallError::InFlightLimit { asked: settings.max_in_flight, carried });
        }
        let lock = StackLock::acquire(&stack.stack.value.name)?;
        let names = Names::new(&stack.stack.value.name);
        let node = ipc::node(&format!("da-{}-client-{}", stack.stack.value.name, std::process::id())).map_err(terr)?;
        let mut tools = Vec::new();
        for (p, tool) in stack.profiles.iter().zip(&stack.stack.value.tools) {
            let prof = &p.value;
            let inputs = prof.model.as_ref().map(|m| m.inputs.clone()).unwrap_or_default();
            let initial: usize = inputs.iter().map(|t| t.shape.elements_with(1) as usize * t.dtype.size()).sum();
            tools.push(ToolHandle {
                name: prof.name.clone(),
                input_pub: TensorPublisher::open(&node, &names.input(&prof.name), input_sizing(sizing), initial + 4096)
                    .map_err(terr)?
                    .with_limit(tool.worker.sample_limit(initial + 4096)),
                inputs,
                out: TensorSubscriber::open(&node, &names.output(&prof.name), sizing).map_err(terr)?,
                cmd: MsgPublisher::open(&node, &names.command(&prof.name), 16, 0).map_err(terr)?,
                done: MsgSubscriber::open(&node, &names.completion(&prof.name), 16, 0).map_err(terr)?,
                wake: ipc::notifier(&node, &names.worker_wake(&prof.name)).map_err(terr)?,
                health_sub: MsgSubscriber::open(&node, &names.health(&prof.name), 4, 1).map_err(terr)?,
                health: None,
                status_sub: MsgSubscriber::open(&node, &names.status(&prof.name), 4, 1).map_err(terr)?,
                status: None,
                reports_unread: true,
                overdue: Vec::with_capacity(settings.max_in_flight),
                expected_ns: 0,
            });
        }
        let listener = ipc::listener(&node, &names.client_wake()).map_err(terr)?;
        let reports = ipc::listener(&node, &names.client_reports()).map_err(terr)?;
        // Every tool's reports start unread, so the generation as it is now is the one seen.
        let generation = open_generation(&stack.stack.value.name);
        Ok(Client {
            _lock: lock,
            _node: node,
            tools,
            listener,
            reports,
            generation_seen: generation.as_ref().map_or(0, ReportGeneration::load),
            generation,
            generation_tried: Instant::now(),
            stack: stack.stack.value.name.clone(),
            pending: Vec::new(),
            next_request: 1,
            settings,
            wake_late_ns: 0,
            last_commit: Instant::now() - COMMIT_EVERY,
            stats: ClientStats::default(),
        })
    }

    pub fn tool_index(&self, name: &str) -> Option<usize> {
        self.tools.iter().position(|t| t.name == name)
    }

    pub fn tool_name(&self, index: usize) -> &str {
        &self.tools[index].name
    }

    /// The latest health report of a tool's worker, heartbeats included (read now).
    pub fn health(&mut self, tool: usize) -> Option<Health> {
        self.read_reports_now(tool);
        self.tools[tool].health
    }

    /// The supervisor's latest report on a tool's worker process (None: no supervisor; read
    /// now).
    pub fn status(&mut self, tool: usize) -> Option<WorkerStatus> {
        self.read_reports_now(tool);
        self.tools[tool].status
    }

    /// Read the tool's reports whether or not an event said they changed (heartbeats too).
    fn read_reports_now(&mut self, tool: usize) {
        self.tools[tool].reports_unread = true;
        self.refresh_health(tool);
    }

    /// Take the report events (`Names::client_reports`: a worker or the supervisor published
    /// a report that may change what this client offers): any marks every tool's reports
    /// unread (an event does not say whose). Under a supervisor, one atomic load of its
    /// report generation; else one non-blocking look on the event (a system call), a service
    /// of its own so that the replies' wake-ups do not queue up in front of it.
    fn take_report_events(&mut self) {
        if let Some(g) = &self.generation {
            let now = g.load();
            let retired = g.retired();
            if now != self.generation_seen || retired {
                self.generation_seen = now;
                self.tools.iter_mut().for_each(|t| t.reports_unread = true);
            }
            if !retired {
                return;
            }
            // Its supervisor stopped: the next one makes a new one, looked for below.
            self.generation = None;
            self.generation_tried = Instant::now() - REOPEN_GENERATION;
        }
        if self.generation_tried.elapsed() >= REOPEN_GENERATION {
            self.generation_tried = Instant::now();
            if let Some(g) = open_generation(&self.stack) {
                self.generation_seen = g.load();
                self.generation = Some(g);
                self.tools.iter_mut().for_each(|t| t.reports_unread = true);
                return;
            }
        }
        let mut any = false;
        self.stats.report_looks += 1;
        let _ = self.reports.try_wait(|_| any = true);
        if any {
            self.tools.iter_mut().for_each(|t| t.reports_unread = true);
        }
    }

    /// Take the latest worker and supervisor reports if a report event came since the last
    /// read, or while the tool is not ready as reported (two non-blocking receives; no system
    /// call on the worker's PID). A ready tool's state and its process's status change only
    /// with such an event: heartbeats in between are left in the queue (the newest read with
    /// the next report). A tool not ready is read at every look, as an iceoryx2 publisher hands
    /// a subscriber that connected after its last send that sample only at its next one: a
    /// worker that became Ready before this client subscribed (or the new process of a
    /// restarted one) shows as Ready with its next heartbeat, which wakes nobody.
    fn refresh_health(&mut self, tool: usize) {
        let ready = self.ready_as_reported(tool);
        let t = &mut self.tools[tool];
        if t.reports_unread || !ready {
            t.reports_unread = false;
            self.stats.report_reads += 1;
            while let Ok(Some(h)) = t.health_sub.try_recv() {
                t.health = Some(h);
            }
            while let Ok(Some(s)) = t.status_sub.try_recv() {
                t.status = Some(s);
            }
        }
        // A timed-out call to a process that has since ended will never be answered.
        if let Some(s) = t.status {
            t.overdue.retain(|&(_, pid)| s.is_running(pid));
        }
    }

    /// Calls to this tool that timed out and are still unanswered (the worker is busy with
    /// them or hung). They clear when the late reply arrives or the process is reported ended.
    pub fn overdue(&mut self, tool: usize) -> usize {
        self.refresh_health(tool);
        self.tools[tool].overdue.len()
    }

    /// [`Client::is_ready`] and [`Client::overdue`] as of the wake-ups taken by the last
    /// [`Client::poll`] or wait (a scheduler asks both of every due tool every frame, after
    /// polling once at the frame's start): the reports are read only if an event said they
    /// changed, so this costs no receive on most frames.
    pub fn readiness(&mut self, tool: usize) -> (bool, usize) {
        self.refresh_health(tool);
        (self.ready_as_reported(tool), self.tools[tool].overdue.len())
    }

    /// Whether the tool's worker reports Ready and, where a supervisor watches the stack, the
    /// supervisor knows that very process as running (a report left by a dead worker, or by a
    /// process whose PID was reused, does not count). Without a supervisor the worker's own
    /// report is all there is: a worker that died then shows as a call that times out.
    pub fn is_ready(&mut self, tool: usize) -> bool {
        self.take_report_events();
        self.refresh_health(tool);
        self.ready_as_reported(tool)
    }

    fn ready_as_reported(&self, tool: usize) -> bool {
        let t = &self.tools[tool];
        t.health.is_some_and(|h| h.state == WorkerState::Ready as u32 && t.status.is_none_or(|s| s.is_running(h.pid)))
    }

    /// Wait until every worker is ready, or fail after `timeout` naming those that are not.
    pub fn wait_ready(&mut self, timeout: Duration) -> Result<(), CallError> {
        let t0 = Instant::now();
        loop {
            let not_ready: Vec<usize> = (0..self.tools.len()).filter(|&i| !self.is_ready(i)).collect();
            if not_ready.is_empty() {
                self.last_commit = Instant::now() - COMMIT_EVERY;
                return self.commit_shared_memory();
            }
            if t0.elapsed() > timeout {
                let i = not_ready[0];
                let state = match self.tools[i].health {
                    None => "no health report".to_string(),
                    Some(h) if h.state == WorkerState::Failed as u32 => format!("failed: {}", h.message()),
                    Some(h) => format!("state {:?}", WorkerState::from_code(h.state)),
                };
                return Err(CallError::NotReady { tool: self.tools[i].name.clone(), state });
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Submit a call; never blocks. Inputs are in the model's input order.
    pub fn submit(
        &mut self,
        tool: usize,
        frame_id: u64,
        event_time_ns: u64,
        inputs: &[Input<'_>],
        timeout: Duration,
    ) -> Result<Ticket, CallError> {
        let Some(t) = self.tools.get(tool) else { return Err(CallError::UnknownTool(format!("#{tool}"))) };
        if self.pending.iter().filter(|p| p.ticket.tool == tool).count() >= self.settings.max_in_flight {
            return Err(CallError::Busy(t.name.clone()));
        }
        if inputs.len() > MAX_INPUTS {
            return Err(CallError::BadCommand {
                tool: t.name.clone(),
                message: format!("{} inputs > {MAX_INPUTS}", inputs.len()),
            });
        }
        let request_id = self.next_request;
        self.next_request += 1;
        let mut cmd = Command::zeroed();
        cmd.request_id = request_id;
        cmd.frame_id = frame_id;
        cmd.event_time_ns = event_time_ns;
        cmd.kind = CommandKind::Run as u32;
        cmd.input_count = inputs.len() as u32;

        // The call's own tensors go into one input sample, written once (fixed arrays: no
        // allocation on the control path).
        let empty: (DType, &[u64], &[u8]) = (DType::F32, &[], &[]);
        let mut own = [empty; MAX_INPUTS];
        let mut n_own = 0;
        for inp in inputs {
            if let Input::Tensor { dtype, dims, data } = inp {
                own[n_own] = (*dtype, *dims, *data);
                n_own += 1;
            }
        }
        let mut own_seq = 0;
        if n_own > 0 {
            own_seq = self.publish_for(tool, request_id, frame_id, event_time_ns, &own[..n_own])?;
        }
        let mut k = 0u32;
        for (i, inp) in inputs.iter().enumerate() {
            cmd.inputs[i] = match *inp {
                Input::Tensor { .. } => {
                    let r = InputRef { source: SOURCE_CLIENT, tensor: k, sequence: own_seq };
                    k += 1;
                    r
                }
                Input::Output { tool: src, sequence, tensor } => {
                    InputRef { source: source_of_tool(src), tensor, sequence }
                }
                Input::Published { sequence, tensor } => InputRef { source: SOURCE_CLIENT, tensor, sequence },
                Input::Frame { sequence, tensor } => InputRef { source: SOURCE_FRAMES, tensor, sequence },
            };
        }
        let t = &self.tools[tool];
        t.cmd.send(&cmd)?;
        let _ = t.wake.notify();
        self.stats.submitted += 1;
        let ticket = Ticket { request_id, tool };
        let pid = self.tools[tool].health.map_or(0, |h| h.pid);
        self.pending.push(Pending { ticket, pid, deadline: Instant::now() + timeout, timeout, result: None });
        Ok(ticket)
    }

    /// Write tensors into one sample of a tool's input service without calling the tool; later
    /// calls name them with [`Input::Published`] (e.g. a frame's sensor tensors, written once
    /// and read by several calls). Returns the sample's sequence number.
    pub fn publish(
        &mut self,
        tool: usize,
        frame_id: u64,
        event_time_ns: u64,
        tensors: &[(DType, &[u64], &[u8])],
    ) -> Result<u64, CallError> {
        self.publish_for(tool, 0, frame_id, event_time_ns, tensors)
    }

    fn publish_for(
        &mut self,
        tool: usize,
        request_id: u64,
        frame_id: u64,
        event_time_ns: u64,
        tensors: &[(DType, &[u64], &[u8])],
    ) -> Result<u64, CallError> {
        let Some(t) = self.tools.get_mut(tool) else { return Err(CallError::UnknownTool(format!("#{tool}"))) };
        for (i, (dtype, dims, data)) in tensors.iter().enumerate() {
            let want = dims.iter().product::<u64>() as usize * dtype.size();
            if want != data.len() {
                return Err(CallError::BadCommand {
                    tool: t.name.clone(),
                    message: format!("tensor {i}: {} bytes given for {dtype} {dims:?} ({want} bytes)", data.len()),
                });
            }
        }
        if tensors.len() > MAX_INPUTS {
            return Err(CallError::BadCommand {
                tool: t.name.clone(),
                message: format!("{} tensors > {MAX_INPUTS}", tensors.len()),
            });
        }
        let mut shapes: [(DType, &[u64]); MAX_INPUTS] = [(DType::F32, &[]); MAX_INPUTS];
        for (s, (d, dims, _)) in shapes.iter_mut().zip(tensors) {
            *s = (*d, *dims);
        }
        self.stats.tensors_written += tensors.len() as u64;
        self.stats.bytes_written += tensors.iter().map(|t| t.2.len() as u64).sum::<u64>();
        let meta = SampleMeta::request(request_id, frame_id, event_time_ns);
        let Some(t) = self.tools.get_mut(tool) else { return Err(CallError::UnknownTool(format!("#{tool}"))) };
        let seq = t.input_pub.publish(meta, &shapes[..tensors.len()], |k, dst| dst.copy_from_slice(tensors[k].2))?;
        Ok(seq)
    }

    /// Commit the shared memory mapped since the last look (at most every 250 ms; it reads
    /// `/proc/self/maps`, ~0.1 ms, so it is not on the control path: `wait_ready` calls it,
    /// a publisher that grows commits its new segment itself, and the workers commit every
    /// segment they share with this client at each heartbeat). A `/dev/shm` too full for it
    /// is an error here, instead of a SIGBUS at a later write; what was committed stays.
    pub fn commit_shared_memory(&mut self) -> Result<(), CallError> {
        if self.last_commit.elapsed() < COMMIT_EVERY {
            return Ok(());
        }
        self.last_commit = Instant::now();
        ipc::commit_shared_memory()?;
        Ok(())
    }

    /// Take the report events (one look), collect completions, expire deadlines, notice dead
    /// workers. Never blocks. Only the tools something is expected from are read: a call
    /// pending, or a timed-out call whose late reply would clear it (two receives each; reading
    /// all of a stack's tools every frame was ~14 µs of the kernel-mode scheduler's time).
    /// Anything else a worker sent waits in its queue and is read, and dropped as a reply to no
    /// call, with the tool's next call.
    pub fn poll(&mut self) {
        self.take_report_events();
        self.poll_replies();
    }

    /// [`Client::poll`] without the report look: replies, deadlines, and the workers' reports
    /// as of the last look. What [`Client::wait`] does while the reply is due (a look is a
    /// system call, ~3 µs on the 2-core machine, and a wait polls at least twice); a worker
    /// that died in the call is noticed at the wait's first blocking slice or by the
    /// deadline.
    fn poll_replies(&mut self) {
        for ti in 0..self.tools.len() {
            let expected = !self.tools[ti].overdue.is_empty() || self.pending.iter().any(|p| p.ticket.tool == ti);
            if expected {
                collect(&mut self.tools[ti], ti, &mut self.pending, &mut self.stats, self.next_request);
            }
        }
        let now = Instant::now();
        for ti in 0..self.tools.len() {
            if !self.pending.iter().any(|p| p.ticket.tool == ti && p.result.is_none()) {
                continue;
            }
            self.refresh_health(ti);
            let status = self.tools[ti].status;
            for p in self.pending.iter_mut().filter(|p| p.ticket.tool == ti && p.result.is_none()) {
                // The supervisor reported the process this call went to as ended (or a later
                // incarnation in its place).
                let gone = p.pid != 0 && status.is_some_and(|s| !s.is_running(p.pid));
                if gone {
                    p.result = Some(Err(CallError::WorkerGone { tool: self.tools[ti].name.clone(), pid: p.pid }));
                } else if now >= p.deadline {
                    p.result = Some(Err(CallError::Timeout { tool: self.tools[ti].name.clone(), after: p.timeout }));
                    let overdue = &mut self.tools[ti].overdue;
                    if overdue.len() < overdue.capacity() {
                        overdue.push((p.ticket.request_id, p.pid));
                    }
                }
            }
        }
    }

    /// The result of a call if it is finished (the ticket is then spent).
    pub fn try_take(&mut self, ticket: &Ticket) -> Option<Result<CallOutput, CallError>> {
        let i = self.pending.iter().position(|p| p.ticket == *ticket && p.result.is_some())?;
        let p = self.pending.swap_remove(i);
        let r = p.result.expect("checked above");
        match &r {
            Ok(_) => self.stats.completed += 1,
            Err(CallError::Timeout { .. }) => self.stats.timed_out += 1,
            Err(_) => self.stats.failed += 1,
        }
        Some(r)
    }

    /// Wait for a call. A wake-up from a blocked wait costs tens of microseconds, a spin a
    /// microsecond or two, and a call of a known tool takes about as long as its last ones: so
    /// `wait` blocks (woken early if the reply comes) until shortly before the expected
    /// completion, then spins until the expected time plus the configured spin and a margin of
    /// an eighth of the expected time, then blocks again in 5 ms slices (deadlines and dead
    /// workers are noticed between them). Short calls never block; long ones burn about
    /// `spin + expected/8` of CPU.
    pub fn wait(&mut self, ticket: &Ticket) -> Result<CallOutput, CallError> {
        let Some(p) = self.pending.iter().find(|p| p.ticket == *ticket) else {
            return Err(CallError::BadCommand {
                tool: self.tools[ticket.tool].name.clone(),
                message: "unknown ticket".into(),
            });
        };
        let submitted = p.deadline - p.timeout;
        let expected = if self.settings.wake_before_reply {
            Duration::from_nanos(self.tools[ticket.tool].expected_ns)
        } else {
            Duration::ZERO
        };
        let spin = self.settings.spin + expected / 8;
        let (ti, rid) = (ticket.tool, ticket.request_id);
        let next = self.next_request;
        // Wake up early by the spin window and twice the measured lateness of a timed wake-up
        // (the scheduler's timer slack and the CPU's idle-state exit: ~50 µs to ~200 µs).
        let early = expected.saturating_sub(spin + 2 * Duration::from_nanos(self.wake_late_ns));
        loop {
            // The report look only once the reply is overdue (the blocking slices below).
            if submitted.elapsed() >= expected + spin {
                self.poll();
            } else {
                self.poll_replies();
            }
            if let Some(r) = self.try_take(ticket) {
                return r;
            }
            let Client { listener, tools, pending, stats, wake_late_ns, settings, .. } = self;
            let mut ready = || {
                collect(&mut tools[ti], ti, pending, stats, next);
                pending.iter().any(|p| p.ticket.request_id == rid && p.result.is_some())
            };
            let before = early.saturating_sub(submitted.elapsed());
            if before.is_zero() {
                // Spin until the expected reply plus the margin (however late the wake-up was),
                // at least the configured time.
                let spin_for = (expected + spin).saturating_sub(submitted.elapsed()).max(settings.spin);
                ipc::wait_for(listener, spin_for, Duration::from_millis(5), &mut ready);
            } else if !ipc::wait_for(listener, Duration::ZERO, before, &mut ready) {
                // Woken early by another tool's reply, or by the timeout: then measure how late.
                let late = submitted.elapsed().saturating_sub(early).as_nanos() as u64;
                if late > 0 {
                    *wake_late_ns = (3 * *wake_late_ns + late.min(500_000)) / 4;
                }
            }
        }
    }

    /// Submit and wait.
    pub fn call(
        &mut self,
        tool: usize,
        frame_id: u64,
        event_time_ns: u64,
        inputs: &[Input<'_>],
        timeout: Duration,
    ) -> Result<CallOutput, CallError> {
        let t = self.submit(tool, frame_id, event_time_ns, inputs, timeout)?;
        self.wait(&t)
    }

    /// A held output sample of a tool (read in place; valid while held).
    pub fn output(&self, tool: usize, sequence: u64) -> Option<&HeldSample> {
        self.tools.get(tool)?.out.find(sequence)
    }

    /// Calls not yet taken.
    pub fn in_flight(&self) -> usize {
        self.pending.len()
    }

    /// The model inputs a tool expects (profile order).
    pub fn inputs_of(&self, tool: usize) -> &[TensorSpec] {
        &self.tools[tool].inputs
    }

    /// Ask every worker to stop (the supervisor normally does this with a signal).
    pub fn stop_workers(&mut self) {
        for t in &self.tools {
            let mut cmd = Command::zeroed();
            cmd.kind = CommandKind::Stop as u32;
            let _ = t.cmd.send(&cmd);
            let _ = t.wake.notify();
        }
    }
}

/// How often a client without a report generation tries to open one (a system call; a
/// supervisor started after the client, or one that replaced a stopped one, makes it).
const REOPEN_GENERATION: Duration = Duration::from_secs(1);

fn open_generation(stack: &str) -> Option<ReportGeneration> {
    ReportGeneration::open(stack).unwrap_or_else(|e| {
        tracing::warn!(stack, "client: the stack's report generation: {e}; looking on the event instead");
        None
    })
}

/// Take what one tool's worker has sent: output samples (successes, announced by their wire
/// header) and failure messages, matched to pending calls by request id. A reply for a call
/// that already ended (timed out, or answered) is dropped and counted.
///
/// Each receive scans the subscriber's connections, found or not (about a microsecond here),
/// so this reads no more than it is owed: the calls still unanswered and the overdue ones. The
/// outputs are read first and only until every such call is answered; the failure messages
/// only if some call is still unanswered after that (a call fails or succeeds, never both).
/// A call answered leaves two receives that would find nothing unmade. What is not read now
/// (a forged or stray message) is read by a later look that is owed something.
fn collect(t: &mut ToolHandle, ti: usize, pending: &mut [Pending], stats: &mut ClientStats, next_request: u64) {
    let mut owed = pending.iter().filter(|p| p.ticket.tool == ti && p.result.is_none()).count() + t.overdue.len();
    if owed == 0 {
        return;
    }
    let drained = t.out.drain_until(|h| {
        if h.kind != WireKind::Response as u16 || h.request_id == 0 || h.request_id >= next_request {
            return true; // not a reply to this client (e.g. history from before it connected)
        }
        match pending.iter_mut().find(|p| p.ticket.request_id == h.request_id && p.ticket.tool == ti) {
            Some(p) if p.result.is_none() => {
                // Exponential average over replies (weight 1/4): follows a model whose cost
                // changes with its input size within a few calls.
                t.expected_ns = if t.expected_ns == 0 { h.service_ns } else { (3 * t.expected_ns + h.service_ns) / 4 };
                p.result = Some(Ok(CallOutput {
                    tool: ti,
                    out_sequence: h.sequence,
                    compute_ns: h.compute_ns,
                    copy_ns: h.copy_ns,
                    service_ns: h.service_ns,
                    started_ns: h.started_ns,
                    pid: p.pid,
                    padded: h.flags & FLAG_PADDED != 0,
                }));
                owed -= 1;
            }
            _ => {
                let before = t.overdue.len();
                t.overdue.retain(|&(id, _)| id != h.request_id);
                owed -= before - t.overdue.len();
                stats.dropped_replies += 1
            }
        }
        owed > 0
    });
    match drained {
        // The receives made: those that found a sample, and the one that found none.
        Ok(n) => stats.reply_receives += n as u64 + u64::from(owed > 0),
        Err(e) => tracing::warn!(tool = %t.name, "client: reading replies: {e}"),
    }
    if owed == 0 {
        return;
    }
    loop {
        stats.reply_receives += 1;
        let Ok(Some(done)) = t.done.try_recv() else { break };
        match pending.iter_mut().find(|p| p.ticket.request_id == done.request_id && p.ticket.tool == ti) {
            Some(p) if p.result.is_none() => p.result = Some(Err(failure(&t.name, &done))),
            _ => {
                t.overdue.retain(|&(id, _)| id != done.request_id);
                stats.dropped_replies += 1
            }
        }
    }
}

impl CallError {
    /// The error a worker's failure message stands for (any bytes: an unknown status is a
    /// `BadCommand`, the text is cut to its buffer and checked as UTF-8).
    pub fn from_completion(tool: &str, done: &Completion) -> CallError {
        failure(tool, done)
    }
}

fn failure(tool: &str, done: &Completion) -> CallError {
    let tool = tool.to_string();
    let message = done.message().to_string();
    match Status::from_code(done.status) {
        Status::ShapeRejected => CallError::ShapeRejected { tool, message },
        Status::InputMissing => CallError::InputMissing { tool, message },
        Status::ModelError => CallError::ModelError { tool, message },
        Status::OutputExhausted => CallError::OutputExhausted { tool, message },
        // A bridge's answer for a remote tool that did not answer in time: what the client's
        // own deadline would have found, found sooner.
        Status::Timeout => CallError::Timeout { tool, after: Duration::from_nanos(done.service_ns) },
        Status::Ok | Status::BadCommand => CallError::BadCommand { tool, message },
    }
}
