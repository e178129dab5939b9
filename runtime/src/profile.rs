//! `drivingagent profile <stack>`: measure the fixed latency table on this machine — one
//! forward call per tool in ONNX Runtime, single intra-op thread, median of N after warm-up —
//! and write it as a `LatencyTable` RON file.

use std::path::{Path, PathBuf};

use crate::OrtModel;
use drivingagent_schemas::{DType, Dim, LatencyEntry, LatencyTable, Shape, load_stack, resolve, to_ron};

pub struct Opts {
    pub stack: PathBuf,
    pub runs: usize,
    pub warmup: usize,
    /// Where to write; default: the stack's own latency table.
    pub out: Option<PathBuf>,
    /// Write the stack's own latency table even when it was measured on (or copied from)
    /// another device. Without it, that is refused before anything is measured.
    pub force: bool,
}

/// "Intel(R) Xeon(R) …, 2 cores" from /proc/cpuinfo.
pub fn machine() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = info
        .lines()
        .find_map(|l| l.strip_prefix("model name").and_then(|r| r.split_once(':')).map(|(_, m)| m.trim().to_string()));
    let cores = crate::worker::online_cores();
    format!("{}, {cores} cores", model.unwrap_or_else(|| "unknown CPU".into()))
}

/// Today's UTC date as YYYY-MM-DD (civil-from-days, no time-zone database needed).
pub fn today() -> String {
    let days =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs() / 86_400) as i64;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + if m <= 2 { 1 } else { 0 };
    format!("{y:04}-{m:02}-{d:02}")
}

fn filler(dtype: DType, n: usize) -> Vec<u8> {
    // Deterministic, non-trivial values; integers stay small (valid token ids, indices).
    let mut out = Vec::with_capacity(n * dtype.size());
    for i in 0..n {
        let f = ((i * 2_654_435_761) % 1000) as f32 / 1000.0 - 0.5;
        match dtype {
            DType::F32 => out.extend_from_slice(&f.to_le_bytes()),
            DType::F64 => out.extend_from_slice(&(f as f64).to_le_bytes()),
            DType::I64 => out.extend_from_slice(&((i % 7) as i64).to_le_bytes()),
            DType::I32 => out.extend_from_slice(&((i % 7) as i32).to_le_bytes()),
            DType::I8 | DType::U8 | DType::Bool => out.push((i % 2) as u8),
            DType::F16 => out.extend_from_slice(&[0, 0]),
        }
    }
    out
}

/// Median latency (ms) of one forward call of the model at `path`: 1 intra-op thread, every
/// symbolic dimension 1, deterministic filler inputs already in memory, `runs` timed calls after
/// `warmup`. The method of `drivingagent profile`, also the design agent's latency probe.
pub fn median_ms(path: &Path, inputs: &[(&str, DType, &Shape)], warmup: usize, runs: usize) -> Result<f64, String> {
    let mut m = OrtModel::load(path, 1).map_err(|e| e.to_string())?;
    let data: Vec<(&str, DType, Vec<u64>, Vec<u8>)> = inputs
        .iter()
        .map(|&(name, dtype, shape)| {
            let dims: Vec<u64> = shape
                .0
                .iter()
                .map(|d| match d {
                    Dim::Fixed(n) => *n,
                    Dim::Symbol(_) => 1,
                })
                .collect();
            let n: u64 = dims.iter().product();
            (name, dtype, dims, filler(dtype, n as usize))
        })
        .collect();
    let args: Vec<(&str, DType, &[u64], &[u8])> =
        data.iter().map(|(n, d, dims, b)| (*n, *d, dims.as_slice(), b.as_slice())).collect();
    let mut times = Vec::with_capacity(runs);
    for k in 0..warmup + runs {
        let dt = m.run_timed(&args).map_err(|e| e.to_string())?;
        if k >= warmup {
            times.push(dt.as_secs_f64() * 1e3);
        }
    }
    times.sort_by(f64::total_cmp);
    times.get(times.len() / 2).copied().ok_or_else(|| "no timed runs".to_string())
}

/// Measure every tool; returns the table and where it was written.
pub fn profile(opts: &Opts) -> Result<(LatencyTable, PathBuf), String> {
    let stack = load_stack(&opts.stack, None).map_err(|d| d.to_string())?;
    let out = opts.out.clone().unwrap_or_else(|| resolve(&stack.stack.path, &stack.stack.value.latency_table));
    // The stack's own table may be another device's (the reference stack's is the paper's A100
    // table): a measurement here must not replace it unasked.
    if opts.out.is_none() && !opts.force && out.exists() {
        let device = drivingagent_schemas::load::<LatencyTable>(&out).map(|t| t.value.device);
        let here = machine();
        match device {
            Ok(d) if d == here => {}
            Ok(d) => {
                return Err(format!(
                    "`{}` is the stack's latency table for \"{d}\", not this machine (\"{here}\"): not replaced; write the measurement elsewhere with --out FILE (and charge it with `run --latency FILE`), or replace the table with --force",
                    out.display()
                ));
            }
            Err(e) => {
                return Err(format!(
                    "`{}`, the stack's latency table, does not load ({e}): not replaced; give --out FILE, or --force to replace it",
                    out.display()
                ));
            }
        }
    }
    let mut entries = Vec::new();
    for p in &stack.profiles {
        let prof = &p.value;
        let model = prof.model.as_ref().ok_or_else(|| format!("tool `{}` names no model", prof.name))?;
        let path = resolve(&p.path, &model.path);
        let inputs: Vec<(&str, DType, &Shape)> =
            model.inputs.iter().map(|t| (t.name.as_str(), t.dtype, &t.shape)).collect();
        let median = median_ms(&path, &inputs, opts.warmup, opts.runs)?;
        tracing::info!(tool = %prof.name, median_ms = median, "profiled");
        entries.push(LatencyEntry { tool: prof.name.clone(), latency_ms: median, samples: Some(opts.runs as u32) });
    }
    let version = crate::onnx::loaded_version().unwrap_or_else(|_| "?".into());
    let table = LatencyTable {
        device: machine(),
        date: today(),
        method: format!(
            "drivingagent profile: median of {} ONNX Runtime {version} forward calls after {} warm-up, 1 intra-op thread, symbolic dims = 1, inputs already in memory",
            opts.runs, opts.warmup
        ),
        entries,
    };
    let text = to_ron(&table).map_err(|e| e.to_string())?;
    write_atomic(&out, &format!("// Measured by `drivingagent profile {}`.\n{text}\n", opts.stack.display()))?;
    Ok((table, out))
}

fn write_atomic(path: &Path, text: &str) -> Result<(), String> {
    let tmp = path.with_extension("ron.tmp");
    std::fs::write(&tmp, text)
        .and_then(|_| std::fs::rename(&tmp, path))
        .map_err(|e| format!("cannot write `{}`: {e}", path.display()))
}
