//! `drivingagent top <stack.ron>`: a live view of a running stack, like `htop` or `dora top`,
//! drawn from the diagnostics service (`crate::diag`) — it reads only what the run publishes,
//! so attaching it costs the control path nothing. `--once` prints one snapshot as text.

use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::diag::DiagnosticsReader;

fn num(v: &Value, digits: usize) -> String {
    match v.as_f64() {
        Some(x) => format!("{x:.digits$}"),
        None => "-".into(),
    }
}

fn int(v: &Value) -> String {
    v.as_u64().map_or("-".into(), |x| x.to_string())
}

/// The snapshot as lines of text (the TUI draws these; `--once` prints them).
pub fn lines(s: &Value) -> Vec<String> {
    let mut out = Vec::new();
    out.push(format!(
        "stack {}  mode {}  policy {}  frames {}  frame {}  event time {:.1} s  up {:.1} s",
        s["stack"].as_str().unwrap_or("?"),
        s["mode"].as_str().unwrap_or("?"),
        s["policy"].as_str().unwrap_or("?"),
        int(&s["frames"]),
        int(&s["frame_id"]),
        s["event_time_ns"].as_f64().unwrap_or(0.0) / 1e9,
        s["uptime_s"].as_f64().unwrap_or(0.0),
    ));
    let f = &s["fps"];
    out.push(format!(
        "FPS required {}  predicted {}  window {} (theoretical) / {} (measured)  average {}",
        num(&f["required"], 2),
        num(&f["predicted"], 2),
        num(&f["window_theoretical"], 2),
        num(&f["window_measured"], 2),
        num(&f["average"], 2),
    ));
    let p = &s["plan"];
    out.push(format!(
        "plan {}  since frame {}  by {}  policy calls {}  rejected {}",
        p["code"].as_str().unwrap_or("?"),
        int(&p["since_frame"]),
        p["author"].as_str().unwrap_or("?"),
        int(&p["policy_calls"]),
        int(&p["plans_rejected"]),
    ));
    let c = &s["control"];
    let i = &s["input"];
    out.push(format!(
        "control from {}  path p50 {} µs p99 {} µs  fallbacks {}  non-finite {}  |  input rejected {} (non-finite {})  dropped {}",
        c["from"].as_str().unwrap_or("fallback"),
        num(&c["path_us"]["p50"], 0),
        num(&c["path_us"]["p99"], 0),
        int(&c["fallbacks"]),
        int(&c["nonfinite"]),
        int(&i["rejected"]),
        int(&i["nonfinite"]),
        int(&i["dropped"]),
    ));
    out.push(String::new());
    out.push(format!(
        "{:<24} {:<7} {:<11} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>9} {:>10} {:>10}",
        "TOOL",
        "CLASS",
        "STATE",
        "PID",
        "CALLS",
        "REUSED",
        "SKIPPED",
        "FAILED",
        "RESTARTS",
        "IN FLIGHT",
        "LAST µs",
        "P99 µs"
    ));
    for t in s["tools"].as_array().into_iter().flatten() {
        out.push(format!(
            "{:<24} {:<7} {:<11} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>9} {:>10} {:>10}",
            t["name"].as_str().unwrap_or("?"),
            t["class"].as_str().unwrap_or("?"),
            t["state"].as_str().unwrap_or("?"),
            int(&t["pid"]),
            int(&t["calls"]),
            int(&t["reused"]),
            int(&t["skipped"]),
            int(&t["failures"]),
            int(&t["restarts"]),
            if t["in_flight"].as_bool() == Some(true) { "yes" } else { "" },
            num(&t["service_us"]["last"], 0),
            num(&t["service_us"]["p99"], 0),
        ));
    }
    out.push(String::new());
    out.push(format!("{:<28} {:>10} {:>12}", "MEMORY BANK FIELD", "FRAME", "AGE ms"));
    for b in s["bank"].as_array().into_iter().flatten() {
        out.push(format!(
            "{:<28} {:>10} {:>12}",
            b["field"].as_str().unwrap_or("?"),
            int(&b["frame"]),
            num(&b["age_ms"], 0)
        ));
    }
    out
}

fn stack_name(stack: &Path) -> Result<String, String> {
    let s = drivingagent_schemas::load_stack(stack, None).map_err(|d| d.to_string())?;
    Ok(s.stack.value.name.clone())
}

/// Wait up to `timeout` for a snapshot and print it.
pub fn once(stack: &Path, timeout: Duration) -> Result<(), String> {
    let name = stack_name(stack)?;
    let mut r = DiagnosticsReader::open(&name)?;
    let t0 = Instant::now();
    loop {
        if let Some(s) = r.latest()? {
            let mut o = std::io::stdout().lock();
            for l in lines(&s) {
                let _ = writeln!(o, "{l}");
            }
            return Ok(());
        }
        if t0.elapsed() > timeout {
            return Err(format!(
                "no diagnostics on da/{name}/diagnostics within {} s (is `drivingagent run` running?)",
                timeout.as_secs_f64()
            ));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The live view: redraws four times a second until `q`, Esc or Ctrl-C.
pub fn live(stack: &Path) -> Result<(), String> {
    use ratatui::crossterm::event::{self, Event, KeyCode, KeyModifiers};
    use ratatui::text::Line;
    use ratatui::widgets::{Block, Borders, Paragraph};

    let name = stack_name(stack)?;
    let mut r = DiagnosticsReader::open(&name)?;
    let mut terminal = ratatui::try_init().map_err(|e| format!("cannot open the terminal: {e}"))?;
    let result = (|| -> Result<(), String> {
        let mut last: Option<(Value, Instant)> = None;
        loop {
            if let Some(s) = r.latest()? {
                last = Some((s, Instant::now()));
            }
            let text: Vec<Line> = match &last {
                Some((s, at)) => {
                    let mut l: Vec<Line> = lines(s).into_iter().map(Line::from).collect();
                    if at.elapsed() > Duration::from_secs(2) {
                        l.insert(
                            0,
                            Line::from(format!(
                                "(no update for {:.0} s: the run may have ended)",
                                at.elapsed().as_secs_f64()
                            )),
                        );
                    }
                    l
                }
                None => vec![Line::from(format!("waiting for da/{name}/diagnostics … (start `drivingagent run`)"))],
            };
            terminal
                .draw(|f| {
                    let block =
                        Block::default().borders(Borders::ALL).title(format!(" drivingagent top — {name}  (q quits) "));
                    f.render_widget(Paragraph::new(text).block(block), f.area());
                })
                .map_err(|e| format!("cannot draw: {e}"))?;
            if event::poll(Duration::from_millis(250)).map_err(|e| e.to_string())?
                && let Event::Key(k) = event::read().map_err(|e| e.to_string())?
                && (matches!(k.code, KeyCode::Char('q') | KeyCode::Esc)
                    || (k.code == KeyCode::Char('c') && k.modifiers.contains(KeyModifiers::CONTROL)))
            {
                return Ok(());
            }
        }
    })();
    ratatui::restore();
    result
}
