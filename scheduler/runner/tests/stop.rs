//! Stopping is clean: SIGINT/SIGTERM to `drivingagent run` flushes complete logs, writes the
//! summary of what ran and stops the supervisor it started; a `run` killed with SIGKILL leaves
//! no supervisor or worker behind (the supervisor dies with its parent, the workers with it).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod common;

fn stack() -> PathBuf {
    common::smoke_stack("stop-reference")
}

fn start(args: &[&str], out: &Path) -> Child {
    Command::new(env!("CARGO_BIN_EXE_drivingagent"))
        .arg("run")
        .arg(stack())
        .args(["--source", "world:val", "--policy", "all-on", "--realtime"])
        .args(args)
        .arg("--out")
        .arg(out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Processes (other than `except`) whose command line names `needle`.
fn processes_naming(needle: &str, except: u32) -> Vec<u32> {
    let mut found = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else { continue };
        if pid == except {
            continue;
        }
        if let Ok(c) = std::fs::read(e.path().join("cmdline"))
            && String::from_utf8_lossy(&c).contains(needle)
        {
            found.push(pid);
        }
    }
    found
}

fn wait_exit(child: &mut Child, limit: Duration) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        assert!(t0.elapsed() < limit, "drivingagent run did not stop within {limit:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn assert_complete_logs(out: &Path) {
    let frames = std::fs::read_to_string(out.join("frames.csv")).unwrap();
    let mut rd = csv::Reader::from_reader(frames.as_bytes());
    let width = rd.headers().unwrap().len();
    let rows: Vec<csv::StringRecord> = rd.records().map(|r| r.expect("a complete CSV record")).collect();
    assert!(rows.len() >= 2, "{} frames logged", rows.len());
    assert!(rows.iter().all(|r| r.len() == width), "every row has every column");
    assert!(frames.ends_with('\n'), "no line is cut");
    let timing = std::fs::read_to_string(out.join("timing.csv")).unwrap();
    assert_eq!(timing.lines().count(), rows.len() + 1, "timing.csv has a line per frame");
    let summary = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(summary.contains("Stopped by SIGINT/SIGTERM"), "{summary}");
}

#[test]
fn sigint_flushes_the_logs_and_writes_the_summary() {
    let out = tempfile::tempdir().unwrap();
    let mut child = start(&[], out.path());
    std::thread::sleep(Duration::from_millis(2500));
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let status = wait_exit(&mut child, Duration::from_secs(10));
    assert!(status.success(), "{status:?}");
    assert_complete_logs(out.path());
}

#[test]
fn in_kernel_mode_sigterm_stops_the_stack_and_sigkill_leaves_nothing_running() {
    let needle = stack().display().to_string();
    for signal in [libc::SIGTERM, libc::SIGKILL] {
        let out = tempfile::tempdir().unwrap();
        let mut child = start(&["--kernel"], out.path());
        // Wait until the supervisor and its workers run.
        let t0 = Instant::now();
        while processes_naming(&needle, child.id()).iter().filter(|&&p| p != std::process::id()).count() < 3 {
            assert!(t0.elapsed() < Duration::from_secs(90), "the stack did not start");
            assert!(child.try_wait().unwrap().is_none(), "drivingagent run ended early");
            std::thread::sleep(Duration::from_millis(100));
        }
        std::thread::sleep(Duration::from_millis(1500));
        unsafe { libc::kill(child.id() as i32, signal) };
        let status = wait_exit(&mut child, Duration::from_secs(20));
        if signal == libc::SIGTERM {
            assert!(status.success(), "{status:?}");
            assert_complete_logs(out.path());
        }
        let t0 = Instant::now();
        loop {
            let left: Vec<u32> =
                processes_naming(&needle, child.id()).into_iter().filter(|&p| p != std::process::id()).collect();
            if left.is_empty() {
                break;
            }
            assert!(t0.elapsed() < Duration::from_secs(15), "still running after signal {signal}: {left:?}");
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}
