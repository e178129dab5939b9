//! The per-frame log and the run summary.
//!
//! Two files per run: `frames.csv` holds the decisions and what is charged from the latency
//! table — deterministic, byte-identical for the same stream at any replay speed in theoretical
//! mode with a fixed plan-policy charge — and `timing.csv` holds what was measured (wall clock), which is not:
//! the control path, the scheduler overhead and that overhead by phase of `Scheduler::step`
//! (`<phase>_us`, tool calls and the policy's decision left out as the overhead leaves them).
//!
//! FPS definitions (all *theoretical compute FPS*, from the fixed latency table, as the paper):
//! a frame's compute latency ℓ is the sum of the table latencies of every tool invoked for it
//! (inline and background); the run's average FPS is `frames / Σℓ`; σ/μ is given per frame
//! (FPS_t = 1/ℓ_t over all frames) and over windows of [`WINDOW`] frames (FPS_w = W / Σ_w ℓ).
//! ℓ includes what the frame's plan-policy decisions were charged (`policy_ms`, see
//! [`crate::sched::PolicyCharge`]); frames.csv is byte-identical between runs when that charge
//! is fixed (`--policy-latency-ms`), since a measured charge is the decisions' wall time.

use std::fmt::Write as _;
use std::io::Write;

use crate::graph::Graph;
use crate::sched::FrameRecord;
use crate::trace::PHASES;

/// Frames per window for the windowed σ/μ: the FPS calculator's window.
pub const WINDOW: usize = crate::fps::FPS_WINDOW;

/// Per-frame open-loop quality, filled by whoever knows the ground truth.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FrameMetric {
    /// L2 (m) at 1, 2, 3 s and the collision rate of the steps up to 1, 2, 3 s (VAD protocol:
    /// prefix means), `collision` under VAD's own collision rule, `collision_exact` under the
    /// exact-geometry rule (see `drivingagent_world::metrics`).
    pub l2: [f64; 3],
    pub collision: [f64; 3],
    pub collision_exact: [f64; 3],
}

pub struct FrameLog {
    frames: csv::Writer<Box<dyn Write>>,
    timing: csv::Writer<Box<dyn Write>>,
    /// One field, formatted (reused: no allocation per frame after the first).
    field: String,
    /// Per file (frames.csv, timing.csv): why it stopped (a full disk, a removed folder), if
    /// it did. A log that fails stops at that frame; the run and the other log go on.
    pub stopped: [Option<String>; 2],
}

/// The files a [`FrameLog`] writes, in the order of [`FrameLog::stopped`].
pub const LOG_FILES: [&str; 2] = ["frames.csv", "timing.csv"];

/// Format one field into `buf` and write it (the `csv` crate quotes it if it must).
fn put(w: &mut csv::Writer<Box<dyn Write>>, buf: &mut String, args: std::fmt::Arguments) -> csv::Result<()> {
    buf.clear();
    let _ = buf.write_fmt(args);
    w.write_field(buf.as_bytes())
}

impl FrameLog {
    pub fn new(g: &Graph, frames: Box<dyn Write>, timing: Box<dyn Write>) -> std::io::Result<FrameLog> {
        let (mut frames, mut timing) = (csv::Writer::from_writer(frames), csv::Writer::from_writer(timing));
        let mut header = vec!["frame", "event_time_ns", "plan"];
        header.extend(g.tools.iter().map(|t| t.name.as_str()));
        header.extend([
            "control_from",
            "theoretical_ms",
            "predicted_fps",
            "window_fps",
            "policy_called",
            "policy_ms",
            "plan_activated",
            "landed",
            "failures",
            "ego_speed",
            "scene_change",
            "plan_rejected",
            "l2_1s",
            "l2_2s",
            "l2_3s",
            "col_1s",
            "col_2s",
            "col_3s",
            "col_exact_1s",
            "col_exact_2s",
            "col_exact_3s",
            "control",
        ]);
        frames.write_record(&header)?;
        let mut timing_header: Vec<String> =
            ["frame", "control_path_us", "overhead_us", "measured_ms", "measured_window_fps", "policy_us"]
                .map(String::from)
                .into();
        // The overhead by phase (`FrameTrace::phase_overhead_ns`), then the rest of the frame.
        timing_header.extend(PHASES.iter().map(|p| format!("{p}_us")));
        timing_header.push("outside_phases_us".into());
        timing.write_record(&timing_header)?;
        Ok(FrameLog { frames, timing, field: String::with_capacity(512), stopped: [None, None] })
    }

    /// Log one frame. A file that fails to take it stops (its reason in [`FrameLog::stopped`],
    /// returned once as `Err` naming the file and the frame); the other goes on.
    pub fn write(&mut self, g: &Graph, r: &FrameRecord, metric: Option<&FrameMetric>) -> Result<(), String> {
        let mut first_error = None;
        if self.stopped[0].is_none()
            && let Err(e) = self.write_frames(g, r, metric)
        {
            let why = format!("{} stopped at frame {}: {e}", LOG_FILES[0], r.frame_id);
            self.stopped[0] = Some(why.clone());
            first_error = Some(why);
        }
        if self.stopped[1].is_none()
            && let Err(e) = self.write_timing(r)
        {
            let why = format!("{} stopped at frame {}: {e}", LOG_FILES[1], r.frame_id);
            self.stopped[1] = Some(why.clone());
            first_error.get_or_insert(why);
        }
        first_error.map_or(Ok(()), Err)
    }

    fn write_frames(&mut self, g: &Graph, r: &FrameRecord, metric: Option<&FrameMetric>) -> csv::Result<()> {
        let (w, b) = (&mut self.frames, &mut self.field);
        put(w, b, format_args!("{}", r.frame_id))?;
        put(w, b, format_args!("{}", r.event_time_ns))?;
        put(w, b, format_args!("{}", r.plan_code))?;
        for (o, why) in &r.outcome {
            let code = o.map_or('-', |o| o.code());
            match why {
                Some(w2) => put(w, b, format_args!("{code} ({w2})"))?,
                None => put(w, b, format_args!("{code}"))?,
            }
        }
        put(w, b, format_args!("{}", r.control_field.map_or("fallback", |c| g.fields[c].name.as_str())))?;
        put(w, b, format_args!("{:.3}", r.theoretical_ms))?;
        put(w, b, format_args!("{:.4}", r.predicted_fps))?;
        put(w, b, format_args!("{:.4}", r.window_fps))?;
        put(w, b, format_args!("{}", r.policy_called() as u8))?;
        put(w, b, format_args!("{:.3}", r.policy_ms))?;
        put(w, b, format_args!("{}", r.plan_activated as u8))?;
        put(w, b, format_args!("{}", r.landed))?;
        put(w, b, format_args!("{}", r.failures))?;
        put(w, b, format_args!("{:.2}", r.ego_speed))?;
        put(w, b, format_args!("{:.4}", r.scene_change))?;
        // The reasons verbatim: the csv crate quotes what needs quoting, nothing is lost.
        match &r.plan_rejected {
            Some(e) => put(w, b, format_args!("{e}"))?,
            None => w.write_field("")?,
        }
        match metric {
            Some(m) => {
                for v in m.l2.iter().chain(&m.collision).chain(&m.collision_exact) {
                    put(w, b, format_args!("{v:.4}"))?;
                }
            }
            None => {
                for _ in 0..9 {
                    w.write_field("")?;
                }
            }
        }
        b.clear();
        for (i, v) in r.control.iter().enumerate() {
            if i > 0 {
                b.push(' ');
            }
            let _ = write!(b, "{v:.4}");
        }
        w.write_field(b.as_bytes())?;
        w.write_record(None::<&[u8]>)
    }

    fn write_timing(&mut self, r: &FrameRecord) -> csv::Result<()> {
        let (t, b) = (&mut self.timing, &mut self.field);
        put(t, b, format_args!("{}", r.frame_id))?;
        put(t, b, format_args!("{:.2}", r.control_path_ns as f64 / 1e3))?;
        put(t, b, format_args!("{:.2}", r.overhead_ns as f64 / 1e3))?;
        put(t, b, format_args!("{:.4}", r.measured_ms))?;
        put(t, b, format_args!("{:.4}", r.measured_window_fps))?;
        put(t, b, format_args!("{:.2}", r.policy_wall_us))?;
        for ns in r.trace.phase_overhead_ns(r.overhead_ns) {
            put(t, b, format_args!("{:.2}", ns as f64 / 1e3))?;
        }
        t.write_record(None::<&[u8]>)
    }

    /// Flush both files; a file that fails stops as in [`FrameLog::write`]. Returns the
    /// reasons of the files that failed here.
    pub fn flush(&mut self) -> Result<(), String> {
        let mut errors = Vec::new();
        for (k, w) in [&mut self.frames, &mut self.timing].into_iter().enumerate() {
            if self.stopped[k].is_none()
                && let Err(e) = w.flush()
            {
                let why = format!("{} stopped at its last flush: {e}", LOG_FILES[k]);
                self.stopped[k] = Some(why.clone());
                errors.push(why);
            }
        }
        if errors.is_empty() { Ok(()) } else { Err(errors.join("; ")) }
    }
}

/// Accumulates a run.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    pub frames: u64,
    /// Per tool: inline runs + background dispatches.
    pub invocations: Vec<u64>,
    pub reused: Vec<u64>,
    pub skipped: Vec<u64>,
    pub degraded: Vec<u64>,
    pub frame_ms: Vec<f64>,
    pub fallbacks: u64,
    /// Frames whose control output was non-finite and not published (the held one was).
    pub nonfinite_controls: u64,
    pub policy_calls: u64,
    /// Charged to the plan policy's decisions in all (ms of theoretical compute latency, inside
    /// `frame_ms`), and their measured wall time (µs).
    pub policy_ms: f64,
    pub policy_wall_us: f64,
    pub plans_rejected: u64,
    pub failures: u64,
    pub metric_frames: u64,
    pub l2: [f64; 3],
    pub collision: [f64; 3],
    pub collision_exact: [f64; 3],
}

/// Mean and σ/μ of a list of values.
pub fn cv(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    if n == 0.0 {
        return (f64::NAN, f64::NAN);
    }
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt() / mean)
}

impl Summary {
    pub fn new(g: &Graph) -> Summary {
        let n = g.tools.len();
        Summary {
            invocations: vec![0; n],
            reused: vec![0; n],
            skipped: vec![0; n],
            degraded: vec![0; n],
            ..Default::default()
        }
    }

    pub fn add(&mut self, r: &FrameRecord, metric: Option<&FrameMetric>) {
        use crate::sched::Outcome::*;
        self.frames += 1;
        for (t, (o, why)) in r.outcome.iter().enumerate() {
            match o {
                Some(Ran | Dispatched) if !(why.is_some() && *o == Some(Dispatched)) => self.invocations[t] += 1,
                Some(Reused) => self.reused[t] += 1,
                Some(Skipped) => self.skipped[t] += 1,
                _ => {}
            }
            if why.is_some() {
                self.degraded[t] += 1;
            }
        }
        self.frame_ms.push(r.theoretical_ms);
        self.fallbacks += r.control_field.is_none() as u64;
        self.nonfinite_controls += r.nonfinite_control as u64;
        self.policy_calls += r.policy_calls as u64;
        self.policy_ms += r.policy_ms;
        self.policy_wall_us += r.policy_wall_us;
        self.plans_rejected += r.plan_rejected.is_some() as u64;
        self.failures += r.failures as u64;
        if let Some(m) = metric {
            self.metric_frames += 1;
            for k in 0..3 {
                self.l2[k] += m.l2[k];
                self.collision[k] += m.collision[k];
                self.collision_exact[k] += m.collision_exact[k];
            }
        }
    }

    /// Average theoretical compute FPS: frames / Σℓ.
    pub fn avg_fps(&self) -> f64 {
        let total: f64 = self.frame_ms.iter().sum();
        if total > 0.0 { self.frames as f64 * 1000.0 / total } else { f64::INFINITY }
    }

    /// σ/μ of FPS per frame (FPS_t = 1000/ℓ_t).
    pub fn cv_per_frame(&self) -> f64 {
        let fps: Vec<f64> = self.frame_ms.iter().filter(|&&ms| ms > 0.0).map(|ms| 1000.0 / ms).collect();
        cv(&fps).1
    }

    /// σ/μ of FPS over consecutive windows of [`WINDOW`] frames.
    pub fn cv_windowed(&self) -> f64 {
        let fps: Vec<f64> = self
            .frame_ms
            .chunks_exact(WINDOW)
            .map(|w| w.iter().sum::<f64>())
            .filter(|&s| s > 0.0)
            .map(|s| WINDOW as f64 * 1000.0 / s)
            .collect();
        cv(&fps).1
    }

    /// Mean L2 (m) and collision rate (%, VAD's rule) at 1/2/3 s over the frames with a metric.
    pub fn open_loop(&self) -> ([f64; 3], [f64; 3]) {
        let n = self.metric_frames.max(1) as f64;
        (self.l2.map(|v| v / n), self.collision.map(|v| v / n * 100.0))
    }

    /// Mean collision rate (%) at 1/2/3 s under the exact-geometry rule.
    pub fn collision_exact(&self) -> [f64; 3] {
        let n = self.metric_frames.max(1) as f64;
        self.collision_exact.map(|v| v / n * 100.0)
    }

    /// Mean charge of one plan-policy decision (ms; NaN before the first).
    pub fn policy_ms_per_call(&self) -> f64 {
        if self.policy_calls == 0 { f64::NAN } else { self.policy_ms / self.policy_calls as f64 }
    }

    /// The paper's appendix table for this run, as Markdown rows: the plan policy (named
    /// `policy`; its mean charge per decision and its calls), then each tool: latency,
    /// invocations, reuses, skips, degradations.
    pub fn tool_rows(&self, g: &Graph, policy: &str) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "| plan policy `{policy}` | {:.3} | {} | – | – | – |",
            self.policy_ms_per_call(),
            self.policy_calls
        );
        for (t, tool) in g.tools.iter().enumerate() {
            let _ = writeln!(
                s,
                "| {} | {:.2} | {} | {} | {} | {} |",
                tool.name, tool.latency_ms, self.invocations[t], self.reused[t], self.skipped[t], self.degraded[t]
            );
        }
        s
    }
}
