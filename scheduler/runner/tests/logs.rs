//! The run's logs under a bad `--out`: a folder that cannot be made fails the run at start with
//! a clear error; a log that fails mid-run (a full disk: here `frames.csv` is `/dev/full`) stops
//! at that frame, named on stderr and in the summary, while the run and the other log go on.

mod common;

use std::path::PathBuf;
use std::process::Command;

fn stack() -> PathBuf {
    common::smoke_stack("logs-reference")
}

#[test]
fn an_out_folder_that_cannot_be_made_fails_at_start_by_name() {
    let o = Command::new(env!("CARGO_BIN_EXE_drivingagent"))
        .arg("run")
        .arg(stack())
        .args(["--source", "world:val:0..1", "--out", "/dev/null/run"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains("cannot create `/dev/null/run`"), "{err}");
}

#[test]
fn a_log_that_fills_the_disk_stops_by_name_and_the_run_goes_on() {
    let out = tempfile::tempdir().unwrap();
    std::os::unix::fs::symlink("/dev/full", out.path().join("frames.csv")).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_drivingagent"))
        .arg("run")
        .arg(stack())
        .args(["--source", "world:val:0..3", "--out"])
        .arg(out.path())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("frames.csv stopped at") && err.contains("No space left on device"), "{err}");
    let summary = std::fs::read_to_string(out.path().join("summary.md")).unwrap();
    assert!(summary.contains("**Incomplete log**: frames.csv stopped at"), "{summary}");
    assert!(!summary.contains("timing.csv stopped"), "{summary}");
    // timing.csv has every frame the summary counts.
    let frames: usize = summary
        .lines()
        .find_map(|l| {
            let cells: Vec<&str> = l.split('|').map(str::trim).collect();
            (cells.len() > 2 && cells[1].parse::<usize>().is_ok() && l.contains('%')).then(|| cells[1].parse().unwrap())
        })
        .expect("the totals row");
    let timing = std::fs::read_to_string(out.path().join("timing.csv")).unwrap();
    assert_eq!(timing.lines().count(), frames + 1, "{summary}");
}
