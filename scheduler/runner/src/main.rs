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
    /// With `--remote`: serve a remote tool (`worker.remote` in the stack file) on this host,
    /// to the bridge on the stack's host, over Zenoh (runs `drivingagent-bridge remote`).
    Worker {
        #[arg(long)]
        stack: PathBuf,
        #[arg(long)]
        tool: String,
        /// This is the other host: serve the tool to the stack's bridge over Zenoh.
        #[arg(long)]
        remote: bool,
        /// With `--remote`: the Zenoh endpoint to listen on (default: the stack file's
        /// `worker.remote.endpoint`), e.g. `tcp/0.0.0.0:7447`.
        #[arg(long, requires = "remote")]
        listen: Option<String>,
    },
    /// Measure the fixed latency table of a stack on this machine (one forward call per tool,
    /// 1 intra-op thread, median after warm-up) and write it as RON.
    Profile {
        stack: PathBuf,
        #[arg(long, default_value_t = 50)]
        runs: usize,
        #[arg(long, default_value_t = 10)]
        warmup: usize,
        /// Output file (default: the stack's latency table, which is only replaced when it
        /// was measured on this machine, or with --force).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Replace the stack's latency table even if it is another device's.
        #[arg(long)]
        force: bool,
    },
    /// Train (or load from the cache) the reference stacks A and B on the world and write the
    /// reference stack: per-tool ONNX models, profiles, blueprint, stack file, latency table.
    Reference {
        /// Output folder.
        #[arg(long, default_value = ".cache/reference")]
        out: PathBuf,
        /// Training cache folder.
        #[arg(long, default_value = ".cache/models")]
        cache: PathBuf,
        /// How much training.
        #[arg(long, value_enum, default_value_t = drivingagent_stack::reference::Size::Full)]
        size: drivingagent_stack::reference::Size,
    },
    /// Run the scheduling agent over a stream and publish one control output per frame.
    Run {
        stack: PathBuf,
        /// world[:train|val[:A..B]], longtail|instruction:train|val:A..B (the world's slices),
        /// recording:PATH or nuscenes:DIR.
        #[arg(long, default_value = "world:val")]
        source: String,
        /// The plan policy (default: the stack file's).
        #[arg(long, value_enum)]
        policy: Option<drivingagent_scheduler::policy::PolicyKind>,
        /// The learned policy's model (with --policy learned): DIR/policy.onnx from train-policy.
        #[arg(long)]
        policy_model: Option<PathBuf>,
        /// The FPS requirement ("require N FPS"; default: the stack file's).
        #[arg(long)]
        fps: Option<f64>,
        /// Charge each plan-policy decision this many ms of theoretical compute, e.g. 651.45
        /// for the paper's scheduler LLM (default: each decision's measured wall time, the
        /// round trip for llm). A fixed charge makes theoretical mode byte-identical.
        #[arg(long, value_name = "MS")]
        policy_latency_ms: Option<f64>,
        /// Give each periodic refresh the plan leaves without a phase one, chosen to make
        /// theoretical FPS per frame most even (default: due `period_frames` after its last run).
        #[arg(long)]
        stagger: bool,
        /// Run through the stack's workers (started here) instead of in-process theoretical mode.
        #[arg(long)]
        kernel: bool,
        /// Charge this latency table (default: the stack's).
        #[arg(long)]
        latency: Option<PathBuf>,
        /// Folder for frames.csv, timing.csv, summary.md.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Pace the replay to event time (default: as fast as possible).
        #[arg(long)]
        realtime: bool,
        /// Pace the replay at this many frames a second of wall time (a sensor's rate) instead.
        #[arg(long, value_name = "HZ")]
        rate: Option<f64>,
        /// Replay the source again from its start each time it ends (a soak run; stop it with
        /// --max-frames or Ctrl-C).
        #[arg(long)]
        repeat: bool,
        /// OpenAI-compatible endpoint for the llm policy, e.g. http://127.0.0.1:8080/v1.
        #[arg(long)]
        llm_endpoint: Option<String>,
        #[arg(long, default_value = "default")]
        llm_model: String,
        #[arg(long, default_value_t = 5000)]
        llm_timeout_ms: u64,
        /// Stop after this many frames.
        #[arg(long)]
        max_frames: Option<usize>,
        /// Publish each frame's control output on da/<stack>/control (always with --source iceoryx).
        #[arg(long)]
        publish_control: bool,
        /// Drive the world's ego with the control output (Bench2Drive closed loop; world and
        /// slice sources only): per route driving score, completion and every infraction.
        #[arg(long)]
        closed_loop: bool,
        /// With --source iceoryx: end after this many seconds without a frame.
        #[arg(long, default_value_t = 10.0)]
        idle_s: f64,
        /// Write the run as a Chrome trace-event JSON file (open it in ui.perfetto.dev or
        /// chrome://tracing): each frame's phases, inline calls and dispatches on the scheduler
        /// thread, and every call each worker process served, on one clock, with frame ids.
        #[arg(long)]
        trace: Option<PathBuf>,
        /// Publish a diagnostics snapshot (JSON) on da/<stack>/diagnostics this many times a
        /// second, for `drivingagent top`; 0 turns it off.
        #[arg(long, default_value_t = drivingagent_runner::diag::DIAG_HZ)]
        diagnostics_hz: f64,
    },
    /// Train the learned plan policy on the world's train split: supervised on the zero-shot
    /// policy's plans (π_ref), then GRPO with the paper's hybrid reward; writes DIR/policy.onnx
    /// (use with `run --policy learned --policy-model DIR/policy.onnx`), a checkpoint it
    /// resumes from, its settings and the rollouts as JSON Lines for TRL.
    TrainPolicy {
        stack: PathBuf,
        /// Train scenes A..B.
        #[arg(long, default_value = "0..20")]
        scenes: String,
        /// GRPO settings (RON; missing fields take their defaults).
        #[arg(long)]
        settings: Option<PathBuf>,
        /// Charge this latency table (default: the stack's).
        #[arg(long)]
        latency: Option<PathBuf>,
        #[arg(long, default_value = ".cache/policy")]
        out: PathBuf,
    },
    /// The design agent: read the stack's white-box interface, find the capabilities that do
    /// not reach its planner, and for each write a spec, generate and verify modules, train them
    /// against the frozen host (probe, then full), admit them through the quality + latency
    /// gate and export each admitted one as ONNX + profile + a new stack file. Writes
    /// OUT/design-log.jsonl as it goes and resumes from it.
    Design {
        stack: PathBuf,
        /// Design only for these gaps (by name, external field, tag or recipe; repeatable).
        #[arg(long)]
        gap: Vec<String>,
        /// The module generator: the built-in family grammar, or a chat model choosing in it.
        #[arg(long, value_enum, default_value_t = GeneratorArg::Builtin)]
        generator: GeneratorArg,
        /// `--generator llm`: an OpenAI-compatible endpoint, e.g. http://127.0.0.1:8080/v1.
        #[arg(long)]
        llm_endpoint: Option<String>,
        #[arg(long, default_value = "default")]
        llm_model: String,
        #[arg(long, default_value_t = 60000)]
        llm_timeout_ms: u64,
        #[arg(long, default_value = ".cache/design")]
        out: PathBuf,
        /// How much world and training.
        #[arg(long, value_enum, default_value_t = drivingagent_designer::DesignSize::Full)]
        size: drivingagent_designer::DesignSize,
        #[arg(long, default_value_t = 7)]
        seed: u64,
        /// Design rounds per gap.
        #[arg(long, default_value_t = 2)]
        rounds: usize,
        /// Training cache folder.
        #[arg(long, default_value = ".cache/models")]
        cache: PathBuf,
    },
    /// Write the stream a run of SOURCE would see, as NumPy files a program outside the project
    /// can replay (the Python client's example does): OUT/<stream field>.npy `[N, <shape>]`
    /// f32, OUT/frame_id.npy, OUT/event_time_ns.npy, OUT/first_of_scene.npy, OUT/contract.json.
    ExportStream {
        stack: PathBuf,
        /// world[:train|val[:A..B]], recording:PATH or nuscenes:DIR
        #[arg(long, default_value = "world:val:0..3")]
        source: String,
        #[arg(long)]
        out: PathBuf,
        /// Stop after this many frames.
        #[arg(long)]
        max_frames: Option<usize>,
    },
    /// Write world scenes as a nuScenes dataset that the official devkit loads unchanged:
    /// `NuScenes(version="v1.0-drivingagent", dataroot=OUT)`.
    ExportNuscenes {
        /// The world split.
        #[arg(long, value_enum, default_value_t = SplitArg::Val)]
        split: SplitArg,
        /// Scenes A..B of the split (default: all).
        #[arg(long)]
        scenes: Option<String>,
        /// The dataroot to write (tables under OUT/v1.0-drivingagent/).
        #[arg(long)]
        out: PathBuf,
    },
    /// Print the frame and control contract of a stack for an external simulator: service
    /// names and settings, the wire header's fields and offsets, flag and dtype values, every
    /// stream field with its full shape, the control output's layout, start order.
    Describe {
        stack: PathBuf,
        /// JSON instead of Markdown tables.
        #[arg(long)]
        json: bool,
    },
    /// A live view of a running stack (like htop): per tool its state, calls, failures,
    /// restarts, in flight, last and p99 service time; the active plan and who wrote it;
    /// predicted vs measured FPS; the memory bank's field ages — read from the diagnostics
    /// service `drivingagent run` publishes. `q` quits.
    Top {
        stack: PathBuf,
        /// Print one snapshot as text and exit (waits up to --timeout-s for it).
        #[arg(long)]
        once: bool,
        #[arg(long, default_value_t = 10.0)]
        timeout_s: f64,
    },
    /// Show where ONNX Runtime is loaded from and its version.
    Info {
        /// Print only the ONNX Runtime version.
        #[arg(long)]
        ort_version: bool,
    },
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum GeneratorArg {
    /// Gates, FiLM and concept bottlenecks from the typed family grammar.
    Builtin,
    /// A chat model behind an OpenAI-compatible endpoint chooses families and sizes
    /// (`--llm-endpoint`); the modules are built, verified and gated as the built-in ones.
    Llm,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum SplitArg {
    Train,
    Val,
}

fn main() -> ExitCode {
    // Before any thread: the workers and in-process models this starts inherit it.
    drivingagent_runtime::keep_telemetry_off();
    let cli = Cli::parse();
    // Library diagnostics (a disabled tool, a transport hiccup) go to stderr through
    // `tracing`; RUST_LOG chooses how much (default: warnings and errors).
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .init();
    match cli.command {
        Command::Validate { paths } => {
            let report = drivingagent_schemas::validate::validate(&paths, &drivingagent_nn::OnnxInspector);
            for (file, kind) in &report.ok {
                println!("ok    {} ({})", file.display(), kind.struct_name());
            }
            for p in &report.problems {
                eprintln!("error {p}");
            }
            println!("{} file(s) ok, {} problem(s)", report.ok.len(), report.problems.len());
            if report.problems.is_empty() { ExitCode::SUCCESS } else { ExitCode::FAILURE }
        }
        Command::Up { stack, ready_timeout } => {
            drivingagent_runtime::up::up(&stack, ready_timeout, &drivingagent_nn::OnnxInspector)
        }
        Command::Worker { stack, tool, remote: false, .. } => drivingagent_runtime::up::worker(&stack, &tool),
        Command::Worker { stack, tool, remote: true, listen } => {
            let mut args: Vec<std::ffi::OsString> =
                vec!["remote".into(), "--stack".into(), stack.into_os_string(), "--tool".into(), tool.clone().into()];
            if let Some(l) = listen {
                args.extend(["--listen".into(), l.into()]);
            }
            let args: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_os_str()).collect();
            drivingagent_runtime::up::exec_bridge(&args, &format!("worker --remote {tool}"))
        }
        Command::Profile { stack, runs, warmup, out, force } => {
            match drivingagent_runtime::profile::profile(&drivingagent_runtime::profile::Opts {
                stack,
                runs: runs.max(1),
                warmup,
                out,
                force,
            }) {
                Ok((table, path)) => {
                    for e in &table.entries {
                        eprintln!("  {:<32} {:>10.4} ms", e.tool, e.latency_ms);
                    }
                    println!("wrote {} ({} tools, {})", path.display(), table.entries.len(), table.device);
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("error: {e}");
                    ExitCode::FAILURE
                }
            }
        }
        Command::Reference { out, cache, size } => {
            use drivingagent_stack::reference::{train_stacks, write_reference};
            match train_stacks(size, &cache).and_then(|s| write_reference(&out, &s)) {
                Ok(path) => {
                    println!("wrote {}", path.display());
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("error: {e}");
                    ExitCode::FAILURE
                }
            }
        }
        Command::Run {
            stack,
            source,
            policy,
            policy_model,
            fps,
            policy_latency_ms,
            stagger,
            kernel,
            latency,
            out,
            realtime,
            rate,
            repeat,
            llm_endpoint,
            llm_model,
            llm_timeout_ms,
            max_frames,
            publish_control,
            closed_loop,
            idle_s,
            trace,
            diagnostics_hz,
        } => {
            use drivingagent_runner::{Mode, RunOpts, Source, run, summary_md};
            let source = match Source::parse(&source) {
                Ok(Source::Iceoryx { .. }) => {
                    Source::Iceoryx { idle: std::time::Duration::from_secs_f64(idle_s.max(0.0)) }
                }
                Ok(s) => s,
                Err(e) => {
                    eprintln!("error: {e}");
                    return ExitCode::from(2);
                }
            };
            let mut opts = RunOpts::new(stack, source);
            opts.policy = policy;
            opts.policy_model = policy_model;
            opts.fps = fps;
            opts.policy_latency_ms = policy_latency_ms;
            opts.stagger_phases = stagger;
            opts.mode = if kernel { Mode::Kernel } else { Mode::Theoretical };
            opts.latency = latency;
            opts.out = out;
            opts.realtime = realtime;
            opts.rate_hz = rate;
            opts.repeat = repeat;
            opts.max_frames = max_frames;
            opts.publish_control = publish_control;
            opts.closed_loop = closed_loop;
            opts.trace = trace;
            opts.diagnostics_hz = diagnostics_hz;
            opts.llm = llm_endpoint.map(|endpoint| drivingagent_scheduler::llm::LlmSettings {
                endpoint,
                model: llm_model,
                timeout: std::time::Duration::from_millis(llm_timeout_ms),
            });
            // SIGINT / SIGTERM end the run cleanly: logs flushed, summary written, the
            // supervisor it started (and so its workers) stopped.
            drivingagent_runtime::supervisor::install_stop_handler();
            match run(&opts) {
                Ok(r) => {
                    print!("{}", summary_md(&r));
                    if r.rejected_frames > 0 {
                        println!("{} input frame(s) rejected (see stderr)", r.rejected_frames);
                    }
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("error: {e}");
                    ExitCode::FAILURE
                }
            }
        }
        Command::TrainPolicy { stack, scenes, settings, latency, out } => {
            let range = match drivingagent_runner::Source::parse(&format!("world:train:{scenes}")) {
                Ok(drivingagent_runner::Source::World { scenes, .. }) => scenes,
                Ok(_) => unreachable!("a world source"),
                Err(e) => {
                    eprintln!("error: {e}");
                    return ExitCode::from(2);
                }
            };
            let result = drivingagent_runner::train::load_settings(settings.as_ref()).and_then(|s| {
                drivingagent_runner::train::train_policy(&stack, latency.as_deref(), range, &s, &out, true)
            });
            match result {
                Ok(r) => {
                    println!(
                        "wrote {} ({} groups{}; π_ref from {} {} plans; calibration anchors ({:.2} FPS, {:.4}) and ({:.2} FPS, {:.4}); mean group reward per epoch {:?})",
                        r.model.display(),
                        r.groups,
                        r.resumed_at.map_or(String::new(), |g| format!(", resumed at group {g}")),
                        r.sft_samples,
                        r.reference.label(),
                        r.anchors.a.fps,
                        r.anchors.a.quality,
                        r.anchors.c.fps,
                        r.anchors.c.quality,
                        r.epoch_reward
                    );
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("error: {e}");
                    ExitCode::FAILURE
                }
            }
        }
        Command::Design {
            stack,
            gap,
            generator,
            llm_endpoint,
            llm_model,
            llm_timeout_ms,
            out,
            size,
            seed,
            rounds,
            cache,
        } => {
            let chat = match (generator, llm_endpoint) {
                (GeneratorArg::Builtin, _) => None,
                (GeneratorArg::Llm, Some(endpoint)) => Some(drivingagent_runner::design::EndpointChat {
                    endpoint,
                    model: llm_model,
                    timeout: std::time::Duration::from_millis(llm_timeout_ms),
                }),
                (GeneratorArg::Llm, None) => {
                    eprintln!(
                        "error: --generator llm needs --llm-endpoint (an OpenAI-compatible endpoint, e.g. http://127.0.0.1:8080/v1)"
                    );
                    return ExitCode::from(2);
                }
            };
            let opts = drivingagent_designer::DesignOptions {
                stack,
                out,
                gaps: gap,
                size,
                seed,
                rounds,
                progress: true,
                cache,
            };
            let chat = chat.as_ref().map(|c| c as &dyn drivingagent_designer::llm::Chat);
            match drivingagent_designer::design_with(&opts, &drivingagent_runner::design::OrtProbe, chat) {
                Ok(r) => {
                    print!("{}", drivingagent_runner::design::summary(&r));
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("error: {e}");
                    ExitCode::FAILURE
                }
            }
        }
        Command::ExportNuscenes { split, scenes, out } => {
            let split = match split {
                SplitArg::Train => drivingagent_world::scene::Split::Train,
                SplitArg::Val => drivingagent_world::scene::Split::Val,
            };
            let spec = format!(
                "world:{}{}",
                if matches!(split, drivingagent_world::scene::Split::Train) { "train" } else { "val" },
                scenes.map(|r| format!(":{r}")).unwrap_or_default()
            );
            let range = match drivingagent_runner::Source::parse(&spec) {
                Ok(drivingagent_runner::Source::World { scenes, .. })
                    if scenes.end <= split.scenes() && scenes.start < scenes.end =>
                {
                    scenes
                }
                Ok(_) => {
                    eprintln!("error: --scenes must be A..B with A < B <= {}", split.scenes());
                    return ExitCode::from(2);
                }
                Err(e) => {
                    eprintln!("error: {e}");
                    return ExitCode::from(2);
                }
            };
            let specs: Vec<_> = range.map(|i| drivingagent_world::scene::scene(split, i)).collect();
            match drivingagent_world::nuscenes::write_dataset(&out, &specs) {
                Ok(tables) => {
                    println!(
                        "wrote {} scene(s) to {} (load with NuScenes(version=\"{}\", dataroot=\"{}\"))",
                        specs.len(),
                        tables.display(),
                        drivingagent_world::nuscenes::VERSION,
                        out.display()
                    );
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("error: cannot write `{}`: {e}", out.display());
                    ExitCode::FAILURE
                }
            }
        }
        Command::ExportStream { stack, source, out, max_frames } => {
            let source = match drivingagent_runner::Source::parse(&source) {
                Ok(drivingagent_runner::Source::Iceoryx { .. }) => {
                    eprintln!("error: export-stream records a world, recording or nuScenes source, not iceoryx");
                    return ExitCode::from(2);
                }
                Ok(s) => s,
                Err(e) => {
                    eprintln!("error: {e}");
                    return ExitCode::from(2);
                }
            };
            match drivingagent_runner::export_stream::export_stream(&stack, &source, &out, max_frames) {
                Ok(n) => {
                    println!("wrote {n} frame(s) to {}", out.display());
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("error: {e}");
                    ExitCode::FAILURE
                }
            }
        }
        Command::Top { stack, once, timeout_s } => {
            let r = if once {
                drivingagent_runner::top::once(&stack, std::time::Duration::from_secs_f64(timeout_s.max(0.0)))
            } else {
                drivingagent_runner::top::live(&stack)
            };
            match r {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("error: {e}");
                    ExitCode::FAILURE
                }
            }
        }
        Command::Describe { stack, json } => match drivingagent_runner::describe::contract(&stack) {
            Ok(c) => {
                if json {
                    println!("{}", serde_json::to_string_pretty(&c).expect("a JSON value"));
                } else {
                    print!("{}", drivingagent_runner::describe::markdown(&c));
                }
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::FAILURE
            }
        },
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
