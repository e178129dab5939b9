use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// DrivingAgent: run an autonomous-driving stack of neural agent tools and prove its frame rate.
#[derive(Parser)]
#[command(name = "drivingagent", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Check contract files (profiles, blueprints, latency tables, plans, stacks) and print
    /// every problem with file:line:col; exit code 1 if there is any.
    Validate {
        /// Files or folders (searched recursively for .ron files).
        #[arg(required = true)]
        paths: Vec<PathBuf>,
    },
    /// Start a stack: validate it, spawn one ONNX Runtime worker per tool, keep them alive
    /// (restart on crash or hang) until SIGINT/SIGTERM, then stop everything.
    Up {
        stack: PathBuf,
        /// Seconds to wait for every worker to report ready.
        #[arg(long, default_value_t = 60)]
        ready_timeout: u64,
    },
    /// Serve one tool of a stack (spawned by `up`; runs until SIGTERM or a Stop command).
    Worker {
        #[arg(long)]
        stack: PathBuf,
        #[arg(long)]
        tool: String,
    },
    /// Measure the fixed latency table of a stack on this machine (one forward call per tool,
    /// 1 intra-op thread, median after warm-up) and write it as RON.
    Profile {
        stack: PathBuf,
        #[arg(long, default_value_t = 50)]
        runs: usize,
        #[arg(long, default_value_t = 10)]
        warmup: usize,
        /// Output file (default: the stack's latency table).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Show where ONNX Runtime is loaded from and its version.
    Info {
        /// Print only the ONNX Runtime version.
        #[arg(long)]
        ort_version: bool,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Validate { paths } => {
            let report = drivingagent_cli::validate::validate(&paths);
            for (file, kind) in &report.ok {
                println!("ok    {} ({})", file.display(), kind.struct_name());
            }
            for p in &report.problems {
                eprintln!("error {p}");
            }
            println!("{} file(s) ok, {} problem(s)", report.ok.len(), report.problems.len());
            if report.problems.is_empty() { ExitCode::SUCCESS } else { ExitCode::FAILURE }
        }
        Command::Up { stack, ready_timeout } => drivingagent_cli::up::up(&stack, ready_timeout),
        Command::Worker { stack, tool } => drivingagent_cli::up::worker(&stack, &tool),
        Command::Profile { stack, runs, warmup, out } => {
            match drivingagent_cli::profile::profile(&drivingagent_cli::profile::Opts {
                stack,
                runs: runs.max(1),
                warmup,
                out,
            }) {
                Ok((table, path)) => {
                    println!("wrote {} ({} tools, {})", path.display(), table.entries.len(), table.device);
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("error: {e}");
                    ExitCode::FAILURE
                }
            }
        }
        Command::Info { ort_version } => {
            let found = drivingagent_runtime::onnx::find_library()
                .and_then(|path| drivingagent_runtime::onnx::loaded_version().map(|v| (path, v)));
            match found {
                Ok((_, version)) if ort_version => println!("{version}"),
                Ok((path, version)) => {
                    println!("drivingagent {}", env!("CARGO_PKG_VERSION"));
                    println!("ONNX Runtime {version} from {}", path.display());
                }
                Err(e) => {
                    eprintln!("error: {e}");
                    return ExitCode::FAILURE;
                }
            }
            ExitCode::SUCCESS
        }
    }
}
