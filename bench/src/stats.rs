//! Latency summaries from hdrhistogram (nanosecond samples).

use hdrhistogram::Histogram;

pub struct Recorder {
    pub hist: Histogram<u64>,
}

impl Default for Recorder {
    fn default() -> Self {
        Recorder { hist: Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("histogram bounds") }
    }
}

impl Recorder {
    pub fn record_ns(&mut self, ns: u64) {
        self.hist.saturating_record(ns.max(1));
    }
    pub fn summary(&self) -> Summary {
        let h = &self.hist;
        Summary {
            n: h.len(),
            min: h.min() as f64 / 1e3,
            p50: h.value_at_quantile(0.5) as f64 / 1e3,
            p99: h.value_at_quantile(0.99) as f64 / 1e3,
            p999: h.value_at_quantile(0.999) as f64 / 1e3,
            max: h.max() as f64 / 1e3,
        }
    }
}

/// Microseconds.
#[derive(Clone, Copy, Debug, Default)]
pub struct Summary {
    pub n: u64,
    pub min: f64,
    pub p50: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
}

/// Format microseconds with a sensible number of digits.
pub fn us(v: f64) -> String {
    if v.abs() >= 1000.0 {
        format!("{:.0}", v)
    } else if v.abs() >= 10.0 {
        format!("{:.1}", v)
    } else {
        format!("{:.2}", v)
    }
}

pub fn human_bytes(b: usize) -> String {
    match b {
        b if b >= 1 << 20 => format!("{} MiB", b >> 20),
        b if b >= 1 << 10 => format!("{} KiB", b >> 10),
        b => format!("{b} B"),
    }
}

/// A Markdown table row of an open-loop result: frames, L2 at 1/2/3 s and average (m),
/// collision at 1/2/3 s and average (%).
pub fn open_loop_md_row(label: &str, r: &drivingagent_world::OpenLoop) -> String {
    format!(
        "| {label} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |\n",
        r.frames,
        r.l2[0],
        r.l2[1],
        r.l2[2],
        r.l2_avg(),
        r.collision[0] * 100.0,
        r.collision[1] * 100.0,
        r.collision[2] * 100.0,
        r.collision_avg() * 100.0
    )
}

/// The same result as CSV fields (collision as a fraction), without a trailing newline.
pub fn open_loop_csv_fields(r: &drivingagent_world::OpenLoop) -> String {
    format!(
        "{},{},{},{},{},{},{},{},{}",
        r.frames,
        r.l2[0],
        r.l2[1],
        r.l2[2],
        r.l2_avg(),
        r.collision[0],
        r.collision[1],
        r.collision[2],
        r.collision_avg()
    )
}
