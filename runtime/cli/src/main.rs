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
    }
}
