//! The stack's workers for a kernel-mode run: `drivingagent up <stack>` started as a child
//! process (the supervisor spawns and watches the workers), stopped when dropped.

use std::path::Path;

/// A running supervisor for kernel mode, stopped on drop.
pub struct Workers {
    child: std::process::Child,
    exe: std::path::PathBuf,
    stack: std::path::PathBuf,
    /// Supervisors started after one exited, and when the last one was.
    pub restarts: u32,
    last_restart: Option<std::time::Instant>,
    restarts_in_window: u32,
    /// When [`Workers::watch`] last asked the OS (it is a syscall; a frame needs at most one).
    last_check: std::time::Instant,
}

/// Restarts of the supervisor allowed within [`RESTART_WINDOW`] before the run gives up.
pub const MAX_RESTARTS: u32 = 5;
pub const RESTART_WINDOW: std::time::Duration = std::time::Duration::from_secs(60);

impl Workers {
    /// The `drivingagent` executable: this process when it is that binary, else the one beside
    /// it (a benchmark binary in the same target folder) or one folder up (an integration test
    /// binary, which cargo puts in `target/<profile>/deps/`).
    pub fn drivingagent_exe() -> Result<std::path::PathBuf, String> {
        let exe = std::env::current_exe().map_err(|e| format!("cannot find this executable: {e}"))?;
        if exe.file_stem().is_some_and(|s| s == "drivingagent") {
            return Ok(exe);
        }
        let dir = exe.parent().ok_or("cannot find the drivingagent executable")?;
        let beside = dir.join("drivingagent");
        match dir.parent().map(|up| up.join("drivingagent")) {
            Some(up) if !beside.is_file() && dir.ends_with("deps") && up.is_file() => Ok(up),
            _ => Ok(beside),
        }
    }

    /// Start `drivingagent up <stack>` (`exe` is the drivingagent executable). Readiness is
    /// the client's to wait for ([`drivingagent_runtime::Client::wait_ready`]).
    pub fn start(exe: &Path, stack: &Path) -> Result<Workers, String> {
        Ok(Workers {
            child: Self::spawn(exe, stack)?,
            exe: exe.to_path_buf(),
            stack: stack.to_path_buf(),
            restarts: 0,
            last_restart: None,
            restarts_in_window: 0,
            last_check: std::time::Instant::now(),
        })
    }

    /// The supervisor's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Called once a frame: if the supervisor has exited (killed, crashed), say so on stderr and
    /// start a new one. Its workers exited with it (they get SIGTERM when it dies), so until the
    /// new supervisor's workers are ready every tool is "not ready": inline tools are skipped,
    /// frames get the held fallback (flagged in `frames.csv` as `control_from = fallback`), and
    /// the scheduler uses each tool again once its new worker reports ready. More than
    /// [`MAX_RESTARTS`] restarts within [`RESTART_WINDOW`] end the run with an error.
    /// Returns whether a restart happened.
    pub fn watch(&mut self) -> Result<bool, String> {
        let now = std::time::Instant::now();
        if now.duration_since(self.last_check) < std::time::Duration::from_millis(20) {
            return Ok(false);
        }
        self.last_check = now;
        let status = match self.child.try_wait() {
            // A stop signal to the whole process group (Ctrl-C in a terminal, `timeout`) stops
            // the supervisor too; the run is ending, so it is not started again.
            Ok(Some(_)) if crate::run::stop_requested() => return Ok(false),
            Ok(Some(s)) => s,
            Ok(None) => return Ok(false),
            Err(e) => return Err(format!("cannot watch the supervisor (pid {}): {e}", self.child.id())),
        };
        let recent = self.last_restart.is_some_and(|t| now.duration_since(t) < RESTART_WINDOW);
        if !recent {
            self.restarts_in_window = 0;
        }
        if self.restarts_in_window >= MAX_RESTARTS {
            return Err(format!(
                "the supervisor (pid {}) exited ({status}) for the {}th time within {:?}; giving up",
                self.child.id(),
                MAX_RESTARTS + 1,
                RESTART_WINDOW
            ));
        }
        let old = self.child.id();
        self.child = Self::spawn(&self.exe, &self.stack)?;
        self.restarts += 1;
        self.restarts_in_window += 1;
        self.last_restart = Some(now);
        eprintln!(
            "drivingagent run: the supervisor (pid {old}) exited ({status}); its workers exited with it. Started a new one (pid {}, restart {}): until its workers are ready, inline tools are skipped and frames get the held fallback",
            self.child.id(),
            self.restarts
        );
        Ok(true)
    }

    fn spawn(exe: &Path, stack: &Path) -> Result<std::process::Child, String> {
        let mut cmd = std::process::Command::new(exe);
        cmd.arg("up").arg(stack).stdout(std::process::Stdio::null());
        // SAFETY: prctl is async-signal-safe; the supervisor gets SIGTERM if this process dies
        // (even by SIGKILL), and stops its workers, so nothing of the stack outlives the run.
        unsafe {
            use std::os::unix::process::CommandExt;
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                Ok(())
            });
        }
        cmd.spawn().map_err(|e| format!("cannot start `{} up`: {e}", exe.display()))
    }
}

impl Drop for Workers {
    fn drop(&mut self) {
        // SAFETY: signalling our own child process.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let _ = self.child.wait();
    }
}
