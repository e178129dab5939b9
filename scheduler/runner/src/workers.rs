//! The stack's workers for a kernel-mode run: `drivingagent up <stack>` started as a child
//! process (the supervisor spawns and watches the workers), stopped when dropped.

use std::path::Path;

/// A running supervisor for kernel mode, stopped on drop.
pub struct Workers {
    child: std::process::Child,
}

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
        let child = cmd.spawn().map_err(|e| format!("cannot start `{} up`: {e}", exe.display()))?;
        Ok(Workers { child })
    }
}

impl Drop for Workers {
    fn drop(&mut self) {
        // SAFETY: signalling our own child process.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let _ = self.child.wait();
    }
}
