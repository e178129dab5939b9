//! The two process entry points of the runtime, as the `drivingagent` binary runs them:
//! `up` (the supervisor of a stack, until SIGINT/SIGTERM) and `worker` (one tool's process,
//! spawned by `up`). They print what a user at the console needs and return the exit code.

use std::ffi::OsStr;
use std::path::Path;
use std::process::ExitCode;
use std::time::Duration;

use drivingagent_schemas::{ModelInspector, load_stack};

use crate::supervisor::{self, Supervisor};
use crate::{WorkerSpec, serve};

/// Validate the stack (each profile against its model through `inspector`), spawn one worker
/// per tool, wait up to `ready_timeout` s for them, then supervise until stopped.
pub fn up(stack_path: &Path, ready_timeout: u64, inspector: &dyn ModelInspector) -> ExitCode {
    supervisor::install_stop_handler();
    let stack = match load_stack(stack_path, Some(inspector)) {
        Ok(s) => s,
        Err(d) => {
            eprintln!("{d}");
            eprintln!("error: stack `{}` is not valid; nothing was started", stack_path.display());
            return ExitCode::FAILURE;
        }
    };
    // Room in /dev/shm for the stack's services, checked before anything is created: iceoryx2
    // writes into each new segment, and on a full tmpfs that write kills the process (SIGBUS).
    let need = crate::worker::shm_estimate(&stack);
    if let Some(free) = crate::ipc::shm_free()
        && free < need
    {
        eprintln!(
            "error: stack `{}` needs about {} KiB of /dev/shm for its services and /dev/shm has {} KiB free; nothing was started (free some, or enlarge it: `mount -o remount,size=… /dev/shm`)",
            stack.stack.value.name,
            need >> 10,
            free >> 10
        );
        return ExitCode::FAILURE;
    }
    let exe = match std::env::current_exe() {
        Ok(e) => e,
        Err(e) => {
            eprintln!("error: cannot find the drivingagent executable: {e}");
            return ExitCode::FAILURE;
        }
    };
    let report: supervisor::Report = Box::new(|line: &str| println!("{line}"));
    let mut sup = match Supervisor::new(&stack, stack_path, exe, report) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::FAILURE;
        }
    };
    let started = sup.start(Duration::from_secs(ready_timeout));
    let ready = sup.states().iter().filter(|(_, s, _)| matches!(s, supervisor::ToolState::Ready { .. })).count();
    match &started {
        Ok(()) => println!("stack {} up: {ready}/{} worker(s) ready", sup.stack_name(), stack.profiles.len()),
        Err(e) => {
            println!("error: {e}; stack {} up with {ready}/{} worker(s) ready", sup.stack_name(), stack.profiles.len())
        }
    }
    sup.run(|| false);
    if started.is_ok() { ExitCode::SUCCESS } else { ExitCode::FAILURE }
}

/// The bridge binary (crate `drivingagent-bridge`), next to the running `drivingagent`.
pub fn bridge_exe() -> Result<std::path::PathBuf, String> {
    let exe = std::env::current_exe()
        .map_err(|e| format!("cannot find the drivingagent executable: {e}"))?
        .with_file_name("drivingagent-bridge");
    if exe.is_file() {
        Ok(exe)
    } else {
        Err(format!(
            "`{}` not found: a remote tool needs the bridge (`cargo build --release -p drivingagent-bridge`, or `cargo build --release --workspace --bins`)",
            exe.display()
        ))
    }
}

/// Replace this process with the bridge binary run with `args` (it keeps the pid, so a
/// supervisor watching it watches the bridge). Returns only on failure, with the exit code.
pub fn exec_bridge(args: &[&std::ffi::OsStr], what: &str) -> ExitCode {
    use std::os::unix::process::CommandExt;
    let exe = match bridge_exe() {
        Ok(e) => e,
        Err(e) => {
            eprintln!("{what}: {e}");
            return ExitCode::from(2);
        }
    };
    let e = std::process::Command::new(&exe).args(args).exec();
    eprintln!("{what}: cannot run `{}`: {e}", exe.display());
    ExitCode::from(2)
}

/// Serve one tool of a stack until SIGTERM or a Stop command (exit code 2 on a bad stack). A
/// remote tool (`worker.remote`) is served by its bridge: this process becomes
/// `drivingagent-bridge local` for it.
pub fn worker(stack_path: &Path, tool: &str) -> ExitCode {
    supervisor::install_stop_handler();
    let spec = match WorkerSpec::load(stack_path, tool) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("worker {tool}: {e}");
            return ExitCode::from(2);
        }
    };
    if spec.settings.remote.is_some() {
        let args = [
            OsStr::new("local"),
            OsStr::new("--stack"),
            stack_path.as_os_str(),
            OsStr::new("--tool"),
            OsStr::new(tool),
        ];
        return exec_bridge(&args, &format!("worker {tool}"));
    }
    match serve(&spec, supervisor::stop_flag()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("worker {tool}: {e}");
            ExitCode::from(2)
        }
    }
}
