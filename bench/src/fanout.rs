//! One frame read by N tools: published once on the stack's frames service and named by each
//! call (what the scheduler does for inline readers), against writing it into every reader's
//! own input sample (the copy-per-reader path, what it did before and still does for async
//! refreshes). The copies are counted by the client's own counters, not inferred.

use std::fmt::Write as _;
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{Result, anyhow};
use drivingagent_nn::fixtures::{Kind, StackOpts, ToolDef, write_stack};
use drivingagent_runtime::ipc::{self, SampleMeta, TensorPublisher};
use drivingagent_runtime::protocol::Names;
use drivingagent_runtime::worker::{frames_sizing, stream_readers};
use drivingagent_runtime::{Client, ClientSettings, Input};
use drivingagent_schemas::{DType, load_stack};

use crate::stats::{Recorder, Summary, human_bytes, us};

pub const READERS: [usize; 3] = [1, 2, 4];
const SIZES: [usize; 4] = [8, 256 << 10, 4 << 20, 16 << 20];
const T: Duration = Duration::from_secs(10);
/// The warm-up calls' deadline: the first call at a new frame size grows every reader's shared
/// memory, which took 8 s of a 16 MiB row here on a cold machine and once more than `T`.
const WARM_T: Duration = Duration::from_secs(60);

pub struct FanoutRow {
    pub readers: usize,
    pub bytes: usize,
    /// Per frame: by reference, and copied into each reader's sample.
    pub shared: Summary,
    pub copied: Summary,
    /// Per frame: wall time − the N calls' ORT time in their workers.
    pub shared_overhead: Summary,
    pub copied_overhead: Summary,
    /// Per frame, counted by the client: payload tensors written into input samples.
    pub shared_copies: f64,
    pub copied_copies: f64,
}

fn iterations(bytes: usize, quick: bool) -> usize {
    let n = if bytes >= 4 << 20 { 60 } else { 400 };
    if quick { n / 4 } else { n }
}

/// The fan-out rows: four ReduceSum tools reading one stream field `x`, blocking mode (on two
/// cores the workers share one: a spinning worker would hold the core the next one needs).
pub fn measure(dir: &Path, quick: bool, log: &mut String) -> Result<Vec<FanoutRow>> {
    let max = *READERS.iter().max().unwrap();
    let tools: Vec<ToolDef> = (0..max)
        .map(|i| ToolDef {
            name: format!("reader-{i}"),
            kind: Kind::ReduceSum,
            input_field: "x".into(),
            output_field: format!("y{i}"),
        })
        .collect();
    let name = format!("bench{}fanout", std::process::id());
    let path = write_stack(dir, &name, &tools, &StackOpts { spin_us: 0, ..Default::default() })?;
    let stack = load_stack(&path, None).map_err(|d| anyhow!("{d}"))?;
    let (mut sup, lines) = crate::transport::start_supervised(&stack, &path)?;
    let settings = ClientSettings { spin: Duration::ZERO, wake_before_reply: false, ..Default::default() };
    let mut client = Client::connect(&stack, settings)?;
    let ready_t0 = Instant::now();
    client.wait_ready(Duration::from_secs(30))?;
    eprintln!("  fan-out: {max} workers ready after {:.1} s", ready_t0.elapsed().as_secs_f64());
    let node = ipc::node(&format!("{name}-frames"))?;
    let sizing = frames_sizing(stream_readers(&stack));
    // The frames grow from 8 B to the largest size measured: no growth limit below that.
    // Quick (CI): up to 4 MiB. The first 16 MiB row grows every reader's shared memory and took
    // 14 of the quick suite's 31 s here; the larger frames take the same code path.
    let sizes: &[usize] = if quick { &SIZES[..SIZES.len() - 1] } else { &SIZES };
    let largest = sizes.iter().max().copied().unwrap_or(0);
    let mut frames =
        TensorPublisher::open(&node, &Names::new(&name).frames(), sizing, 4096)?.with_limit(largest + (1 << 20));
    let mut rows = Vec::new();
    for &bytes in sizes {
        let n = (bytes / 4).max(2);
        let data: Vec<f32> = (0..n).map(|i| (i % 13) as f32 * 0.25 - 1.0).collect();
        let dims = [1u64, n as u64];
        for readers in READERS {
            let row_t0 = Instant::now();
            let iters = iterations(bytes, quick);
            let warm = (iters / 10).max(3);
            let mut row = FanoutRow {
                readers,
                bytes,
                shared: Summary::default(),
                copied: Summary::default(),
                shared_overhead: Summary::default(),
                copied_overhead: Summary::default(),
                shared_copies: 0.0,
                copied_copies: 0.0,
            };
            for by_reference in [true, false] {
                let (mut wall, mut over) = (Recorder::default(), Recorder::default());
                let written_before = client.stats.tensors_written;
                for i in 0..iters + warm {
                    let deadline = if i < warm { WARM_T } else { T };
                    let t0 = Instant::now();
                    let mut tickets = [None; 4];
                    if by_reference {
                        let meta = SampleMeta::request(0, i as u64, i as u64);
                        let seq = frames.publish(meta, &[(DType::F32, &dims)], |_, dst| {
                            dst.copy_from_slice(bytemuck::cast_slice(&data))
                        })?;
                        for (r, t) in tickets.iter_mut().enumerate().take(readers) {
                            let input = [Input::Frame { sequence: seq, tensor: 0 }];
                            *t = Some(client.submit(r, i as u64, i as u64, &input, deadline)?);
                        }
                    } else {
                        for (r, t) in tickets.iter_mut().enumerate().take(readers) {
                            let input = [Input::f32(&dims, &data)];
                            *t = Some(client.submit(r, i as u64, i as u64, &input, deadline)?);
                        }
                    }
                    let mut compute = 0;
                    for t in tickets.iter().flatten() {
                        compute += client.wait(t)?.compute_ns;
                    }
                    let dt = t0.elapsed().as_nanos() as u64;
                    if i >= warm {
                        wall.record_ns(dt);
                        over.record_ns(dt.saturating_sub(compute));
                    }
                }
                let copies = (client.stats.tensors_written - written_before) as f64 / (iters + warm) as f64;
                if by_reference {
                    (row.shared, row.shared_overhead, row.shared_copies) = (wall.summary(), over.summary(), copies);
                } else {
                    (row.copied, row.copied_overhead, row.copied_copies) = (wall.summary(), over.summary(), copies);
                }
            }
            eprintln!(
                "  fan-out {:>8} × {readers}: by reference {} us ({} copies), copied {} us ({} copies); {:.1} s",
                human_bytes(bytes),
                us(row.shared.p50),
                row.shared_copies,
                us(row.copied.p50),
                row.copied_copies,
                row_t0.elapsed().as_secs_f64()
            );
            rows.push(row);
        }
    }
    sup.shutdown();
    log.push_str(&lines.borrow());
    Ok(rows)
}

/// The report's section and the CSV rows.
pub fn report(rows: &[FanoutRow]) -> (String, String) {
    let mut csv = String::from(
        "bytes,readers,shared_p50_us,shared_p99_us,shared_overhead_p50_us,shared_copies_per_frame,copied_p50_us,copied_p99_us,copied_overhead_p50_us,copied_copies_per_frame\n",
    );
    let mut md = String::from(
        "### One frame, N readers (the frames service)\n\nA frame of one f32 tensor read by N ReduceSum tools (blocking mode, the workers on one core). **by reference**: the frame is published once on the stack's frames service and each call names it — what the scheduler does for inline readers of a stream field; **copied**: written into each reader's own input sample — the copy-per-reader path (what a background refresh falls back to once its frame left the window before its worker took it up). *copies* = payload tensors the client wrote into input samples per frame, counted by its own counter (the one publish of the frame is not a copy: a source writes its frame once either way). *overhead* = per-frame wall time − the N calls' ORT time in their workers (p50).\n\n| frame | N | by reference p50 | p99 | overhead | copies | copied p50 | p99 | overhead | copies |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let _ = writeln!(
            csv,
            "{},{},{:.3},{:.3},{:.3},{},{:.3},{:.3},{:.3},{}",
            r.bytes,
            r.readers,
            r.shared.p50,
            r.shared.p99,
            r.shared_overhead.p50,
            r.shared_copies,
            r.copied.p50,
            r.copied.p99,
            r.copied_overhead.p50,
            r.copied_copies
        );
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            human_bytes(r.bytes),
            r.readers,
            us(r.shared.p50),
            us(r.shared.p99),
            us(r.shared_overhead.p50),
            r.shared_copies,
            us(r.copied.p50),
            us(r.copied.p99),
            us(r.copied_overhead.p50),
            r.copied_copies
        );
    }
    // Flatness: the overhead at N = 4 over N = 1, per size, both paths.
    md += "\nOverhead at N = 4 ÷ N = 1 (flat = 1; each extra reader still costs its own call round trip):\n\n| frame | by reference | copied |\n|---|---|---|\n";
    for bytes in rows.iter().map(|r| r.bytes).collect::<std::collections::BTreeSet<_>>() {
        let at = |n: usize| rows.iter().find(|r| r.bytes == bytes && r.readers == n);
        if let (Some(one), Some(four)) = (at(1), at(4)) {
            let _ = writeln!(
                md,
                "| {} | {:.2}× | {:.2}× |",
                human_bytes(bytes),
                four.shared_overhead.p50 / one.shared_overhead.p50,
                four.copied_overhead.p50 / one.copied_overhead.p50
            );
        }
    }
    let zero = rows.iter().all(|r| r.shared_copies == 0.0);
    md += &format!("\nTarget: 0 copies of the frame by reference — **{}**.\n\n", if zero { "met" } else { "not met" });
    (md, csv)
}
