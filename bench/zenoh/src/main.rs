//! Zenoh as a peer of the transport benchmark (`drivingagent-bench transport` spawns both ends,
//! pinned like its other peers): `pong` runs the benchmark's model on every ping it receives and
//! publishes the outputs; `ping` times round trips and prints them, one JSON line per payload
//! size. Both are Zenoh 1.10 sessions in peer mode on a TCP loopback link (the pong listens, the
//! ping connects; no scouting), in pub/sub ping-pong — the pattern of Zenoh's own
//! `z_ping`/`z_pong`. Both sides wait as our client and worker do in the benchmark's mode:
//! `--spin` busy-polls the subscriber's queue (`try_recv`), otherwise they block on it (`recv`).
//! The pong cannot answer from Zenoh's receive task (z_pong's callback), because an ORT session
//! is not `Send`: the model runs on the thread that waits, one queue hop after the receive task.
//!
//! Variants (`--variant`, the same on both sides):
//! - `shm`: the ping's payload is one buffer from Zenoh's shared-memory provider, allocated once
//!   and put again on every call (as dora-rs reuses its buffers); the pong reads it in place and
//!   writes a large reply (Relu) into a buffer of its own provider, reused the same way. Only
//!   descriptors cross the TCP link.
//! - `copy`: shared memory disabled in both sessions: the payload crosses the loopback link and is
//!   copied through the kernel both ways (Zenoh as it runs between hosts).
//! - `default`: Zenoh's default configuration with its shared-memory feature built in: the
//!   transport copies a regular payload of 3 KiB or more into a shared-memory pool and passes
//!   that by reference (its "transport optimisation").
//!
//! The reply is `[u64 sequence][u64 ORT ns][u64 input copies]` then the f32 outputs, so the ping
//! can subtract each call's model time (the benchmark's per-call overhead) and report how often
//! the pong had to copy the input (a fragmented or misaligned payload) before the model read it.

use std::borrow::Cow;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use clap::{Parser, Subcommand, ValueEnum};
use drivingagent_runtime::OrtModel;
use drivingagent_schemas::DType;
use zenoh::Wait;
use zenoh::bytes::ZBytes;
use zenoh::qos::CongestionControl;
use zenoh::shm::{AllocAlignment, BlockOn, GarbageCollect, ShmProviderBuilder, ZShm, ZShmMut};

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
enum Variant {
    Shm,
    Copy,
    Default,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
enum Kind {
    /// One number out.
    Reducesum,
    /// Outputs as large as the input.
    Relu,
}

#[derive(Parser)]
#[command(about = "Zenoh ping-pong peer of drivingagent-bench transport")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Answer pings: run the model on each and publish its outputs (an empty ping ends it).
    Pong {
        #[arg(long)]
        model: PathBuf,
        #[arg(long, value_enum)]
        kind: Kind,
        /// Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447.
        #[arg(long)]
        endpoint: String,
        #[arg(long, value_enum)]
        variant: Variant,
        /// Key prefix: pings on KEY/ping, replies on KEY/pong.
        #[arg(long)]
        key: String,
        /// Largest ping payload in bytes (sizes the shared-memory pool).
        #[arg(long)]
        max_bytes: usize,
        /// Busy-poll for pings (otherwise block until one arrives).
        #[arg(long)]
        spin: bool,
    },
    /// Time round trips at each size; print one JSON line per size, then end the pong.
    Ping {
        #[arg(long)]
        endpoint: String,
        #[arg(long, value_enum)]
        variant: Variant,
        #[arg(long)]
        key: String,
        /// Busy-poll for the reply (otherwise block in `recv`).
        #[arg(long)]
        spin: bool,
        /// Payload sizes in bytes.
        #[arg(long, value_delimiter = ',', required = true)]
        sizes: Vec<usize>,
        /// Timed calls per size (one value per size).
        #[arg(long, value_delimiter = ',', required = true)]
        iters: Vec<usize>,
        /// Untimed calls before each size (one value per size).
        #[arg(long, value_delimiter = ',', required = true)]
        warmup: Vec<usize>,
        /// Seconds to wait for the pong's first answer.
        #[arg(long, default_value_t = 30)]
        connect_timeout_s: u64,
    },
}

const HEADER: usize = 24;
const T: Duration = Duration::from_secs(10);

fn config(variant: Variant, listen: Option<&str>, connect: Option<&str>) -> Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    let set =
        |c: &mut zenoh::Config, k: &str, v: &str| c.insert_json5(k, v).map_err(|e| anyhow!("zenoh config {k}: {e}"));
    set(&mut c, "mode", r#""peer""#)?;
    set(&mut c, "scouting/multicast/enabled", "false")?;
    set(&mut c, "scouting/gossip/enabled", "false")?;
    if let Some(e) = listen {
        set(&mut c, "listen/endpoints", &format!(r#"["{e}"]"#))?;
    }
    if let Some(e) = connect {
        set(&mut c, "connect/endpoints", &format!(r#"["{e}"]"#))?;
    }
    let shm = variant != Variant::Copy;
    set(&mut c, "transport/shared_memory/enabled", if shm { "true" } else { "false" })?;
    // The explicit-buffer variant measures the provider's buffers alone, not the implicit copy.
    let implicit = variant == Variant::Default;
    set(&mut c, "transport/shared_memory/transport_optimization/enabled", if implicit { "true" } else { "false" })?;
    Ok(c)
}

fn open(c: zenoh::Config) -> Result<zenoh::Session> {
    zenoh::open(c).wait().map_err(|e| anyhow!("zenoh open: {e}"))
}

/// A buffer of `len` bytes (8-byte aligned) from `provider`, blocking for garbage collection
/// when the pool is full.
fn alloc<B: zenoh::shm::ShmProviderBackend>(provider: &zenoh::shm::ShmProvider<B>, len: usize) -> Result<ZShmMut> {
    provider
        .alloc((len, AllocAlignment::ALIGN_8_BYTES))
        .with_policy::<BlockOn<GarbageCollect>>()
        .wait()
        .map_err(|e| anyhow!("zenoh shm alloc of {len} B: {e:?}"))
}

/// What the pong runs and how it waits.
struct PongOpts<'a> {
    model: PathBuf,
    kind: Kind,
    endpoint: &'a str,
    variant: Variant,
    key: &'a str,
    max_bytes: usize,
    /// Busy-poll the subscriber's queue (otherwise block on it).
    spin: bool,
}

fn pong(o: PongOpts<'_>) -> Result<()> {
    let PongOpts { model, kind, endpoint, variant, key, max_bytes, spin } = o;
    let mut model = OrtModel::load(&model, 1).with_context(|| format!("load {}", model.display()))?;
    let session = open(config(variant, Some(endpoint), None)?)?;
    let provider = match variant {
        // Room for two replies of the largest size (one in flight, one being written) plus slack.
        Variant::Shm => Some(
            ShmProviderBuilder::default_backend((2 * (max_bytes + HEADER) + (1 << 20), AllocAlignment::ALIGN_8_BYTES))
                .wait()
                .map_err(|e| anyhow!("zenoh shm provider: {e:?}"))?,
        ),
        _ => None,
    };
    let publisher = session
        .declare_publisher(format!("{key}/pong"))
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow!("declare publisher: {e}"))?;
    let mut seq = 0u64;
    let mut aligned: Vec<f32> = Vec::new();
    let mut reply: Option<ZShm> = None;
    let mut on_ping = |payload: &ZBytes| -> Result<bool> {
        if payload.is_empty() {
            return Ok(false);
        }
        // The input in place: a shared-memory buffer, or the received bytes when contiguous.
        let mut copies = 0u64;
        let bytes: Cow<'_, [u8]> = match payload.as_shm() {
            Some(z) => Cow::Borrowed(&z[..]),
            None => {
                let b = payload.to_bytes();
                copies += matches!(b, Cow::Owned(_)) as u64;
                b
            }
        };
        let input: &[f32] = match bytemuck::try_cast_slice(&bytes) {
            Ok(v) => v,
            Err(_) => {
                copies += 1;
                aligned.clear();
                aligned.extend(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])));
                &aligned
            }
        };
        let n = input.len();
        seq += 1;
        let dims = [1u64, n as u64];
        // ORT writes its output straight into the reply (after its header), as our worker
        // writes into its output sample: the model's time is that call, as our worker counts it.
        let out_dims: &[u64] = if kind == Kind::Relu { &dims } else { &[1] };
        let out_len = if kind == Kind::Relu { 4 * n } else { 4 };
        let mut header = [0u8; HEADER];
        let mut run = |out: &mut [u8]| -> Result<()> {
            let t0 = Instant::now();
            model
                .run_in_place(&[(DType::F32, &dims, bytemuck::cast_slice(input))], &mut [(DType::F32, out_dims, out)])
                .map_err(|e| anyhow!("{e}"))?;
            let compute = t0.elapsed();
            header[..8].copy_from_slice(&seq.to_le_bytes());
            header[8..16].copy_from_slice(&(compute.as_nanos() as u64).to_le_bytes());
            header[16..].copy_from_slice(&copies.to_le_bytes());
            Ok(())
        };
        match (&provider, kind) {
            (Some(provider), Kind::Relu) => {
                // Reuse the last reply buffer once the ping has let go of it.
                let need = HEADER + out_len;
                let mut buf = match reply.take().map(ZShmMut::try_from) {
                    Some(Ok(b)) if b.len() == need => b,
                    _ => alloc(provider, need)?,
                };
                run(&mut buf[HEADER..])?;
                buf[..HEADER].copy_from_slice(&header);
                let z: ZShm = buf.into();
                publisher.put(z.clone()).wait().map_err(|e| anyhow!("put: {e}"))?;
                reply = Some(z);
            }
            _ => {
                // A fresh vector each call, moved into the message (Zenoh owns what it sends).
                let mut msg = vec![0u8; HEADER + out_len];
                run(&mut msg[HEADER..])?;
                msg[..HEADER].copy_from_slice(&header);
                publisher.put(msg).wait().map_err(|e| anyhow!("put: {e}"))?;
            }
        }
        Ok(true)
    };
    let sub =
        session.declare_subscriber(format!("{key}/ping")).wait().map_err(|e| anyhow!("declare subscriber: {e}"))?;
    let r = loop {
        // ORT's session is not Send, so the model runs here, on the thread that waits: spinning
        // on the subscriber's queue or blocked on it, as our worker waits in its mode.
        let sample = if spin {
            match sub.try_recv().map_err(|e| anyhow!("recv: {e}"))? {
                Some(s) => s,
                None => {
                    std::hint::spin_loop();
                    continue;
                }
            }
        } else {
            sub.recv().map_err(|e| anyhow!("recv: {e}"))?
        };
        match on_ping(sample.payload()) {
            Ok(true) => {}
            Ok(false) => break Ok(()),
            Err(e) => break Err(e),
        }
    };
    drop(sub);
    session.close().wait().map_err(|e| anyhow!("close: {e}"))?;
    r
}

/// The transport benchmark's payload (`bench/src/transport.rs`), so the model does the same work.
fn pattern(n: usize) -> Vec<f32> {
    (0..n).map(|i| ((i % 19) as f32) - 9.0).collect()
}

/// What the ping measures: the sizes, calls and how long to wait for the pong.
struct Plan<'a> {
    sizes: &'a [usize],
    iters: &'a [usize],
    warmup: &'a [usize],
    connect_timeout: Duration,
}

/// Time every size of `plan`; one JSON object per size (round trips and per-call overheads in
/// ns, input copies, shared-memory replies). Ends the pong when done.
fn ping(endpoint: &str, variant: Variant, key: &str, spin: bool, plan: &Plan<'_>) -> Result<Vec<serde_json::Value>> {
    let Plan { sizes, iters, warmup, connect_timeout } = *plan;
    if sizes.len() != iters.len() || sizes.len() != warmup.len() {
        bail!(
            "--sizes, --iters and --warmup need one value per size ({}, {}, {})",
            sizes.len(),
            iters.len(),
            warmup.len()
        );
    }
    let session =
        open(config(variant, None, Some(endpoint))?).with_context(|| format!("cannot reach the pong at {endpoint}"))?;
    let max = sizes.iter().copied().max().unwrap_or(8);
    let provider = match variant {
        Variant::Shm => Some(
            ShmProviderBuilder::default_backend((2 * max + (1 << 20), AllocAlignment::ALIGN_8_BYTES))
                .wait()
                .map_err(|e| anyhow!("zenoh shm provider: {e:?}"))?,
        ),
        _ => None,
    };
    let sub =
        session.declare_subscriber(format!("{key}/pong")).wait().map_err(|e| anyhow!("declare subscriber: {e}"))?;
    let publisher = session
        .declare_publisher(format!("{key}/ping"))
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow!("declare publisher: {e}"))?;
    let recv = |deadline: Duration| -> Result<zenoh::sample::Sample> {
        let t0 = Instant::now();
        loop {
            let got = if spin {
                sub.try_recv().map_err(|e| anyhow!("recv: {e}"))?
            } else {
                sub.recv_timeout(deadline.saturating_sub(t0.elapsed())).map_err(|e| anyhow!("recv: {e}"))?
            };
            if let Some(s) = got {
                return Ok(s);
            }
            if t0.elapsed() >= deadline {
                bail!("no pong within {deadline:?}");
            }
            if spin {
                std::hint::spin_loop();
            }
        }
    };
    // Wait for the pong: ping until the first answer, then let stray answers arrive and drain them.
    let t0 = Instant::now();
    let mut last_seq;
    loop {
        publisher.put(vec![0u8; 8]).wait().map_err(|e| anyhow!("put: {e}"))?;
        if let Some(s) = sub.recv_timeout(Duration::from_millis(200)).map_err(|e| anyhow!("recv: {e}"))? {
            last_seq = seq_of(&s.payload().to_bytes())?;
            break;
        }
        if t0.elapsed() > connect_timeout {
            bail!("the pong at {endpoint} did not answer within {connect_timeout:?}");
        }
    }
    std::thread::sleep(Duration::from_millis(300));
    while let Some(s) = sub.try_recv().map_err(|e| anyhow!("recv: {e}"))? {
        last_seq = seq_of(&s.payload().to_bytes())?;
    }

    let mut lines = Vec::with_capacity(sizes.len());
    for (k, &bytes) in sizes.iter().enumerate() {
        let data = pattern((bytes / 4).max(2));
        let payload: ZBytes = match &provider {
            Some(p) => {
                let mut buf = alloc(p, data.len() * 4)?;
                buf.copy_from_slice(bytemuck::cast_slice(&data));
                ZShm::from(buf).into()
            }
            None => ZBytes::from(bytemuck::cast_slice::<f32, u8>(&data).to_vec()),
        };
        let mut rtt = Vec::with_capacity(iters[k]);
        let mut overhead = Vec::with_capacity(iters[k]);
        let mut copies = 0u64;
        let mut shm_replies = 0u64;
        for i in 0..warmup[k] + iters[k] {
            let t0 = Instant::now();
            // A shallow clone: the same buffer every call.
            publisher.put(payload.clone()).wait().map_err(|e| anyhow!("put: {e}"))?;
            let s = recv(T)?;
            let dt = t0.elapsed();
            let p = s.payload();
            let shm = p.as_shm().is_some();
            let head = p.to_bytes();
            let seq = seq_of(&head)?;
            if seq != last_seq + 1 {
                bail!("pong {seq} after {last_seq}: a reply was lost or repeated");
            }
            last_seq = seq;
            if i >= warmup[k] {
                let compute = u64::from_le_bytes(head[8..16].try_into().expect("8 bytes"));
                copies += u64::from_le_bytes(head[16..24].try_into().expect("8 bytes"));
                shm_replies += shm as u64;
                rtt.push(dt.as_nanos() as u64);
                overhead.push((dt.as_nanos() as u64).saturating_sub(compute));
            }
        }
        lines.push(serde_json::json!({
            "bytes": bytes,
            "rtt_ns": rtt,
            "per_call_overhead_ns": overhead,
            "input_copies": copies,
            "shm_replies": shm_replies,
        }));
    }
    publisher.put(Vec::<u8>::new()).wait().map_err(|e| anyhow!("put: {e}"))?;
    std::thread::sleep(Duration::from_millis(50));
    session.close().wait().map_err(|e| anyhow!("close: {e}"))?;
    Ok(lines)
}

fn seq_of(head: &[u8]) -> Result<u64> {
    if head.len() < HEADER {
        bail!("a pong of {} bytes, shorter than its {HEADER}-byte header", head.len());
    }
    Ok(u64::from_le_bytes(head[..8].try_into().expect("8 bytes")))
}

fn main() -> Result<()> {
    match Cli::parse().cmd {
        Cmd::Pong { model, kind, endpoint, variant, key, max_bytes, spin } => {
            // SAFETY: prctl(PR_SET_PDEATHSIG) only sets this process's parent-death signal: the
            // pong ends with the benchmark that spawned it.
            unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) };
            pong(PongOpts { model, kind, endpoint: &endpoint, variant, key: &key, max_bytes, spin })
        }
        Cmd::Ping { endpoint, variant, key, spin, sizes, iters, warmup, connect_timeout_s } => {
            let plan = Plan {
                sizes: &sizes,
                iters: &iters,
                warmup: &warmup,
                connect_timeout: Duration::from_secs(connect_timeout_s),
            };
            for line in ping(&endpoint, variant, &key, spin, &plan)? {
                println!("{line}");
            }
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use drivingagent_nn::fixtures::{Kind as Fixture, StackOpts, ToolDef, write_stack};

    fn model(dir: &std::path::Path, kind: Fixture) -> PathBuf {
        let tools = [ToolDef { name: kind.name().into(), kind, input_field: "x".into(), output_field: "y".into() }];
        write_stack(dir, "zenoh", &tools, &StackOpts::default()).expect("fixture stack");
        dir.join(format!("models/{}.onnx", kind.name()))
    }

    fn endpoint() -> String {
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        format!("tcp/127.0.0.1:{port}")
    }

    /// A pong in a thread and a ping against it: every call answered in order (the ping checks
    /// the sequence), the model's time subtracted, and the variant's path taken: the SHM
    /// variant's input read in place and its Relu replies in shared memory, the copying
    /// variant's replies never.
    #[test]
    fn a_ping_pong_measures_every_size_in_order_on_each_variant() {
        let dir = tempfile::tempdir().unwrap();
        let relu = model(dir.path(), Fixture::Relu);
        for variant in [Variant::Shm, Variant::Copy] {
            let ep = endpoint();
            let key = format!("test/{}/{variant:?}", std::process::id());
            let (m, e, k) = (relu.clone(), ep.clone(), key.clone());
            let pong = std::thread::spawn(move || {
                let o = PongOpts {
                    model: m,
                    kind: Kind::Relu,
                    endpoint: &e,
                    variant,
                    key: &k,
                    max_bytes: 64 << 10,
                    spin: false,
                };
                pong(o)
            });
            let sizes = [8, 64 << 10];
            let plan =
                Plan { sizes: &sizes, iters: &[20, 20], warmup: &[5, 5], connect_timeout: Duration::from_secs(20) };
            let lines = match ping(&ep, variant, &key, false, &plan) {
                Ok(l) => l,
                Err(e) if pong.is_finished() => panic!("ping: {e:#}; pong: {:?}", pong.join().unwrap()),
                Err(e) => panic!("ping ({variant:?}): {e:#}"),
            };
            pong.join().unwrap().expect("pong ends cleanly on the empty ping");
            assert_eq!(lines.len(), 2);
            for (line, &bytes) in lines.iter().zip(&sizes) {
                assert_eq!(line["bytes"].as_u64(), Some(bytes as u64));
                let rtt = line["rtt_ns"].as_array().unwrap();
                let over = line["per_call_overhead_ns"].as_array().unwrap();
                assert_eq!((rtt.len(), over.len()), (20, 20));
                for (r, o) in rtt.iter().zip(over) {
                    assert!(o.as_u64().unwrap() <= r.as_u64().unwrap(), "overhead {o} above round trip {r}");
                }
            }
            let big = &lines[1];
            match variant {
                Variant::Shm => {
                    assert_eq!(big["input_copies"].as_u64(), Some(0), "SHM input must be read in place");
                    assert_eq!(big["shm_replies"].as_u64(), Some(20), "Relu replies come in shared memory");
                }
                _ => assert_eq!(big["shm_replies"].as_u64(), Some(0), "no shared memory without SHM"),
            }
        }
    }

    #[test]
    fn a_plan_with_one_count_missing_is_refused_naming_the_flags() {
        let plan = Plan { sizes: &[8, 16], iters: &[10], warmup: &[1, 1], connect_timeout: Duration::from_secs(1) };
        let e = ping(&endpoint(), Variant::Copy, "test/none", false, &plan).unwrap_err().to_string();
        assert!(e.contains("--sizes, --iters and --warmup") && e.contains("(2, 1, 2)"), "{e}");
    }

    #[test]
    fn a_ping_without_a_pong_fails_in_its_timeout_naming_the_endpoint() {
        let ep = endpoint();
        let plan = Plan { sizes: &[8], iters: &[1], warmup: &[1], connect_timeout: Duration::from_secs(1) };
        let t0 = Instant::now();
        let e = format!("{:#}", ping(&ep, Variant::Copy, "test/nobody", false, &plan).unwrap_err());
        assert!(e.contains(&ep) && (e.contains("did not answer") || e.contains("cannot reach")), "{e}");
        assert!(t0.elapsed() < Duration::from_secs(15), "gave up after {:?}", t0.elapsed());
    }

    #[test]
    fn a_pong_with_a_missing_model_names_the_file() {
        let ep = endpoint();
        let o = PongOpts {
            model: PathBuf::from("/nonexistent/m.onnx"),
            kind: Kind::Relu,
            endpoint: &ep,
            variant: Variant::Copy,
            key: "test/x",
            max_bytes: 8,
            spin: false,
        };
        let e = pong(o).unwrap_err();
        assert!(format!("{e:#}").contains("/nonexistent/m.onnx"), "{e:#}");
    }
}
