//! Latency summaries from hdrhistogram (nanosecond samples).

use std::time::Instant;

use hdrhistogram::Histogram;

/// A benchmark's wall time per section, written to its log as each section ends
/// (`bench/report/data/NAME.log`), so a slow benchmark says where its time went.
pub struct Laps {
    bench: &'static str,
    since: Instant,
}

impl Laps {
    pub fn start(bench: &'static str) -> Laps {
        Laps { bench, since: Instant::now() }
    }

    /// Log the section that ends now and start the next one.
    pub fn lap(&mut self, section: &str) {
        eprintln!("{}: {section} took {:.1} s", self.bench, self.since.elapsed().as_secs_f64());
        self.since = Instant::now();
    }
}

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

/// The header of [`open_loop_md_row`]'s table, after the label column.
pub const OPEN_LOOP_MD_HEADER: &str = "| frames | L2 1 s | L2 2 s | L2 3 s | L2 avg | Col 1 s | Col 2 s | Col 3 s | Col avg | Col 1/2/3 s, exact rule | Col avg, exact |\n";

/// A Markdown table row of an open-loop result: frames, L2 at 1/2/3 s and average (m),
/// collision at 1/2/3 s and average (%) under VAD's collision rule, then under the exact rule.
pub fn open_loop_md_row(label: &str, r: &drivingagent_world::OpenLoop) -> String {
    let exact_avg = r.collision_exact.iter().sum::<f64>() / 3.0;
    format!(
        "| {label} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} / {:.3} / {:.3} | {:.3} |\n",
        r.frames,
        r.l2[0],
        r.l2[1],
        r.l2[2],
        r.l2_avg(),
        r.collision[0] * 100.0,
        r.collision[1] * 100.0,
        r.collision[2] * 100.0,
        r.collision_avg() * 100.0,
        r.collision_exact[0] * 100.0,
        r.collision_exact[1] * 100.0,
        r.collision_exact[2] * 100.0,
        exact_avg * 100.0
    )
}

/// The CSV header of [`open_loop_csv_fields`].
pub const OPEN_LOOP_CSV_HEADER: &str =
    "frames,l2_1s,l2_2s,l2_3s,l2_avg,col_1s,col_2s,col_3s,col_avg,col_exact_1s,col_exact_2s,col_exact_3s";

/// The same result as CSV fields (collision as a fraction), without a trailing newline.
pub fn open_loop_csv_fields(r: &drivingagent_world::OpenLoop) -> String {
    format!(
        "{},{},{},{},{},{},{},{},{},{},{},{}",
        r.frames,
        r.l2[0],
        r.l2[1],
        r.l2[2],
        r.l2_avg(),
        r.collision[0],
        r.collision[1],
        r.collision[2],
        r.collision_avg(),
        r.collision_exact[0],
        r.collision_exact[1],
        r.collision_exact[2]
    )
}

pub use drivingagent_world::paired::{Diff, frame_vad, scene_bootstrap};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn per_frame_averages_add_up_to_the_protocol_table() {
        use drivingagent_world::metrics::{FrameScore, OpenLoopAccumulator, Protocol};
        let mut acc = OpenLoopAccumulator::default();
        let (mut l2, mut col) = (0.0, 0.0);
        for k in 0..7 {
            let s = FrameScore {
                l2: std::array::from_fn(|t| (k * 6 + t) as f64 * 0.1),
                collision: std::array::from_fn(|t| (k + t) % 3 == 0),
                collision_exact: std::array::from_fn(|t| (k + t) % 4 == 0),
            };
            let (a, b) = frame_vad(&s);
            l2 += a / 7.0;
            col += b / 7.0;
            acc.add(s);
        }
        let r = acc.result(Protocol::Vad);
        assert!((r.l2_avg() - l2).abs() < 1e-9 && (r.collision_avg() - col).abs() < 1e-9);
    }
}
