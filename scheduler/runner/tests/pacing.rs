//! `run --repeat` replays a world source again from its start each time it ends (a soak run),
//! until `--max-frames`; `--rate HZ` paces frames at a sensor's rate of wall time; bad values
//! are refused by name.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Instant;

fn stack() -> PathBuf {
    common::smoke_stack("pacing-reference")
}

fn run(args: &[&str], out: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_drivingagent"))
        .arg("run")
        .arg(stack())
        .args(args)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

fn frame_ids(out: &Path) -> Vec<u64> {
    let mut rd = csv::Reader::from_path(out.join("frames.csv")).unwrap();
    rd.records().map(|r| r.unwrap()[0].parse().unwrap()).collect()
}

#[test]
fn repeat_replays_the_source_from_its_start_until_max_frames() {
    let once = tempfile::tempdir().unwrap();
    let o = run(&["--source", "world:val:0..1"], once.path());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let scene = frame_ids(once.path());
    assert!(scene.len() >= 2);
    let n = scene.len() * 2 + 3;
    let rep = tempfile::tempdir().unwrap();
    let o = run(&["--source", "world:val:0..1", "--repeat", "--max-frames", &n.to_string()], rep.path());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ids = frame_ids(rep.path());
    assert_eq!(ids.len(), n, "--max-frames ends a repeating run");
    let want: Vec<u64> = scene.iter().chain(&scene).chain(&scene[..3]).copied().collect();
    assert_eq!(ids, want, "each pass is the source again from its first frame");
}

#[test]
fn rate_paces_frames_at_wall_time() {
    let out = tempfile::tempdir().unwrap();
    let t0 = Instant::now();
    let o = run(&["--source", "world:val:0..1", "--rate", "40", "--max-frames", "12"], out.path());
    let took = t0.elapsed().as_secs_f64();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(frame_ids(out.path()).len(), 12);
    // A lower bound only: 11 gaps of 25 ms cannot take less (a busy machine only adds).
    assert!(took >= 11.0 / 40.0, "12 frames at 40 Hz took {took:.3} s");
}

#[test]
fn a_bad_rate_or_repeating_a_live_source_is_refused_by_name() {
    let out = tempfile::tempdir().unwrap();
    for (args, want) in [
        (vec!["--source", "world:val:0..1", "--rate", "0"], "--rate must be > 0"),
        (vec!["--source", "world:val:0..1", "--rate", "NaN"], "--rate must be > 0"),
        (vec!["--source", "iceoryx", "--repeat"], "--repeat replays a world or recording source"),
    ] {
        let o = run(&args, out.path());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(want), "{args:?}: {err}");
    }
}
