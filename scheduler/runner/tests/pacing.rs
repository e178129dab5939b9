//! `run --repeat` replays a world source again from its start each time it ends (a soak run),
//! until `--max-frames`; `--rate HZ` paces frames at a sensor's rate of wall time;
//! `--policy-latency-ms MS` charges each plan-policy decision a fixed cost; `--stagger` gives
//! periodic refreshes phases; bad values are refused by name.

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
        (
            vec!["--source", "world:val:0..1", "--policy-latency-ms=-1"],
            "--policy-latency-ms must be a finite number ≥ 0",
        ),
        (
            vec!["--source", "world:val:0..1", "--policy-latency-ms", "NaN"],
            "--policy-latency-ms must be a finite number ≥ 0",
        ),
    ] {
        let o = run(&args, out.path());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(want), "{args:?}: {err}");
    }
}

#[test]
fn policy_latency_ms_charges_each_decision_that_fixed_cost_and_the_summary_says_so() {
    let (fixed, measured) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let args = ["--source", "world:val:0..1", "--policy", "zero-shot", "--fps", "5"];
    let o = run(&[&args[..], &["--policy-latency-ms", "651.45"]].concat(), fixed.path());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = run(&args, measured.path());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Per frame: the charge in `policy_ms`, inside `theoretical_ms`.
    let rows = |dir: &Path| -> Vec<(bool, f64, f64)> {
        let mut rd = csv::Reader::from_path(dir.join("frames.csv")).unwrap();
        let h = rd.headers().unwrap().clone();
        let col = |n: &str| h.iter().position(|x| x == n).unwrap();
        let (called, charged, total) = (col("policy_called"), col("policy_ms"), col("theoretical_ms"));
        rd.records()
            .map(|r| {
                let r = r.unwrap();
                (&r[called] == "1", r[charged].parse().unwrap(), r[total].parse().unwrap())
            })
            .collect()
    };
    let (f, m) = (rows(fixed.path()), rows(measured.path()));
    assert!(f.iter().any(|r| r.0), "the policy was asked");
    for (called, charged, total) in &f {
        assert_eq!(*charged, if *called { 651.45 } else { 0.0 });
        assert!(total >= charged);
    }
    // Measured: a zero-shot decision is microseconds, charged on its frame only.
    assert!(m.iter().all(|r| r.1 < 50.0 && (r.1 > 0.0) <= r.0), "{m:?}");
    let summary = std::fs::read_to_string(fixed.path().join("summary.md")).unwrap();
    assert!(summary.contains("each plan-policy decision charged a fixed 651.45 ms"), "{summary}");
    assert!(summary.contains("| plan policy `zero-shot` | 651.450 |"), "{summary}");
    let summary = std::fs::read_to_string(measured.path().join("summary.md")).unwrap();
    assert!(summary.contains("charged its measured wall time (mean"), "{summary}");
}

#[test]
fn stagger_gives_each_periodic_refresh_a_phase_within_its_period() {
    let (on, off) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let args = ["--source", "world:val:0..2", "--policy", "zero-shot", "--fps", "5", "--policy-latency-ms", "0"];
    let o = run(&[&args[..], &["--stagger"]].concat(), on.path());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = run(&args, off.path());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // The plan column: `R{period}` without a phase, `R{period}@{phase}` with one.
    let refreshes = |dir: &Path| -> Vec<(u64, Option<u64>)> {
        let mut rd = csv::Reader::from_path(dir.join("frames.csv")).unwrap();
        let col = rd.headers().unwrap().iter().position(|x| x == "plan").unwrap();
        rd.records()
            .flat_map(|r| {
                let plan = r.unwrap()[col].to_string();
                plan.split(' ')
                    .filter_map(|a| a.strip_prefix('R'))
                    .map(|a| match a.split_once('@') {
                        Some((p, ph)) => (p.parse().unwrap(), Some(ph.parse().unwrap())),
                        None => (a.parse().unwrap(), None),
                    })
                    .collect::<Vec<_>>()
            })
            .collect()
    };
    let (with, without) = (refreshes(on.path()), refreshes(off.path()));
    assert!(with.iter().any(|&(p, _)| p > 1), "zero-shot at 5 FPS refreshes some tool periodically");
    for &(p, ph) in &with {
        match ph {
            Some(ph) => assert!(p > 1 && ph < p, "R{p}@{ph}"),
            None => assert_eq!(p, 1, "a periodic refresh without a phase under --stagger"),
        }
    }
    assert!(without.iter().all(|&(_, ph)| ph.is_none()), "a phase without --stagger");
}
