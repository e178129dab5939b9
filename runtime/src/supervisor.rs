//! The supervisor: spawns one worker process per tool, waits until each is ready, restarts a
//! crashed or hung worker with backoff after cleaning its stale shared memory, and on SIGINT /
//! SIGTERM stops everything, leaving no worker process and none of the stack's services.
//!
//! It blocks on events, never polls: a worker's exit (a `pidfd` per child), a worker's state
//! change (the `supervisor/wake` event workers notify), a signal, or the next deadline it owns
//! (a restart that is due, the moment a silent worker counts as hung — computed from the
//! heartbeats' own time stamps, so heartbeats need not wake it).

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use drivingagent_schemas::LoadedStack;

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::FileDescriptorBased;

use crate::ipc::{self, MsgPublisher, MsgSubscriber};
use crate::protocol::{Health, Names, ProcessState, WorkerState, WorkerStatus, monotonic_ns};
use crate::reports::ReportGeneration;

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

/// Route SIGINT and SIGTERM to a flag the caller polls (`stop_requested`).
pub fn install_stop_handler() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

pub fn stop_flag() -> &'static AtomicBool {
    &STOP
}

#[derive(Clone, Debug, PartialEq)]
pub enum ToolState {
    Starting,
    Ready {
        pid: u32,
        load_ms: f64,
    },
    /// It could not start (bad model, profile mismatch); not restarted.
    FailedStart(String),
    /// Exited or hung; will be restarted at the given time.
    Restarting {
        at: Instant,
        reason: String,
    },
}

struct Worker {
    tool: String,
    child: Option<Child>,
    /// A descriptor that becomes readable when the child exits (-1: none).
    pidfd: i32,
    health: MsgSubscriber<Health>,
    /// What this supervisor tells clients of the process (`WorkerStatus`).
    status: MsgPublisher<WorkerStatus>,
    incarnation: u32,
    state: ToolState,
    beats: u64,
    last_beat: Instant,
    backoff: Duration,
    started: Instant,
    restarts: u32,
    heartbeat: Duration,
}

/// What the supervisor reports, line by line (also printed to stdout by `drivingagent up`).
pub type Report = Box<dyn FnMut(&str)>;

pub struct Supervisor {
    stack_path: PathBuf,
    stack_name: String,
    exe: PathBuf,
    workers: Vec<Worker>,
    /// Woken by workers on every state change.
    wake: Listener<ipc::Svc>,
    /// Wakes the stack's client after each status published (`Names::client_reports`): the
    /// client reads a ready tool's reports only then.
    reports: iceoryx2::port::notifier::Notifier<ipc::Svc>,
    /// Bumped with each status published, so that a client's look is an atomic load (see
    /// [`ReportGeneration`]); retired at shutdown.
    generation: ReportGeneration,
    _node: iceoryx2::node::Node<ipc::Svc>,
    report: Report,
}

/// A pidfd for `pid` (Linux ≥ 5.3), or -1 where the kernel has none: the supervisor then
/// notices an exit at its next deadline (at most [`IDLE_WAKE`] later).
fn pidfd_open(pid: u32) -> i32 {
    // SAFETY: the syscall takes a pid and flags and returns a new descriptor or -1.
    unsafe { libc::syscall(libc::SYS_pidfd_open, pid as libc::c_int, 0) as i32 }
}

fn close_fd(fd: &mut i32) {
    if *fd >= 0 {
        // SAFETY: closing a descriptor this supervisor opened and owns.
        unsafe { libc::close(*fd) };
        *fd = -1;
    }
}

/// The longest the supervisor sleeps with nothing due (a kernel without pidfds is noticed
/// this late).
const IDLE_WAKE: Duration = Duration::from_secs(1);

const FIRST_BACKOFF: Duration = Duration::from_millis(100);

impl Worker {
    /// Silent this long while ready: hung (3 heartbeats, plus slack for a long call).
    fn hang_after(&self) -> Duration {
        self.heartbeat * 3 + Duration::from_millis(500)
    }
}
const MAX_BACKOFF: Duration = Duration::from_secs(5);

impl Supervisor {
    /// `exe` is the `drivingagent` binary; workers run as `exe worker --stack S --tool T`.
    pub fn new(stack: &LoadedStack, stack_path: &Path, exe: PathBuf, report: Report) -> Result<Supervisor, String> {
        let cleaned = ipc::clean_dead_nodes();
        let name = stack.stack.value.name.clone();
        let names = Names::new(&name);
        let node = ipc::node(&format!("da-{name}-supervisor")).map_err(|e| e.to_string())?;
        let mut workers = Vec::new();
        for (i, p) in stack.profiles.iter().enumerate() {
            let tool = p.value.name.clone();
            let health = MsgSubscriber::open(&node, &names.health(&tool), 4, 1).map_err(|e| e.to_string())?;
            let status = MsgPublisher::open(&node, &names.status(&tool), 4, 1).map_err(|e| e.to_string())?;
            workers.push(Worker {
                tool,
                child: None,
                pidfd: -1,
                health,
                status,
                incarnation: 0,
                state: ToolState::Starting,
                beats: 0,
                last_beat: Instant::now(),
                backoff: FIRST_BACKOFF,
                started: Instant::now(),
                restarts: 0,
                heartbeat: Duration::from_millis(stack.stack.value.tools[i].worker.heartbeat_ms.max(1) as u64),
            });
        }
        let wake = ipc::listener(&node, &names.supervisor_wake()).map_err(|e| e.to_string())?;
        let reports = ipc::notifier(&node, &names.client_reports()).map_err(|e| e.to_string())?;
        // Before any worker is spawned: each opens it as it starts.
        let generation = ReportGeneration::create(&name)
            .map_err(|e| format!("the stack's report generation `{}`: {e}", ReportGeneration::name(&name)))?;
        let mut s = Supervisor {
            stack_path: stack_path.to_path_buf(),
            stack_name: name,
            exe,
            workers,
            wake,
            reports,
            generation,
            _node: node,
            report,
        };
        if cleaned > 0 {
            (s.report)(&format!("cleaned {cleaned} dead iceoryx2 node(s) left by earlier runs"));
        }
        Ok(s)
    }

    /// Tell clients what became of worker `i`'s process.
    fn announce(&mut self, i: usize, pid: u32, state: ProcessState) {
        let w = &self.workers[i];
        let msg = WorkerStatus { pid, state: state as u32, incarnation: w.incarnation, restarts: w.restarts };
        if let Err(e) = w.status.send(&msg) {
            (self.report)(&format!("warning: cannot publish the status of {}: {e}", w.tool));
        }
        self.generation.bump();
        let _ = self.reports.notify();
    }

    fn spawn(&mut self, i: usize) {
        let w = &mut self.workers[i];
        let mut cmd = Command::new(&self.exe);
        cmd.args(["worker", "--stack"]).arg(&self.stack_path).args(["--tool", &w.tool]);
        // SAFETY: prctl is async-signal-safe; a worker gets SIGTERM if the supervisor dies, so
        // no worker outlives it.
        unsafe {
            use std::os::unix::process::CommandExt;
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                Ok(())
            });
        }
        match cmd.spawn() {
            Ok(child) => {
                let pid = child.id();
                close_fd(&mut w.pidfd);
                w.pidfd = pidfd_open(pid);
                w.child = Some(child);
                w.state = ToolState::Starting;
                w.started = Instant::now();
                w.last_beat = Instant::now();
                w.incarnation += 1;
                self.announce(i, pid, ProcessState::Running);
            }
            Err(e) => {
                w.state = ToolState::FailedStart(format!("cannot spawn `{}`: {e}", self.exe.display()));
                self.announce(i, 0, ProcessState::FailedStart);
            }
        }
    }

    pub fn states(&self) -> Vec<(String, ToolState, u32)> {
        self.workers.iter().map(|w| (w.tool.clone(), w.state.clone(), w.restarts)).collect()
    }

    /// Spawn every worker and wait until each is ready or failed (at most `timeout`).
    pub fn start(&mut self, timeout: Duration) -> Result<(), String> {
        for i in 0..self.workers.len() {
            self.spawn(i);
        }
        let t0 = Instant::now();
        while self.workers.iter().any(|w| w.state == ToolState::Starting) {
            if STOP.load(Ordering::SeqCst) {
                return Err("stopped while starting".into());
            }
            if t0.elapsed() > timeout {
                let slow: Vec<&str> =
                    self.workers.iter().filter(|w| w.state == ToolState::Starting).map(|w| w.tool.as_str()).collect();
                return Err(format!("worker(s) not ready after {timeout:?}: {}", slow.join(", ")));
            }
            self.tick();
            std::thread::sleep(Duration::from_millis(5));
        }
        let failed: Vec<String> = self
            .workers
            .iter()
            .filter_map(|w| match &w.state {
                ToolState::FailedStart(m) => Some(format!("{}: {m}", w.tool)),
                _ => None,
            })
            .collect();
        if failed.is_empty() { Ok(()) } else { Err(format!("worker(s) failed to start: {}", failed.join("; "))) }
    }

    /// One round of watching: health reports, exits, hangs, due restarts.
    pub fn tick(&mut self) {
        let now = Instant::now();
        for i in 0..self.workers.len() {
            let mut lines = Vec::new();
            let mut respawn = false;
            let mut announce = None;
            {
                let w = &mut self.workers[i];
                let mono_now = monotonic_ns();
                while let Ok(Some(h)) = w.health.try_recv() {
                    let alive_pid = w.child.as_ref().map(|c| c.id());
                    if Some(h.pid) != alive_pid {
                        continue; // a report from an earlier incarnation
                    }
                    if h.beats != w.beats {
                        w.beats = h.beats;
                        // When it was sent, not when it was read.
                        let age = Duration::from_nanos(mono_now.saturating_sub(h.sent_ns));
                        w.last_beat = now.checked_sub(age).unwrap_or(now);
                    }
                    match WorkerState::from_code(h.state) {
                        Some(WorkerState::Ready) if w.state == ToolState::Starting => {
                            w.state = ToolState::Ready { pid: h.pid, load_ms: h.load_ms };
                            w.last_beat = now;
                            lines
                                .push(format!("ready {} (pid {}, model loaded in {:.1} ms)", w.tool, h.pid, h.load_ms));
                        }
                        Some(WorkerState::Failed) => {
                            w.state = ToolState::FailedStart(h.message().to_string());
                            announce = Some((h.pid, ProcessState::FailedStart));
                            lines.push(format!("error: worker {} failed to start: {}", w.tool, h.message()));
                        }
                        _ => {}
                    }
                }
                // Exit?
                if let Some(child) = w.child.as_mut()
                    && let Ok(Some(status)) = child.try_wait()
                {
                    let pid = child.id();
                    w.child = None;
                    close_fd(&mut w.pidfd);
                    if !matches!(w.state, ToolState::FailedStart(_)) {
                        announce = Some((pid, ProcessState::Exited));
                    }
                    match &w.state {
                        ToolState::FailedStart(_) => {}
                        _ => {
                            let reason = format!("exited ({status})");
                            lines.push(format!("worker {} {reason}; restarting in {:?}", w.tool, w.backoff));
                            w.state = ToolState::Restarting { at: now + w.backoff, reason };
                        }
                    }
                }
                // Hung? Ready but silent for 3 heartbeats (plus slack for a long call).
                if let ToolState::Ready { pid, .. } = w.state
                    && now.duration_since(w.last_beat) > w.hang_after()
                {
                    lines.push(format!("worker {} (pid {pid}) missed its heartbeats; killing it", w.tool));
                    if let Some(mut child) = w.child.take() {
                        let _ = child.kill();
                        let _ = child.wait();
                    }
                    close_fd(&mut w.pidfd);
                    announce = Some((pid, ProcessState::Exited));
                    w.state = ToolState::Restarting { at: now + w.backoff, reason: "hung".into() };
                }
                // Healthy for a while: forget the backoff.
                if matches!(w.state, ToolState::Ready { .. }) && now.duration_since(w.started) > Duration::from_secs(10)
                {
                    w.backoff = FIRST_BACKOFF;
                }
                if let ToolState::Restarting { at, .. } = w.state
                    && now >= at
                {
                    respawn = true;
                    w.restarts += 1;
                    w.backoff = (w.backoff * 2).min(MAX_BACKOFF);
                }
            }
            for l in lines {
                (self.report)(&l);
            }
            if let Some((pid, state)) = announce {
                self.announce(i, pid, state);
            }
            if respawn {
                let cleaned = ipc::clean_dead_nodes();
                let tool = self.workers[i].tool.clone();
                (self.report)(&format!("restarting {tool} (cleaned {cleaned} dead node(s))"));
                self.spawn(i);
            }
        }
    }

    /// Watch until SIGINT/SIGTERM (or `until` returns true), then stop everything. Between
    /// rounds it blocks until something happens or something is due ([`Supervisor::wait`]).
    pub fn run(&mut self, mut until: impl FnMut() -> bool) {
        while !STOP.load(Ordering::SeqCst) && !until() {
            self.tick();
            self.wait();
        }
        self.shutdown();
    }

    /// The next moment a round of [`Supervisor::tick`] has work without an event: a restart
    /// that is due, a silent worker that then counts as hung, a backoff to forget.
    fn next_due(&self) -> Instant {
        let now = Instant::now();
        let mut due = now + IDLE_WAKE;
        for w in &self.workers {
            let at = match &w.state {
                ToolState::Ready { .. } => {
                    let hang = w.last_beat + w.hang_after() + Duration::from_millis(1);
                    let settled = w.started + Duration::from_secs(10);
                    if w.backoff > FIRST_BACKOFF && settled > now { hang.min(settled) } else { hang }
                }
                ToolState::Restarting { at, .. } => *at,
                ToolState::Starting | ToolState::FailedStart(_) => continue,
            };
            due = due.min(at);
        }
        due
    }

    /// Block until a worker exits (its pidfd), a worker's state changes (the wake event), a
    /// signal arrives, or [`Supervisor::next_due`].
    pub fn wait(&mut self) {
        let timeout = self.next_due().saturating_duration_since(Instant::now());
        let mut fds = Vec::with_capacity(self.workers.len() + 1);
        // SAFETY: the listener's descriptor lives as long as the listener (this call); it is
        // only polled, the listener consumes the wake-ups below.
        fds.push(libc::pollfd {
            fd: unsafe { self.wake.file_descriptor().native_handle() },
            events: libc::POLLIN,
            revents: 0,
        });
        for w in &self.workers {
            if w.pidfd >= 0 {
                fds.push(libc::pollfd { fd: w.pidfd, events: libc::POLLIN, revents: 0 });
            }
        }
        let ts = libc::timespec {
            tv_sec: timeout.as_secs().min(i32::MAX as u64) as libc::time_t,
            tv_nsec: timeout.subsec_nanos() as libc::c_long,
        };
        // SAFETY: valid pollfds and timespec, no signal mask. EINTR (SIGINT/SIGTERM) returns
        // early, which is what the caller wants.
        unsafe { libc::ppoll(fds.as_mut_ptr(), fds.len() as libc::nfds_t, &ts, std::ptr::null()) };
        let _ = self.wake.try_wait(|_| {});
    }

    /// SIGTERM every worker, wait up to 3 s, SIGKILL the rest, clean up their resources.
    pub fn shutdown(&mut self) {
        for w in &mut self.workers {
            if let Some(child) = &w.child {
                // SAFETY: sending a signal to our own child process.
                unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
            }
        }
        let t0 = Instant::now();
        for w in &mut self.workers {
            if let Some(mut child) = w.child.take() {
                loop {
                    match child.try_wait() {
                        Ok(Some(_)) => break,
                        _ if t0.elapsed() > Duration::from_secs(3) => {
                            let _ = child.kill();
                            let _ = child.wait();
                            break;
                        }
                        _ => std::thread::sleep(Duration::from_millis(5)),
                    }
                }
            }
        }
        for i in 0..self.workers.len() {
            self.announce(i, 0, ProcessState::Stopped);
            close_fd(&mut self.workers[i].pidfd);
        }
        self.generation.retire();
        let cleaned = ipc::clean_dead_nodes();
        (self.report)(&format!("stopped {} worker(s); cleaned {cleaned} dead node(s)", self.workers.len()));
    }

    pub fn stack_name(&self) -> &str {
        &self.stack_name
    }
}

impl Drop for Supervisor {
    /// A supervisor let go of without [`Supervisor::shutdown`] still retires its report
    /// generation (a client then takes its looks on the event, which stays correct).
    fn drop(&mut self) {
        self.generation.retire();
    }
}
