//! `drivingagent-bench`: the benchmark programs behind `bench/run_all.sh`. Each subcommand
//! writes its report section (Markdown + SVG) into `--out` and its raw data into `--data`.

mod closed;
mod design;
mod fanout;
mod fuzz;
mod idle;
mod learned;
mod monolith;
mod peers;
mod reliability;
mod sched;
mod stack;
mod stats;
mod svg;
mod timeline;
mod transport;
mod world;
mod zenoh;

use std::path::PathBuf;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "drivingagent-bench", about = "DrivingAgent benchmarks")]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

/// Where a benchmark writes: its report section (Markdown + SVG) and its raw data.
#[derive(clap::Args)]
struct Dirs {
    #[arg(long, default_value = "bench/report")]
    out: PathBuf,
    #[arg(long, default_value = "bench/report/data")]
    data: PathBuf,
}

/// The stack a benchmark runs (the reference stack `run_all.sh` builds).
#[derive(clap::Args)]
struct OnStack {
    #[arg(long, default_value = ".cache/reference/stack.ron")]
    stack: PathBuf,
}

#[derive(Subcommand)]
enum Cmd {
    /// Call round trip through an ORT worker vs in-process ORT, bare iceoryx2 and a Unix socket.
    Transport {
        #[command(flatten)]
        dirs: Dirs,
        #[arg(long)]
        quick: bool,
    },
    /// The reference world's baselines on the val split (expert, constant velocity, stop).
    World {
        #[command(flatten)]
        dirs: Dirs,
        #[arg(long)]
        quick: bool,
    },
    /// Train the reference stacks A and B on the world and measure their quality gradient.
    Stack {
        #[command(flatten)]
        dirs: Dirs,
        /// Where trained weights and exported models are cached.
        #[arg(long, default_value = ".cache/models")]
        cache: PathBuf,
        #[arg(long)]
        quick: bool,
    },
    /// The scheduling agent: speed–accuracy per policy and FPS requirement, FPS stability, tool
    /// invocations, scheduler overhead, control-path latency with a background refresh.
    Scheduler {
        #[command(flatten)]
        dirs: Dirs,
        #[command(flatten)]
        on: OnStack,
        #[arg(long)]
        quick: bool,
    },
    /// The design agent on the reference stack (the paper's Table 2), then the scheduler on
    /// each extended stack.
    Design {
        #[command(flatten)]
        dirs: Dirs,
        #[command(flatten)]
        on: OnStack,
        #[arg(long, default_value = ".cache/models")]
        cache: PathBuf,
        #[arg(long)]
        quick: bool,
    },
    /// Hostile input: a seeded mutation loop over real inputs of every parser that takes
    /// bytes from outside (contract files, wire samples, model answers, ONNX, nuScenes tables,
    /// completions) and over commands to a live worker.
    Fuzz {
        #[command(flatten)]
        dirs: Dirs,
        /// Executions per in-memory target (file-based targets run a hundredth).
        #[arg(long, default_value_t = 1_000_000)]
        execs: u64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Reliability: faults injected into a kernel-mode run (workers killed or hung, the
    /// supervisor killed) and a soak run sampling memory, descriptors, threads and /dev/shm.
    Reliability {
        #[command(flatten)]
        dirs: Dirs,
        #[command(flatten)]
        on: OnStack,
        #[arg(long)]
        quick: bool,
        /// Soak length (minutes; 0 skips the soak).
        #[arg(long, default_value_t = 10.0)]
        minutes: f64,
    },
    /// A timeline of kernel-mode frames from `run --trace` (SVG Gantt), and what the
    /// diagnostics service and a reader of it cost the control path.
    Timeline {
        #[command(flatten)]
        dirs: Dirs,
        #[command(flatten)]
        on: OnStack,
        #[arg(long)]
        quick: bool,
    },
    /// The control path with the long-tail proposer on another host over the bridge, beside it
    /// local (a part of `scheduler`, alone): the markdown on stdout, its CSV in the data dir.
    RemoteTool {
        #[command(flatten)]
        dirs: Dirs,
        #[command(flatten)]
        on: OnStack,
        /// 400 frames instead of 3000.
        #[arg(long)]
        quick: bool,
    },
    /// The runtime's cost over a monolith alone (a part of `scheduler`): stack A's inline chain
    /// through the workers vs the same models chained in one process, every waiting mode; the
    /// markdown table on stdout.
    Monolith {
        #[command(flatten)]
        on: OnStack,
        /// 300 frames instead of 2000.
        #[arg(long)]
        quick: bool,
    },
    /// CPU used by a supervisor and 4 idle workers.
    Idle {
        #[command(flatten)]
        dirs: Dirs,
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
    },
    /// (internal) the bare iceoryx2 echo peer.
    Echo {
        #[arg(long)]
        id: String,
        #[arg(long, value_enum)]
        mode: EchoMode,
        #[arg(long)]
        full_reply: bool,
    },
    /// (internal) the Unix-socket model server.
    UdsServer {
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        socket: PathBuf,
        /// Busy-poll a non-blocking socket instead of blocking in the kernel.
        #[arg(long)]
        spin: bool,
    },
}

/// How the bare echo peer waits for a request.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum EchoMode {
    /// Busy-poll.
    Spin,
    /// Block on the wake-up event.
    Blocking,
}

fn main() -> anyhow::Result<()> {
    // Before any thread: the stacks and in-process models this starts inherit it.
    drivingagent_runtime::keep_telemetry_off();
    match Cli::parse().command {
        Cmd::Transport { dirs: Dirs { out, data }, quick } => transport::run(&transport::Opts { out, data, quick }),
        Cmd::Stack { dirs: Dirs { out, data }, cache, quick } => stack::bench(&stack::Opts { out, data, cache, quick }),
        Cmd::World { dirs: Dirs { out, data }, quick } => world::run(&world::Opts { out, data, quick }),
        Cmd::Scheduler { dirs: Dirs { out, data }, on: OnStack { stack }, quick } => {
            sched::bench(&sched::Opts { out, data, stack, quick })
        }
        Cmd::Design { dirs: Dirs { out, data }, on: OnStack { stack }, cache, quick } => {
            design::bench(&design::Opts { out, data, stack, cache, quick })
        }
        Cmd::Fuzz { dirs: Dirs { out, data }, execs, seed } => fuzz::bench(&fuzz::Opts { out, data, execs, seed }),
        Cmd::Reliability { dirs: Dirs { out, data }, on: OnStack { stack }, quick, minutes } => {
            reliability::bench(&reliability::Opts { out, data, stack, quick, soak_minutes: minutes })
        }
        Cmd::Timeline { dirs: Dirs { out, data }, on: OnStack { stack }, quick } => {
            timeline::bench(&timeline::Opts { out, data, stack, quick })
        }
        Cmd::RemoteTool { dirs: Dirs { out, data }, on: OnStack { stack }, quick } => {
            std::fs::create_dir_all(&data)?;
            print!("{}", sched::remote_control_path(&sched::Opts { out, data, stack, quick })?);
            Ok(())
        }
        Cmd::Monolith { on: OnStack { stack }, quick } => {
            print!("{}", monolith::section(&stack, quick)?);
            Ok(())
        }
        Cmd::Idle { dirs: Dirs { out, data }, seconds } => idle::run(&idle::Opts { out, data, seconds }),
        Cmd::Echo { id, mode, full_reply } => peers::echo_server(&id, mode == EchoMode::Blocking, full_reply),
        Cmd::UdsServer { model, socket, spin } => peers::uds_server(&model, &socket, spin),
    }
}
