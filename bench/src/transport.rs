//! The transport benchmark: call round trip through an ORT worker, against the same model run
//! in-process, a bare iceoryx2 ping-pong and a Unix-socket call that copies; plus a 3-tool chain.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow};
use drivingagent_runtime::supervisor::Supervisor;
use drivingagent_runtime::{Client, ClientSettings, Input, OrtModel};
use drivingagent_schemas::{DType, load_stack};
use ort::value::TensorRef;

use crate::peers::{BareClient, UdsClient};
use crate::stats::{Laps, Recorder, Summary, human_bytes, us};
use crate::svg::{Series, loglog};
use drivingagent_nn::fixtures::{Kind, StackOpts, ToolDef, WALK_BYTES, write_stack};

pub struct Opts {
    pub out: PathBuf,
    pub data: PathBuf,
    pub quick: bool,
}

const SIZES: [usize; 5] = [8, 4 << 10, 256 << 10, 4 << 20, 16 << 20];
const T: Duration = Duration::from_secs(10);

/// Warm-up calls before timing: enough to cycle through every sample of a publisher's pool
/// once, so first-touch page faults of fresh shared memory are not timed.
fn warmup(iters: usize) -> usize {
    (iters / 10).max(48)
}

fn iterations(bytes: usize, quick: bool) -> usize {
    let n = match bytes {
        b if b <= 256 << 10 => 2000,
        b if b <= 4 << 20 => 300,
        _ => 100,
    };
    if quick { (n / 10).max(20) } else { n }
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Mode {
    Spin,
    Block,
    /// The defaults: spin 50 µs; the client blocks until shortly before the expected reply.
    Adaptive,
}

impl Mode {
    const ALL: [Mode; 3] = [Mode::Spin, Mode::Block, Mode::Adaptive];

    fn name(self) -> &'static str {
        match self {
            Mode::Spin => "spin",
            Mode::Block => "blocking",
            Mode::Adaptive => "adaptive",
        }
    }
}

struct Row {
    mode: Mode,
    kind: Kind,
    bytes: usize,
    ours: Summary,
    ours_written: Summary,
    inproc: Summary,
    /// The worker's ORT time per call.
    compute: Summary,
    copy_us: f64,
    /// Per call: round trip − the worker's own ORT time for that call.
    per_call_overhead: Summary,
    /// Per call: the worker's service time (command received → reply header written) − its ORT
    /// time: drain, checks, loaning and publishing the reply.
    worker_side: Summary,
    /// Per call: round trip − the worker's service time: the command's and the reply's trips
    /// and the two sides' waiting.
    wire: Summary,
    bare: Summary,
    bare_written: Summary,
    /// Bare round trip with the peer waiting the model's time, minus that time.
    bare_waiting: Summary,
    /// Bare round trip with the peer reading the whole ping in place before it answers, minus
    /// its reading time: the bare transport after the same walk through the payload (and the
    /// same cache eviction) as the model's.
    bare_reading: Summary,
    uds: Option<Summary>,
}

impl Row {
    /// Round trip p50 − in-process run p50 (the definition; noisy where compute dominates).
    fn overhead(&self) -> f64 {
        self.ours.p50 - self.inproc.p50
    }
    /// Per-call overhead p50: each call's round trip − that call's ORT time in the worker.
    fn call_overhead(&self) -> f64 {
        self.per_call_overhead.p50
    }
    fn uds_overhead(&self) -> Option<f64> {
        self.uds.map(|u| u.p50 - self.inproc.p50)
    }
}

fn pin_self(core: usize) {
    let _ = drivingagent_runtime::worker::pin_to_cores(&[core]);
}

/// Cores for (client, worker): apart when the machine has two or more.
fn cores() -> (Vec<usize>, Vec<usize>) {
    // Online CPUs, not this process's affinity (which shrinks once it is pinned).
    let n = drivingagent_runtime::worker::online_cores();
    if n >= 2 { (vec![0], vec![1]) } else { (vec![], vec![]) }
}

/// Pin the child `cmd` will start to `core` (before it execs).
pub(crate) fn pin_child(cmd: &mut Command, core: usize) {
    // SAFETY: sched_setaffinity in the child before exec only touches the child.
    unsafe {
        use std::os::unix::process::CommandExt;
        cmd.pre_exec(move || {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(core, &mut set);
            libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
            Ok(())
        });
    }
}

fn spawn_peer(args: &[&str], pin: &[usize]) -> Result<Child> {
    let exe = std::env::current_exe()?;
    let mut cmd = Command::new(exe);
    cmd.args(args);
    if let Some(&core) = pin.first() {
        pin_child(&mut cmd, core);
    }
    Ok(cmd.spawn()?)
}

/// A supervisor in this process for the stack at `path`, started (every worker ready), its
/// report lines kept for the benchmark's log (and for the error when it does not start).
pub(crate) fn start_supervised(
    stack: &drivingagent_schemas::LoadedStack,
    path: &std::path::Path,
) -> Result<(Supervisor, std::rc::Rc<std::cell::RefCell<String>>)> {
    let lines = std::rc::Rc::new(std::cell::RefCell::new(String::new()));
    let sink = lines.clone();
    let mut sup = Supervisor::new(
        stack,
        path,
        drivingagent_exe()?,
        Box::new(move |l: &str| sink.borrow_mut().push_str(&format!("{l}\n"))),
    )
    .map_err(|e| anyhow!(e))?;
    sup.start(Duration::from_secs(60)).map_err(|e| anyhow!("{e}\n{}", lines.borrow()))?;
    Ok((sup, lines))
}

pub(crate) fn drivingagent_exe() -> Result<PathBuf> {
    let exe = std::env::current_exe()?.with_file_name("drivingagent");
    if exe.is_file() {
        Ok(exe)
    } else {
        Err(anyhow!("`{}` not found: build the workspace binaries first", exe.display()))
    }
}

fn pattern(n: usize) -> Vec<f32> {
    (0..n).map(|i| ((i % 19) as f32) - 9.0).collect()
}

/// One tool of `kind` in its own stack, waiting in `mode`.
fn start_single(tmp: &Path, mode: Mode, kind: Kind, log: &mut String) -> Result<Running> {
    eprintln!("transport: {} {}", mode.name(), kind.name());
    let dir = tmp.join(format!("{}-{}", mode.name(), kind.name()));
    let tools = [ToolDef { name: kind.name().into(), kind, input_field: "x".into(), output_field: "y".into() }];
    start(&dir, &format!("bench{}{}{}", std::process::id(), mode.name(), kind.name()), &tools, mode, log)
}

/// A running single-stack setup: supervisor (in this process), client.
struct Running {
    sup: Supervisor,
    client: Client,
    dir: PathBuf,
}

fn start(dir: &Path, name: &str, tools: &[ToolDef], mode: Mode, log: &mut String) -> Result<Running> {
    let (_, worker_cores) = cores();
    let spin_us = match mode {
        Mode::Spin => 2_000_000,
        Mode::Block => 0,
        Mode::Adaptive => 50,
    };
    let opts = StackOpts { spin_us, cpu_pin: worker_cores, ..Default::default() };
    let path = write_stack(dir, name, tools, &opts)?;
    let stack = load_stack(&path, None).map_err(|d| anyhow!("{d}"))?;
    let (sup, lines) = start_supervised(&stack, &path)?;
    let settings = match mode {
        Mode::Spin => ClientSettings { spin: Duration::from_secs(2), ..Default::default() },
        Mode::Block => ClientSettings { spin: Duration::ZERO, wake_before_reply: false, ..Default::default() },
        Mode::Adaptive => ClientSettings::default(),
    };
    let mut client = Client::connect(&stack, settings)?;
    client.wait_ready(Duration::from_secs(30))?;
    log.push_str(&lines.borrow());
    Ok(Running { sup, client, dir: dir.to_path_buf() })
}

fn inproc(model: &mut OrtModel, data: &[f32], iters: usize) -> Result<Summary> {
    let mut r = Recorder::default();
    // The same ORT work the worker times: input view, run, output extraction.
    for i in 0..iters + warmup(iters) {
        let t0 = Instant::now();
        let input = TensorRef::from_array_view(([1usize, data.len()], data))?;
        let out = model.session.run(ort::inputs!["x" => input])?;
        let (_, y) = out["y"].try_extract_tensor::<f32>()?;
        std::hint::black_box(y);
        let dt = t0.elapsed();
        drop(out);
        if i >= warmup(iters) {
            r.record_ns(dt.as_nanos() as u64);
        }
    }
    Ok(r.summary())
}

/// Our call at one payload size, with the in-process baseline (the stack is up, no peer runs).
fn measure_ours(run: &mut Running, kind: Kind, mode: Mode, bytes: usize, iters: usize) -> Result<Row> {
    let n = (bytes / 4).max(2);
    let data = pattern(n);
    let dims = [1u64, n as u64];
    let warm = warmup(iters);
    let c = &mut run.client;

    // Payload written once: every call names the same input sample.
    let seq = c.publish(0, 0, 0, &[(DType::F32, &dims, bytemuck::cast_slice(&data))])?;
    let (mut ours, mut copies, mut per_call) = (Recorder::default(), Recorder::default(), Recorder::default());
    let (mut worker_side, mut wire, mut compute) = (Recorder::default(), Recorder::default(), Recorder::default());
    for i in 0..iters + warm {
        let t0 = Instant::now();
        let out = c.call(0, i as u64, 0, &[Input::Published { sequence: seq, tensor: 0 }], T)?;
        let dt = t0.elapsed().as_nanos() as u64;
        if i >= warm {
            ours.record_ns(dt);
            copies.record_ns(out.copy_ns);
            compute.record_ns(out.compute_ns);
            per_call.record_ns(dt.saturating_sub(out.compute_ns));
            worker_side.record_ns(out.service_ns.saturating_sub(out.compute_ns));
            wire.record_ns(dt.saturating_sub(out.service_ns));
        }
    }
    // Check the answer: the transport must not change what the model computes.
    let out = c.call(0, 0, 0, &[Input::Published { sequence: seq, tensor: 0 }], T)?;
    let got = c.output(0, out.out_sequence).ok_or_else(|| anyhow!("output sample not held"))?.f32s(0)?.to_vec();
    let want: Vec<f32> = match kind {
        Kind::ReduceSum => vec![data.iter().sum()],
        Kind::Relu => data.iter().map(|v| v.max(0.0)).collect(),
        Kind::ReduceSumWalk => vec![data.iter().sum::<f32>() * (WALK_BYTES / 4) as f32],
    };
    let close = got.len() == want.len() && got.iter().zip(&want).all(|(a, b)| (a - b).abs() <= 1e-3 * b.abs().max(1.0));
    if !close {
        return Err(anyhow!(
            "{} at {}: worker output differs from the expected values",
            kind.name(),
            human_bytes(bytes)
        ));
    }
    // Payload written into the loaned input sample on every call.
    let mut written = Recorder::default();
    for i in 0..iters + warm {
        let t0 = Instant::now();
        c.call(0, i as u64, 0, &[Input::f32(&dims, &data)], T)?;
        if i >= warm {
            written.record_ns(t0.elapsed().as_nanos() as u64);
        }
    }
    let mut model = OrtModel::load(&run.dir.join(format!("models/{}.onnx", kind.name())), 1)?;
    let inproc = inproc(&mut model, &data, iters)?;
    Ok(Row {
        mode,
        kind,
        bytes,
        ours: ours.summary(),
        ours_written: written.summary(),
        inproc,
        compute: compute.summary(),
        copy_us: copies.summary().p50,
        per_call_overhead: per_call.summary(),
        worker_side: worker_side.summary(),
        wire: wire.summary(),
        bare: Summary::default(),
        bare_written: Summary::default(),
        bare_waiting: Summary::default(),
        bare_reading: Summary::default(),
        uds: None,
    })
}

/// The same model traffic at both sizes: `reducesum-walk` at 8 B and 16 MiB. Every call of
/// this model walks `WALK_BYTES`, so it is timed as often at 8 B as the plain model at 16 MiB.
fn measure_walk(tmp: &Path, mode: Mode, quick: bool, log: &mut String) -> Result<Vec<Row>> {
    let kind = Kind::ReduceSumWalk;
    let mut run = start_single(tmp, mode, kind, log)?;
    let mut rows = Vec::new();
    for bytes in [8, 16 << 20] {
        let row = measure_ours(&mut run, kind, mode, bytes, iterations(WALK_BYTES, quick))
            .with_context(|| format!("{} {} {}", mode.name(), kind.name(), human_bytes(bytes)))?;
        eprintln!("  {:>8}: {} per-call overhead {} us", human_bytes(bytes), kind.name(), us(row.call_overhead()));
        rows.push(row);
    }
    run.sup.shutdown();
    Ok(rows)
}

/// The bare iceoryx2 ping-pong at one size (no stack runs): as is, rewritten every time, and
/// with the peer waiting `delay` (the model's time) before it answers — reported minus
/// `delay`, the bare overhead in the same waiting regime as a real call.
fn measure_bare(
    bare: &mut BareClient,
    bytes: usize,
    quick: bool,
    delay: Duration,
) -> Result<(Summary, Summary, Summary, Summary)> {
    let iters = iterations(bytes, quick);
    let (mut b, mut bw, mut bd, mut br) =
        (Recorder::default(), Recorder::default(), Recorder::default(), Recorder::default());
    for i in 0..iters + warmup(iters) {
        let d = bare.round_trip(bytes, false, Duration::ZERO)?;
        let dw = bare.round_trip(bytes, true, Duration::ZERO)?;
        let dd = bare.round_trip(bytes, false, delay)?;
        let (dr, read) = bare.round_trip_reading(bytes)?;
        if i >= warmup(iters) {
            b.record_ns(d.as_nanos() as u64);
            bw.record_ns(dw.as_nanos() as u64);
            bd.record_ns(dd.saturating_sub(delay).as_nanos() as u64);
            br.record_ns(dr.saturating_sub(read).as_nanos() as u64);
        }
    }
    Ok((b.summary(), bw.summary(), bd.summary(), br.summary()))
}

/// The Unix-socket call at one size (no stack or echo peer runs).
fn measure_uds(uds: &mut UdsClient, bytes: usize, quick: bool) -> Result<Summary> {
    let data = pattern((bytes / 4).max(2));
    let iters = iterations(bytes, quick);
    let mut r = Recorder::default();
    for i in 0..iters + warmup(iters) {
        let d = uds.round_trip(&data)?;
        if i >= warmup(iters) {
            r.record_ns(d.as_nanos() as u64);
        }
    }
    Ok(r.summary())
}

struct ChainRow {
    bytes: usize,
    chain: Summary,
    /// Per chain: round trip − the three calls' ORT time in their workers.
    per_call: Summary,
    inproc_us: f64,
    copy_us: f64,
}

/// The chain in blocking mode only: on a 2-core machine the three workers share one core, and a
/// worker that spins after its call (the adaptive default) holds that core while the next tool
/// waits for it (one run here: 186 µs per 8 B chain in adaptive mode against 70 µs blocking).
fn measure_chain(dir: &Path, quick: bool, log: &mut String) -> Result<Vec<ChainRow>> {
    let tools = [
        ToolDef { name: "chain-a".into(), kind: Kind::Relu, input_field: "x".into(), output_field: "a".into() },
        ToolDef { name: "chain-b".into(), kind: Kind::Relu, input_field: "a".into(), output_field: "b".into() },
        ToolDef { name: "chain-c".into(), kind: Kind::ReduceSum, input_field: "b".into(), output_field: "c".into() },
    ];
    let mut run = start(dir, &format!("bench{}chain", std::process::id()), &tools, Mode::Block, log)?;
    let mut rows = Vec::new();
    for bytes in [8usize, 4 << 20] {
        let n = (bytes / 4).max(2);
        let data = pattern(n);
        let dims = [1u64, n as u64];
        let iters = iterations(bytes, quick);
        let c = &mut run.client;
        let seq = c.publish(0, 0, 0, &[(DType::F32, &dims, bytemuck::cast_slice(&data))])?;
        let (mut r, mut copies, mut per_call) = (Recorder::default(), Recorder::default(), Recorder::default());
        for i in 0..iters + warmup(iters) {
            let t0 = Instant::now();
            let a = c.call(0, i as u64, 0, &[Input::Published { sequence: seq, tensor: 0 }], T)?;
            let b = c.call(1, i as u64, 0, &[Input::Output { tool: 0, sequence: a.out_sequence, tensor: 0 }], T)?;
            let z = c.call(2, i as u64, 0, &[Input::Output { tool: 1, sequence: b.out_sequence, tensor: 0 }], T)?;
            let dt = t0.elapsed().as_nanos() as u64;
            if i >= warmup(iters) {
                r.record_ns(dt);
                per_call.record_ns(dt.saturating_sub(a.compute_ns + b.compute_ns + z.compute_ns));
                copies.record_ns(a.copy_ns + b.copy_ns);
            }
        }
        let mut inproc_us = 0.0;
        let relu_out: Vec<f32> = data.iter().map(|v| v.max(0.0)).collect();
        for (name, input) in [("chain-a", &data), ("chain-b", &relu_out), ("chain-c", &relu_out)] {
            let mut m = OrtModel::load(&run.dir.join(format!("models/{name}.onnx")), 1)?;
            inproc_us += inproc(&mut m, input, iters)?.p50;
        }
        rows.push(ChainRow {
            bytes,
            chain: r.summary(),
            per_call: per_call.summary(),
            inproc_us,
            copy_us: copies.summary().p50,
        });
    }
    run.sup.shutdown();
    Ok(rows)
}

pub fn run(opts: &Opts) -> Result<()> {
    std::fs::create_dir_all(&opts.data)?;
    let tmp = tempfile::tempdir()?;
    let (client_cores, worker_cores) = cores();
    if let Some(&c) = client_cores.first() {
        pin_self(c);
    }
    let mut log = String::new();
    let mut rows = Vec::new();
    let mut walk = Vec::new();
    let mut laps = Laps::start("transport");
    // Each phase runs alone, so that no spinning peer steals the core of the one measured.
    for mode in Mode::ALL {
        walk.extend(measure_walk(tmp.path(), mode, opts.quick, &mut log)?);
        laps.lap(&format!("{} walk", mode.name()));
        for kind in [Kind::ReduceSum, Kind::Relu] {
            let mut run = start_single(tmp.path(), mode, kind, &mut log)?;
            let dir = run.dir.clone();
            let first = rows.len();
            for bytes in SIZES {
                let row = measure_ours(&mut run, kind, mode, bytes, iterations(bytes, opts.quick))
                    .with_context(|| format!("{} {} {}", mode.name(), kind.name(), human_bytes(bytes)))?;
                rows.push(row);
            }
            run.sup.shutdown();
            drop(run);

            let id = format!("{}-{}-{}", std::process::id(), mode.name(), kind.name());
            // The bare peer only spins or blocks; the adaptive client waits in the blocking regime.
            let bare_mode = if mode == Mode::Spin { "spin" } else { "blocking" };
            let mut echo_args = vec!["echo", "--id", &id, "--mode", bare_mode];
            if kind == Kind::Relu {
                echo_args.push("--full-reply");
            }
            let mut echo = spawn_peer(&echo_args, &worker_cores)?;
            let mut bare = BareClient::connect(&id, mode != Mode::Spin)?;
            for (k, bytes) in SIZES.into_iter().enumerate() {
                let delay = Duration::from_nanos((rows[first + k].inproc.p50 * 1e3) as u64);
                let (b, bw, bd, br) = measure_bare(&mut bare, bytes, opts.quick, delay)?;
                rows[first + k].bare = b;
                rows[first + k].bare_written = bw;
                rows[first + k].bare_waiting = bd;
                rows[first + k].bare_reading = br;
            }
            bare.stop();
            let _ = echo.wait();

            // The socket call spins or blocks like the mode; the adaptive stack is compared with
            // the blocking socket (a socket has no "block until shortly before the reply").
            if mode != Mode::Adaptive {
                let spin = mode == Mode::Spin;
                let socket = dir.join("uds.sock");
                let model = dir.join(format!("models/{}.onnx", kind.name()));
                let mut args =
                    vec!["uds-server", "--model", model.to_str().unwrap(), "--socket", socket.to_str().unwrap()];
                if spin {
                    args.push("--spin");
                }
                let mut peer = spawn_peer(&args, &worker_cores)?;
                let mut uds = UdsClient::connect(&socket, spin)?;
                for (k, bytes) in SIZES.into_iter().enumerate() {
                    rows[first + k].uds = Some(measure_uds(&mut uds, bytes, opts.quick)?);
                }
                drop(uds);
                let _ = peer.wait();
            }
            laps.lap(&format!("{} {}", mode.name(), kind.name()));
            for r in &rows[first..] {
                eprintln!(
                    "  {:>8}: ours p50 {} us, in-process {} us, per-call overhead {} us, bare {} us{}",
                    human_bytes(r.bytes),
                    us(r.ours.p50),
                    us(r.inproc.p50),
                    us(r.per_call_overhead.p50),
                    us(r.bare.p50),
                    r.uds.map_or(String::new(), |u| format!(", socket {} us", us(u.p50)))
                );
            }
        }
    }
    eprintln!("transport: chain");
    let chain = measure_chain(&tmp.path().join("chain"), opts.quick, &mut log)?;
    laps.lap("the chain");
    eprintln!("transport: one frame, N readers");
    let fanout = crate::fanout::measure(&tmp.path().join("fanout"), opts.quick, &mut log)?;
    laps.lap("the fan-out");
    let zenoh = measure_zenoh(tmp.path(), opts.quick, &rows)?;
    laps.lap("the Zenoh peer");
    write_report(opts, &rows, &walk, &chain)?;
    let (md, csv) = crate::fanout::report(&fanout);
    std::fs::write(opts.data.join("transport_fanout.csv"), csv)?;
    let ours: Vec<crate::zenoh::Ours> = rows
        .iter()
        .map(|r| crate::zenoh::Ours {
            mode: r.mode.name(),
            kind: r.kind,
            bytes: r.bytes,
            per_call: r.per_call_overhead,
        })
        .collect();
    let (zmd, zcsv) = crate::zenoh::report(&ours, &zenoh);
    std::fs::write(opts.data.join("transport_zenoh.csv"), zcsv)?;
    let report = opts.out.join("transport.md");
    let mut text = std::fs::read_to_string(&report)?;
    text += &md;
    text += &zmd;
    std::fs::write(report, text)?;
    std::fs::write(opts.data.join("transport-supervisor.log"), log)?;
    Ok(())
}

/// Zenoh's ping-pong (`crate::zenoh`) on the models our rows ran, at the same sizes and
/// iterations: every variant, the ping spinning and blocking (our adaptive rows are set beside
/// the blocking ones, as with the socket). Each run alone, after ours.
fn measure_zenoh(tmp: &Path, quick: bool, rows: &[Row]) -> Result<Vec<crate::zenoh::ZRow>> {
    let (client, worker) = cores();
    let iters: Vec<usize> = SIZES.iter().map(|&b| iterations(b, quick)).collect();
    let warm: Vec<usize> = iters.iter().map(|&n| warmup(n)).collect();
    let mut out = Vec::new();
    for kind in [Kind::ReduceSum, Kind::Relu] {
        // The model file our spin-mode worker of this kind loaded.
        let model = tmp.join(format!("{}-{}/models/{}.onnx", Mode::Spin.name(), kind.name(), kind.name()));
        if !model.is_file() {
            return Err(anyhow!("zenoh peer: model {} not found", model.display()));
        }
        for (variant, _) in crate::zenoh::VARIANTS {
            for spin in [true, false] {
                eprintln!("transport: zenoh {variant} {} {}", if spin { "spin" } else { "blocking" }, kind.name());
                let r = crate::zenoh::measure(
                    &model,
                    kind,
                    variant,
                    spin,
                    &SIZES,
                    &iters,
                    &warm,
                    (client.first().copied(), worker.first().copied()),
                )?;
                for z in &r {
                    let ours = rows.iter().find(|o| {
                        o.kind == kind && o.bytes == z.bytes && o.mode == if spin { Mode::Spin } else { Mode::Block }
                    });
                    eprintln!(
                        "  {:>8}: zenoh per-call overhead {} us, ours {} us",
                        human_bytes(z.bytes),
                        us(z.per_call.p50),
                        ours.map_or("–".into(), |o| us(o.call_overhead()))
                    );
                }
                out.extend(r);
            }
        }
    }
    Ok(out)
}

fn write_report(opts: &Opts, rows: &[Row], walk: &[Row], chain: &[ChainRow]) -> Result<()> {
    let mut csv = String::from(
        "mode,model,bytes,ours_p50_us,ours_p99_us,ours_p999_us,ours_min_us,ours_max_us,ours_written_p50_us,inproc_p50_us,overhead_us,per_call_overhead_p50_us,worker_side_p50_us,wire_p50_us,output_copy_p50_us,bare_p50_us,bare_p99_us,bare_written_p50_us,bare_waiting_p50_us,bare_reading_p50_us,uds_p50_us,uds_p99_us,uds_overhead_us,samples\n",
    );
    for r in rows.iter().chain(walk) {
        writeln!(
            csv,
            "{},{},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{},{},{},{}",
            r.mode.name(),
            r.kind.name(),
            r.bytes,
            r.ours.p50,
            r.ours.p99,
            r.ours.p999,
            r.ours.min,
            r.ours.max,
            r.ours_written.p50,
            r.inproc.p50,
            r.overhead(),
            r.call_overhead(),
            r.worker_side.p50,
            r.wire.p50,
            r.copy_us,
            r.bare.p50,
            r.bare.p99,
            r.bare_written.p50,
            r.bare_waiting.p50,
            r.bare_reading.p50,
            r.uds.map_or(String::new(), |u| format!("{:.3}", u.p50)),
            r.uds.map_or(String::new(), |u| format!("{:.3}", u.p99)),
            r.uds_overhead().map_or(String::new(), |u| format!("{u:.3}")),
            r.ours.n
        )?;
    }
    std::fs::write(opts.data.join("transport.csv"), csv)?;

    let mut md = String::from("## Transport: call round trip through an ORT worker\n\n");
    md += &format!(
        "Command: `drivingagent-bench transport{}` (part of `bench/run_all.sh`). Raw data: `data/transport.csv`.\n\n",
        if opts.quick { " --quick" } else { "" }
    );
    md += "One worker process runs a model on a `[1, N]` f32 tensor; the client (this process) and the worker are pinned to different cores. \
**ours** = call round trip with the input written once into shared memory and named by each call (what a zero-copy producer does); \
**ours, written** = the client also writes the payload into the loaned sample on every call. \
**in-process** = the same model's `session.run` on the same input in this process. **overhead** = ours − in-process (p50s, the definition of the issue; noisy where the model's own time dominates); **per-call overhead** = p50 over calls of (round trip − the worker's ORT time for that call), the same quantity measured on each call, split into **worker side** (the worker's service time − its ORT time: draining, checking, loaning and publishing the reply) and **wire** (round trip − service time: both messages' trips and both sides' waiting; medians of each, so they need not add up exactly). \
**bare** = iceoryx2 ping-pong of the same payload in the same mode (payload not rewritten; *written* = rewritten every time), with a 1-word reply (ReduceSum) or a reply as large as the request (Relu); **bare, waiting** = the same ping-pong with the peer busy-waiting the model's in-process time before it answers, minus that time: the bare transport in the same waiting regime as a real call (in blocking mode a longer wait means a deeper sleep and a slower wake-up); **bare, reading** = the same ping-pong with the peer reading the whole ping in place before it answers, minus its reading time: the bare transport after the same walk through the payload as the model's, which evicts the peer's caches the same way. \
**socket** = the same call over a Unix domain socket, which copies the payload both ways; in spin mode both sides busy-poll a non-blocking socket, in blocking mode both block in the kernel (the adaptive stack is compared with the blocking socket). \
**Modes**: *spin* = client and worker spin for every message; *blocking* = both block on iceoryx2 events at once (no spinning); *adaptive* = the stack's defaults: the worker spins 50 µs before it blocks, the client blocks until shortly before the reply it expects (from the tool's last service times and the measured lateness of a timed wake-up), then spins 50 µs plus an eighth of the expected time; its bare comparison is the blocking ping-pong. \
**output copy** = the worker's copy of ORT's outputs into the loaned output sample, made only when the profile does not fix an output's shape (these models' outputs follow from their input's shape, so ONNX Runtime writes them straight into the sample and it is 0 here). All figures are medians (p50) in µs unless marked.\n\n";
    for mode in Mode::ALL {
        md += &format!("### {} mode\n\n", mode.name());
        md += "| model | payload | ours p50 | ours p99 / p99.9 | min–max | in-process | overhead | per-call overhead | worker side | wire | output copy | bare | bare, waiting | bare, reading | bare, written | ours, written | socket | socket overhead |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";
        for r in rows.iter().filter(|r| r.mode == mode) {
            md += &format!(
                "| {} | {} | {} | {} / {} | {}–{} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                r.kind.name(),
                human_bytes(r.bytes),
                us(r.ours.p50),
                us(r.ours.p99),
                us(r.ours.p999),
                us(r.ours.min),
                us(r.ours.max),
                us(r.inproc.p50),
                us(r.overhead()),
                us(r.call_overhead()),
                us(r.worker_side.p50),
                us(r.wire.p50),
                us(r.copy_us),
                us(r.bare.p50),
                us(r.bare_waiting.p50),
                us(r.bare_reading.p50),
                us(r.bare_written.p50),
                us(r.ours_written.p50),
                r.uds.map_or("–".into(), |u| us(u.p50)),
                r.uds_overhead().map_or("–".into(), us),
            );
        }
        md += "\n";
    }
    if !walk.is_empty() {
        md += &format!(
            "### The payload's own cost: the same model traffic at 8 B and 16 MiB\n\n\
**{}** sums its input, then writes and reads {} of its own (the sum expanded to a row and summed again), so every call walks at least {} whatever the payload, and the worker's caches are evicted the same way at 8 B as at 16 MiB. \
Here the growth of the per-call overhead from 8 B to 16 MiB is what the payload itself costs the transport; with the plain ReduceSum it also holds the eviction, which grows with the walk (see *bare, reading*). \
A transport that copied the payload would add about one *bare, written* (a 16 MiB write) per copy.\n\n\
| mode | payload | ours p50 | ORT time in the worker | per-call overhead | worker side | wire | ours, written |\n|---|---|---|---|---|---|---|---|\n",
            Kind::ReduceSumWalk.name(),
            human_bytes(WALK_BYTES),
            human_bytes(WALK_BYTES),
        );
        for r in walk {
            md += &format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
                r.mode.name(),
                human_bytes(r.bytes),
                us(r.ours.p50),
                us(r.compute.p50),
                us(r.call_overhead()),
                us(r.worker_side.p50),
                us(r.wire.p50),
                us(r.ours_written.p50),
            );
        }
        md += "\n";
    }
    // Targets, judged on this run's numbers.
    md += "### Targets (this run)\n\n| target | measured | verdict |\n|---|---|---|\n";
    let verdict = |ok: bool| if ok { "met" } else { "**not met**" };
    for mode in Mode::ALL {
        let rs: Vec<&Row> = rows.iter().filter(|r| r.mode == mode && r.kind == Kind::ReduceSum).collect();
        for (what, f) in
            [("per-call overhead", &Row::call_overhead as &dyn Fn(&Row) -> f64), ("overhead", &Row::overhead)]
        {
            for (base, b) in [
                ("the bare round trip", &(|r: &Row| r.bare.p50) as &dyn Fn(&Row) -> f64),
                ("the bare round trip, waiting", &|r: &Row| r.bare_waiting.p50),
            ] {
                let worst = rs.iter().map(|r| f(r) / b(r)).fold(f64::MIN, f64::max);
                md += &format!(
                    "| {} mode: {what} ≤ 3× {base} (ReduceSum, every size) | worst ratio {:.2}× | {} |\n",
                    mode.name(),
                    worst,
                    verdict(worst <= 3.0)
                );
            }
            if let (Some(small), Some(big)) =
                (rs.iter().find(|r| r.bytes == 8), rs.iter().find(|r| r.bytes == 16 << 20))
            {
                let ratio = f(big) / f(small);
                // A difference of two p50s can come out negative where the model's own time
                // dominates and varies: that measures nothing, so it gives no verdict.
                let v = if f(big) <= 0.0 || f(small) <= 0.0 {
                    "inconclusive (negative difference)"
                } else {
                    verdict(ratio <= 1.5)
                };
                md += &format!(
                    "| {} mode: {what} at 16 MiB within 1.5× of 8 B (ReduceSum) | {} µs vs {} µs = {:.2}× | {v} |\n",
                    mode.name(),
                    us(f(big)),
                    us(f(small)),
                    ratio,
                );
                if what == "per-call overhead" {
                    md += &format!(
                        "| {} mode, for comparison (not a target): the bare ping-pong with a reading peer, 16 MiB vs 8 B | {} µs vs {} µs = {:.2}× | – |\n",
                        mode.name(),
                        us(big.bare_reading.p50),
                        us(small.bare_reading.p50),
                        big.bare_reading.p50 / small.bare_reading.p50,
                    );
                    let w = |b: usize| walk.iter().find(|r| r.mode == mode && r.bytes == b);
                    if let (Some(small), Some(big)) = (w(8), w(16 << 20)) {
                        let ratio = big.call_overhead() / small.call_overhead();
                        md += &format!(
                            "| {} mode, like for like (the target restated, not the issue's wording): per-call overhead at 16 MiB within 1.5× of 8 B with the model's memory traffic the same at both ({}) | {} µs vs {} µs = {:.2}× | {} |\n",
                            mode.name(),
                            Kind::ReduceSumWalk.name(),
                            us(big.call_overhead()),
                            us(small.call_overhead()),
                            ratio,
                            verdict(ratio <= 1.5),
                        );
                    }
                }
            }
        }
        let relu16 = rows.iter().find(|r| r.mode == mode && r.kind == Kind::Relu && r.bytes == 16 << 20);
        let rs16 = rs.iter().find(|r| r.bytes == 16 << 20);
        if let (Some(relu), Some(rsum)) = (relu16, rs16) {
            md += &format!(
                "| {} mode: Relu's extra per-call overhead at 16 MiB (its 16 MiB output, written in place by ONNX Runtime) over ReduceSum's is at most its output copy × 1.5 + 10 µs | extra {} µs, output copy {} µs | {} |\n",
                mode.name(),
                us(relu.call_overhead() - rsum.call_overhead()),
                us(relu.copy_us),
                if (relu.call_overhead() - rsum.call_overhead()) <= relu.copy_us * 1.5 + 10.0 {
                    "met"
                } else {
                    "**not met**"
                }
            );
        }
    }
    // Each mode against the socket call waiting the same way (adaptive: the blocking socket).
    let uds16 = |mode: Mode| {
        rows.iter()
            .find(|r| r.mode == mode && r.kind == Kind::ReduceSum && r.bytes == 16 << 20)
            .and_then(|r| r.uds_overhead())
    };
    for (mode, socket_mode) in [(Mode::Spin, Mode::Spin), (Mode::Block, Mode::Block), (Mode::Adaptive, Mode::Block)] {
        if let Some(r) = rows.iter().find(|r| r.mode == mode && r.kind == Kind::ReduceSum && r.bytes == 16 << 20)
            && let Some(u) = uds16(socket_mode)
        {
            let ratio = u / r.call_overhead();
            md += &format!(
                "| socket-copy overhead ≥ 50× our per-call overhead at 16 MiB (ReduceSum, ours in {} mode, socket {}) | {} µs vs {} µs = {:.0}× | {} |\n",
                mode.name(),
                socket_mode.name(),
                us(u),
                us(r.call_overhead()),
                ratio,
                verdict(ratio >= 50.0)
            );
        }
    }
    md += "\n";
    if !chain.is_empty() {
        md += "### 3-tool chain A → B → C (Relu → Relu → ReduceSum, blocking mode)\n\nB reads A's output sample and C reads B's in place; the client only names them. **overhead** = chain round trip − the three models run in-process; **per-call overhead** = chain round trip − the three calls' ORT time in their workers (p50 over chains). ONNX Runtime writes the intermediate outputs straight into A's and B's output samples (their output copies: 0).\n\n| intermediate | chain p50 | p99 | in-process sum | overhead | per-call overhead | output copies (A+B) |\n|---|---|---|---|---|---|---|\n";
        for c in chain {
            md += &format!(
                "| {} | {} | {} | {} | {} | {} | {} |\n",
                human_bytes(c.bytes),
                us(c.chain.p50),
                us(c.chain.p99),
                us(c.inproc_us),
                us(c.chain.p50 - c.inproc_us),
                us(c.per_call.p50),
                us(c.copy_us)
            );
        }
        if let [small, big] = chain {
            md += &format!(
                "\nThe chain's per-call overhead at 4 MiB is {:.2}× that at 8 B; {} µs of the {} µs difference are the two output copies.\n",
                big.per_call.p50 / small.per_call.p50,
                us(big.copy_us - small.copy_us),
                us(big.per_call.p50 - small.per_call.p50)
            );
        }
        md += "\n";
    }
    // Plot: round trip vs payload.
    for mode in Mode::ALL {
        let mut series = Vec::new();
        for kind in [Kind::ReduceSum, Kind::Relu] {
            let pts = |f: &dyn Fn(&Row) -> f64| -> Vec<(f64, f64)> {
                rows.iter().filter(|r| r.mode == mode && r.kind == kind).map(|r| (r.bytes as f64, f(r))).collect()
            };
            series.push(Series { name: format!("ours {}", kind.name()), points: pts(&|r| r.ours.p50) });
            series.push(Series { name: format!("bare {}", kind.name()), points: pts(&|r| r.bare.p50) });
            if mode != Mode::Adaptive {
                series.push(Series {
                    name: format!("socket {}", kind.name()),
                    points: pts(&|r| r.uds.map_or(0.0, |u| u.p50)),
                });
            }
            series.push(Series { name: format!("in-process {}", kind.name()), points: pts(&|r| r.inproc.p50) });
        }
        let svg =
            loglog(&format!("Round trip vs payload ({} mode), p50", mode.name()), "payload", "µs", &series, |x| {
                human_bytes(x as usize)
            });
        let file = format!("transport-{}.svg", mode.name());
        std::fs::write(opts.out.join(&file), svg)?;
        md += &format!("![round trip, {} mode]({file})\n\n", mode.name());
    }
    std::fs::write(opts.out.join("transport.md"), md)?;
    Ok(())
}
