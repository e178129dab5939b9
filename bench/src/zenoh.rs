//! Zenoh as a measured peer of the transport benchmark: the same call (ReduceSum and Relu on a
//! `[1, N]` f32 tensor, 8 B … 16 MiB) as a Zenoh pub/sub ping-pong between two processes on this
//! machine, pinned like the other peers, in the same run as our rows. Both ends are
//! `drivingagent-zenoh-peer` (its own crate, so that nothing else in the workspace builds
//! Zenoh); this module spawns them, reads the ping's JSON lines and writes the report section.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use anyhow::{Context, Result, anyhow};
use drivingagent_nn::fixtures::Kind;

use crate::stats::{Recorder, Summary, human_bytes, us};

/// Zenoh's variants, in the order of the report.
pub const VARIANTS: [(&str, &str); 3] = [
    ("shm", "Zenoh SHM (one provider buffer, reused)"),
    ("copy", "Zenoh, no SHM (TCP loopback, copied)"),
    ("default", "Zenoh default config (implicit copy into SHM ≥ 3 KiB)"),
];

/// One size of one Zenoh run.
pub struct ZRow {
    /// "spin" or "blocking": how both sides wait.
    pub wait: &'static str,
    pub kind: Kind,
    pub variant: &'static str,
    pub bytes: usize,
    pub rtt: Summary,
    /// Per call: round trip − the pong's ORT time for that call.
    pub per_call: Summary,
    /// Calls on which the pong copied the input before the model read it.
    pub input_copies: u64,
    /// Replies that arrived as a shared-memory buffer.
    pub shm_replies: u64,
}

/// Our figures at one size, to set beside Zenoh's.
pub struct Ours {
    pub mode: &'static str,
    pub kind: Kind,
    pub bytes: usize,
    pub per_call: Summary,
}

fn exe() -> Result<PathBuf> {
    let exe = std::env::current_exe()?.with_file_name("drivingagent-zenoh-peer");
    if exe.is_file() {
        Ok(exe)
    } else {
        Err(anyhow!(
            "`{}` not found: build it with `cargo build --release -p drivingagent-zenoh` (bench/run_all.sh builds every workspace binary)",
            exe.display()
        ))
    }
}

fn spawn(args: &[String], core: Option<usize>, stdout: Stdio) -> Result<Child> {
    let mut cmd = Command::new(exe()?);
    cmd.args(args).stdout(stdout);
    if let Some(core) = core {
        crate::transport::pin_child(&mut cmd, core);
    }
    cmd.spawn().context("spawn drivingagent-zenoh-peer")
}

/// A free TCP port on the loopback (bound, then let go for the pong to listen on).
fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

fn summary(values: &serde_json::Value, key: &str) -> Result<Summary> {
    let mut r = Recorder::default();
    for v in values[key].as_array().ok_or_else(|| anyhow!("zenoh ping: no `{key}`"))? {
        r.record_ns(v.as_u64().ok_or_else(|| anyhow!("zenoh ping: `{key}` holds a non-integer"))?);
    }
    Ok(r.summary())
}

/// One Zenoh run: every size of `sizes` for one model, variant and way of waiting.
#[allow(clippy::too_many_arguments)]
pub fn measure(
    model: &Path,
    kind: Kind,
    variant: &'static str,
    spin: bool,
    sizes: &[usize],
    iters: &[usize],
    warmup: &[usize],
    cores: (Option<usize>, Option<usize>),
) -> Result<Vec<ZRow>> {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port()?);
    let key = format!("dabench/zenoh/{}/{variant}", std::process::id());
    let kind_arg = match kind {
        Kind::Relu => "relu",
        _ => "reducesum",
    };
    let max = sizes.iter().copied().max().unwrap_or(8);
    let s = |v: &str| v.to_string();
    let join = |v: &[usize]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(",");
    let mut pong_args = vec![
        s("pong"),
        s("--model"),
        model.display().to_string(),
        s("--kind"),
        s(kind_arg),
        s("--endpoint"),
        endpoint.clone(),
        s("--variant"),
        s(variant),
        s("--key"),
        key.clone(),
        s("--max-bytes"),
        max.to_string(),
    ];
    if spin {
        pong_args.push(s("--spin"));
    }
    let mut pong = spawn(&pong_args, cores.1, Stdio::null())?;
    let mut args = vec![
        s("ping"),
        s("--endpoint"),
        endpoint,
        s("--variant"),
        s(variant),
        s("--key"),
        key,
        s("--sizes"),
        join(sizes),
        s("--iters"),
        join(iters),
        s("--warmup"),
        join(warmup),
    ];
    if spin {
        args.push(s("--spin"));
    }
    let mut ping = spawn(&args, cores.0, Stdio::piped())?;
    let out = ping.stdout.take().expect("piped stdout");
    let wait = if spin { "spin" } else { "blocking" };
    let mut rows = Vec::new();
    for line in BufReader::new(out).lines() {
        let v: serde_json::Value = serde_json::from_str(&line?).context("zenoh ping: a line that is not JSON")?;
        rows.push(ZRow {
            wait,
            kind,
            variant,
            bytes: v["bytes"].as_u64().ok_or_else(|| anyhow!("zenoh ping: no `bytes`"))? as usize,
            rtt: summary(&v, "rtt_ns")?,
            per_call: summary(&v, "per_call_overhead_ns")?,
            input_copies: v["input_copies"].as_u64().unwrap_or(0),
            shm_replies: v["shm_replies"].as_u64().unwrap_or(0),
        });
    }
    let status = ping.wait()?;
    // The ping ends the pong with an empty message; make sure it is gone either way.
    let _ = pong.kill();
    let _ = pong.wait();
    if !status.success() || rows.len() != sizes.len() {
        return Err(anyhow!(
            "zenoh ping ({variant}, {wait}, {kind_arg}) failed: {status}, {} of {} sizes measured",
            rows.len(),
            sizes.len()
        ));
    }
    Ok(rows)
}

/// The report section: per way of waiting, our per-call overhead beside each Zenoh variant's,
/// the ratios, and the targets judged on this run.
pub fn report(ours: &[Ours], zenoh: &[ZRow]) -> (String, String) {
    let mut csv = String::from(
        "wait,model,variant,bytes,rtt_p50_us,rtt_p99_us,rtt_p999_us,per_call_p50_us,per_call_p99_us,per_call_p999_us,input_copies,shm_replies,samples\n",
    );
    for z in zenoh {
        csv += &format!(
            "{},{},{},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{},{},{}\n",
            z.wait,
            z.kind.name(),
            z.variant,
            z.bytes,
            z.rtt.p50,
            z.rtt.p99,
            z.rtt.p999,
            z.per_call.p50,
            z.per_call.p99,
            z.per_call.p999,
            z.input_copies,
            z.shm_replies,
            z.rtt.n
        );
    }
    let mut md = String::from(
        "### Zenoh as a peer\n\n\
The same call as a Zenoh 1.10 pub/sub ping-pong between two processes (`drivingagent-zenoh-peer`, pinned like the other peers): the pong runs the same model through the same allocation-free ORT call as our worker, ONNX Runtime writing the output straight into the reply message (behind its 24-byte header) as it writes into our worker's output sample; both sides wait as our client and worker do in the mode: spinning on the subscriber's queue (`try_recv`) or blocked on it (`recv`). (An ORT session is not `Send`, so the pong runs the model on its waiting thread, one queue hop after Zenoh's receive task, not in a subscriber callback as Zenoh's own `z_pong` echoes.) Peer mode over a TCP loopback link, no scouting. \
**Zenoh SHM** = the ping's payload is one buffer from Zenoh's shared-memory provider, allocated once and put again on every call (as dora-rs reuses its buffers), read in place by the pong, which answers Relu from a reply buffer of its own provider reused the same way; **no SHM** = shared memory disabled on both sessions, so the payload is copied through the loopback socket both ways (Zenoh between hosts); **default** = Zenoh's default configuration with its shared-memory feature built in, which copies a regular payload of 3 KiB or more into a shared-memory pool. \
**per-call overhead** = each call's round trip − the callee's ORT time for that call (ours: the worker's; Zenoh's: the pong's), p50 / p99 / p99.9 in µs; **ours ÷ Zenoh** < 1 means ours costs less. Our adaptive mode is set beside Zenoh's blocking pair. *input copies* = calls on which the pong had to copy the payload before the model could read it (a fragmented or misaligned message), out of the timed calls.\n\n",
    );
    let find = |wait: &str, kind: Kind, variant: &str, bytes: usize| {
        zenoh.iter().find(|z| z.wait == wait && z.kind == kind && z.variant == variant && z.bytes == bytes)
    };
    let trio = |s: &Summary| format!("{} / {} / {}", us(s.p50), us(s.p99), us(s.p999));
    for (mode, wait) in [("spin", "spin"), ("blocking", "blocking"), ("adaptive", "blocking")] {
        md += &format!("#### ours in {mode} mode, Zenoh {wait}\n\n");
        if mode == "spin" {
            md += "Zenoh's sessions run their receive and transmit tasks on a Tokio runtime inside each process; pinned to one core with a thread spinning on it (the spin mode on this machine's 2 cores), those tasks get the core only when the scheduler preempts the spinner, which is what its millisecond p99 is. Zenoh is not built to be spun on; its blocking rows are its fair figure.\n\n";
        }
        md += "| model | payload | ours | ";
        for (_, label) in VARIANTS {
            md += &format!("{label} | ours ÷ it | ");
        }
        md += "input copies (SHM / no SHM / default) |\n|---|---|---|";
        md += &"---|---|".repeat(VARIANTS.len());
        md += "---|\n";
        for o in ours.iter().filter(|o| o.mode == mode) {
            md += &format!("| {} | {} | {} | ", o.kind.name(), human_bytes(o.bytes), trio(&o.per_call));
            let mut copies = Vec::new();
            for (v, _) in VARIANTS {
                match find(wait, o.kind, v, o.bytes) {
                    Some(z) => {
                        md += &format!("{} | {:.2}× | ", trio(&z.per_call), o.per_call.p50 / z.per_call.p50);
                        copies.push(format!("{}/{}", z.input_copies, z.rtt.n));
                    }
                    None => {
                        md += "– | – | ";
                        copies.push("–".into());
                    }
                }
            }
            md += &format!("{} |\n", copies.join(" · "));
        }
        md += "\n";
    }
    md += "#### Against Zenoh: targets (this run)\n\n| target | measured | verdict |\n|---|---|---|\n";
    let verdict = |ok: bool| if ok { "met" } else { "**not met**" };
    for (mode, wait) in [("spin", "spin"), ("blocking", "blocking"), ("adaptive", "blocking")] {
        let pairs: Vec<(&Ours, &ZRow)> = ours
            .iter()
            .filter(|o| o.mode == mode)
            .filter_map(|o| find(wait, o.kind, "shm", o.bytes).map(|z| (o, z)))
            .collect();
        if pairs.is_empty() {
            continue;
        }
        let worse: Vec<String> = pairs
            .iter()
            .filter(|(o, z)| o.per_call.p50 > z.per_call.p50)
            .map(|(o, z)| {
                format!(
                    "{} {}: {} vs {} µs",
                    o.kind.name(),
                    human_bytes(o.bytes),
                    us(o.per_call.p50),
                    us(z.per_call.p50)
                )
            })
            .collect();
        let worst = pairs.iter().map(|(o, z)| o.per_call.p50 / z.per_call.p50).fold(f64::MIN, f64::max);
        md += &format!(
            "| ours ({mode}) ≤ Zenoh SHM ({wait}) at every size, per-call overhead p50 | worst ours ÷ Zenoh {worst:.2}×{} | {} |\n",
            if worse.is_empty() { String::new() } else { format!("; Zenoh wins at {}", worse.join(", ")) },
            verdict(worse.is_empty())
        );
        for kind in [Kind::ReduceSum, Kind::Relu] {
            if let Some(o) = ours.iter().find(|o| o.mode == mode && o.kind == kind && o.bytes == 16 << 20)
                && let Some(z) = find(wait, kind, "copy", 16 << 20)
            {
                let ratio = z.per_call.p50 / o.per_call.p50;
                md += &format!(
                    "| ours ({mode}) ≥ 10× better than Zenoh without SHM ({wait}) at 16 MiB, {} | {} µs vs {} µs = {ratio:.0}× | {} |\n",
                    kind.name(),
                    us(z.per_call.p50),
                    us(o.per_call.p50),
                    verdict(ratio >= 10.0)
                );
            }
        }
    }
    md += "\n";
    (md, csv)
}
