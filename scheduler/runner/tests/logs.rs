//! Where a run writes. Nothing outside its `--out` folder: ONNX Runtime's telemetry, which
//! would keep a device id and an event queue in the home folder, stays off. Under a bad
//! `--out`: a folder that cannot be made fails the run at start with a clear error; a log that
//! fails mid-run (a full disk: here `frames.csv` is `/dev/full`) stops at that frame, named on
//! stderr and in the summary, while the run and the other log go on.

mod common;

use drivingagent_runtime::onnx::TELEMETRY_SWITCH;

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

/// A run with `HOME` and `XDG_CACHE_HOME` in a fresh folder, the CI markers ONNX Runtime reads
/// removed (it keeps quiet under CI on its own) and `ORT_DISABLE_TELEMETRY` as given.
fn run_in_fresh_home(home: &std::path::Path, switch: Option<&str>, extra: &[&str]) -> std::process::Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_drivingagent"));
    c.arg("run").arg(stack()).args(["--source", "world:val:0..2"]).args(extra);
    for v in ["CI", "TF_BUILD", "GITHUB_ACTIONS", "GITLAB_CI", "CIRCLECI", TELEMETRY_SWITCH] {
        c.env_remove(v);
    }
    if let Some(v) = switch {
        c.env(TELEMETRY_SWITCH, v);
    }
    c.env("HOME", home).env("XDG_CACHE_HOME", home.join(".cache")).output().unwrap()
}

fn files_under(dir: &std::path::Path) -> Vec<PathBuf> {
    let mut found = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            if e.file_type().unwrap().is_dir() {
                todo.push(e.path());
            } else {
                found.push(e.path());
            }
        }
    }
    found
}

#[test]
fn a_run_writes_nothing_outside_its_out_folder_and_onnx_runtime_telemetry_stays_off() {
    // The control: ONNX Runtime's telemetry, let run, leaves its device id and event queue in
    // the home folder, so this test sees it where it is not switched off.
    let home = tempfile::tempdir().unwrap();
    let o = run_in_fresh_home(home.path(), Some("0"), &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let left = files_under(home.path());
    assert!(
        left.iter().any(|p| p.ends_with("Microsoft/DeveloperTools/.onnxruntime/deviceid")),
        "with ORT_DISABLE_TELEMETRY=0 ONNX Runtime's telemetry should have written its device id; found {left:?}"
    );
    // By default: in-process models, and a kernel run's supervisor and workers, write nothing.
    for mode in [&[][..], &["--kernel"][..]] {
        let home = tempfile::tempdir().unwrap();
        let out = tempfile::tempdir().unwrap();
        let mut extra = mode.to_vec();
        extra.extend(["--out", out.path().to_str().unwrap()]);
        let o = run_in_fresh_home(home.path(), None, &extra);
        assert!(o.status.success(), "{mode:?}: {}", String::from_utf8_lossy(&o.stderr));
        assert_eq!(files_under(home.path()), Vec::<PathBuf>::new(), "{mode:?} wrote into the home folder");
        assert!(out.path().join("frames.csv").is_file(), "{mode:?}");
    }
}
