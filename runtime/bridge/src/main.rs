//! `drivingagent-bridge`: the two ends of a tool on another host (see the crate's doc).
//!
//! - `local` is what `drivingagent worker` becomes for a remote tool (the supervisor spawns it
//!   like any worker): it serves the tool's iceoryx2 services here and forwards each call.
//! - `remote` is what `drivingagent worker --remote` runs on the other host: the tool's model
//!   in ONNX Runtime, answering the bridge over Zenoh.
//!
//! Exit codes: 0 stopped (SIGTERM, a Stop command), 2 a bad stack or a failed start, 3 the
//! remote went away (the supervisor restarts the bridge, which waits for it again).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, Subcommand};
use drivingagent_bridge::{RemoteEngine, RemoteOpts, serve_remote};
use drivingagent_runtime::supervisor;
use drivingagent_runtime::worker::{WorkerError, serve_with};
use drivingagent_runtime::{WorkerSpec, keep_telemetry_off};

#[derive(Parser)]
#[command(about = "The bridge to a tool on another host (spawned by drivingagent; see `drivingagent worker --remote`)")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Serve a remote tool's services on this host, forwarding every call to its remote worker.
    Local {
        #[arg(long)]
        stack: PathBuf,
        #[arg(long)]
        tool: String,
    },
    /// Run a remote tool's model on this host, for the bridge on the stack's host.
    Remote {
        #[arg(long)]
        stack: PathBuf,
        #[arg(long)]
        tool: String,
        /// The Zenoh endpoint to listen on (default: the stack file's `worker.remote.endpoint`).
        #[arg(long)]
        listen: Option<String>,
        /// Hold every answer back this long (ms): a slow link, for tests and benchmarks
        /// (also `$DRIVINGAGENT_REMOTE_DELAY_MS`, which `drivingagent worker --remote` passes on).
        #[arg(long)]
        delay_ms: Option<u64>,
    },
}

fn main() -> ExitCode {
    keep_telemetry_off();
    supervisor::install_stop_handler();
    match Cli::parse().cmd {
        Cmd::Local { stack, tool } => local(&stack, &tool),
        Cmd::Remote { stack, tool, listen, delay_ms } => {
            let delay_ms = match delay_ms {
                Some(ms) => ms,
                None => match std::env::var("DRIVINGAGENT_REMOTE_DELAY_MS") {
                    Ok(v) => match v.parse() {
                        Ok(ms) => ms,
                        Err(_) => {
                            eprintln!("remote worker {tool}: DRIVINGAGENT_REMOTE_DELAY_MS={v:?} is not a number of ms");
                            return ExitCode::from(2);
                        }
                    },
                    Err(_) => 0,
                },
            };
            let on_ready: Box<dyn FnOnce(&str)> = {
                let tool = tool.clone();
                Box::new(move |listen: &str| println!("remote worker {tool} serving on {listen}"))
            };
            let o = RemoteOpts {
                stack,
                tool: tool.clone(),
                listen,
                delay: Duration::from_millis(delay_ms),
                on_ready: Some(on_ready),
            };
            match serve_remote(o, supervisor::stop_flag()) {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("remote worker {tool}: {e:#}");
                    ExitCode::from(2)
                }
            }
        }
    }
}

fn local(stack_path: &std::path::Path, tool: &str) -> ExitCode {
    // SAFETY: prctl(PR_SET_PDEATHSIG) only sets this process's parent-death signal; `exec` from
    // `drivingagent worker` kept it, this makes sure of it when the bridge is started directly.
    unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) };
    let spec = match WorkerSpec::load(stack_path, tool) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("bridge {tool}: {e}");
            return ExitCode::from(2);
        }
    };
    let traffic = std::sync::Arc::new(std::sync::Mutex::new(None));
    let seen = traffic.clone();
    let r = serve_with(&spec, supervisor::stop_flag(), |spec, stop| {
        let (engine, ms) = RemoteEngine::start(spec, stop)?;
        println!(
            "bridge {tool}: the remote worker at {} (pid {}) serves it; ready in {ms:.0} ms",
            engine.endpoint(),
            engine.hello.pid
        );
        *seen.lock().expect("not poisoned") = Some(engine.traffic.clone());
        Ok((engine, ms))
    });
    if let Some(t) = traffic.lock().expect("not poisoned").as_ref() {
        use std::sync::atomic::Ordering::Relaxed;
        eprintln!(
            "bridge {tool}: {} call(s), {} B sent, {} B received, {} late replies dropped, {} replies joined from pieces, {} call(s) held back while the link was slow",
            t.calls.load(Relaxed),
            t.sent_bytes.load(Relaxed),
            t.received_bytes.load(Relaxed),
            t.late_replies.load(Relaxed),
            t.joined_replies.load(Relaxed),
            t.held_back.load(Relaxed)
        );
    }
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(WorkerError::EngineGone { message, .. }) => {
            eprintln!("bridge {tool}: {message}; ending (the supervisor restarts the bridge)");
            ExitCode::from(3)
        }
        Err(e) => {
            eprintln!("bridge {tool}: {e}");
            ExitCode::from(2)
        }
    }
}
