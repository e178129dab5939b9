//! Stopping is clean: SIGINT/SIGTERM to `drivingagent run` flushes complete logs, writes the
//! summary of what ran and stops the supervisor it started; a `run` killed with SIGKILL leaves
//! no supervisor or worker behind (the supervisor dies with its parent, the workers with it).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod common;

/// The tests take turns: a second kernel-mode scheduler of a stack is refused (its client's
/// lock), they share one stack, and one counts the files in `/dev/shm`.
static KERNEL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn kernel_turn() -> std::sync::MutexGuard<'static, ()> {
    KERNEL.lock().unwrap_or_else(|e| e.into_inner())
}

/// Wait until the run has done at least `n` frames (read from its diagnostics service).
fn wait_frames(child: &mut Child, n: u64) -> u64 {
    let mut reader = drivingagent_runner::diag::DiagnosticsReader::open("reference").unwrap();
    let t0 = Instant::now();
    loop {
        // Only this run's snapshots: a run killed earlier may leave its last one behind.
        let done = reader
            .latest()
            .unwrap()
            .filter(|v| v["pid"].as_u64() == Some(child.id() as u64))
            .and_then(|v| v["frames"].as_u64())
            .unwrap_or(0);
        if done >= n {
            return done;
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "only {done} frame(s) after {:?}", t0.elapsed());
        if child.try_wait().unwrap().is_some() {
            let mut e = String::new();
            std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut e).unwrap();
            panic!("drivingagent run ended early:\n{e}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn stack() -> PathBuf {
    common::smoke_stack("stop-reference")
}

/// Kills the run (and through its death signal the supervisor and workers) if a test fails
/// with it still running.
struct KillOnDrop(u32);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        // SAFETY: signalling a child of this test; harmless if it already exited.
        unsafe { libc::kill(self.0 as i32, libc::SIGKILL) };
    }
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
    let _turn = kernel_turn();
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
    let _turn = kernel_turn();
    let needle = stack().display().to_string();
    for signal in [libc::SIGTERM, libc::SIGKILL] {
        let shm_before = iceoryx_segments();
        let out = tempfile::tempdir().unwrap();
        let mut child = start(&["--kernel"], out.path());
        let _guard = KillOnDrop(child.id());
        // Wait until the supervisor and its workers run.
        let t0 = Instant::now();
        while processes_naming(&needle, child.id()).iter().filter(|&&p| p != std::process::id()).count() < 3 {
            assert!(t0.elapsed() < Duration::from_secs(90), "the stack did not start");
            assert!(child.try_wait().unwrap().is_none(), "drivingagent run ended early");
            std::thread::sleep(Duration::from_millis(100));
        }
        wait_frames(&mut child, 2);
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
        if signal == libc::SIGKILL {
            // The run's own node died with it, unreleased; the supervisor, stopping on its
            // parent's death, cleans dead nodes (the run's among them), as the next `up` of
            // the stack does at start: once that one stops, nothing of either is in /dev/shm.
            let log = out.path().join("up.log");
            let mut up = Command::new(env!("CARGO_BIN_EXE_drivingagent"))
                .arg("up")
                .arg(stack())
                .stdout(std::fs::File::create(&log).unwrap())
                .stderr(Stdio::null())
                .spawn()
                .unwrap();
            let _guard = KillOnDrop(up.id());
            let t0 = Instant::now();
            // Its line "stack <name> up: N/N worker(s) ready" (a stop while starting is an error).
            while !std::fs::read_to_string(&log).unwrap_or_default().contains("worker(s) ready") {
                assert!(t0.elapsed() < Duration::from_secs(60), "`up` did not get ready");
                assert!(up.try_wait().unwrap().is_none(), "`up` ended early");
                std::thread::sleep(Duration::from_millis(100));
            }
            unsafe { libc::kill(up.id() as i32, libc::SIGTERM) };
            assert!(wait_exit(&mut up, Duration::from_secs(20)).success());
            let left: Vec<String> = iceoryx_segments().difference(&shm_before).cloned().collect();
            assert!(left.is_empty(), "left in /dev/shm after SIGKILL and the next `up`: {left:?}");
        }
    }
}

/// iceoryx2's files in /dev/shm (its global management segment aside: it outlives stacks).
fn iceoryx_segments() -> std::collections::BTreeSet<String> {
    std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("iox2_") && !n.ends_with(".global_mgmt"))
        .collect()
}

/// The parent process id of `pid` (from `/proc/<pid>/stat`).
fn ppid(pid: u32) -> Option<u32> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // "pid (comm) state ppid ...": comm may hold spaces, so split after the last ')'.
    stat[stat.rfind(')')? + 2..].split(' ').nth(1)?.parse().ok()
}

fn alive(pid: u32) -> bool {
    // A zombie is dead for this purpose (it runs nothing; its parent has not reaped it yet).
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .is_ok_and(|s| s.rfind(')').is_some_and(|i| !s[i + 2..].starts_with('Z')))
}

/// The supervisor killed with SIGKILL mid-run: its workers exit with it (none is orphaned), the
/// run says so on stderr, starts a new supervisor, and every frame still gets a control output
/// (the held fallback, flagged, until the new workers are ready; fresh after that): no frame is
/// lost or duplicated, and the summary counts the restart.
#[test]
fn a_supervisor_killed_with_sigkill_is_named_restarted_and_no_worker_is_orphaned() {
    let _turn = kernel_turn();
    let needle = stack().display().to_string();
    let out = tempfile::tempdir().unwrap();
    let mut child = start(&["--kernel"], out.path());
    let _guard = KillOnDrop(child.id());
    let me = std::process::id();
    let stack_procs =
        |run: u32| -> Vec<u32> { processes_naming(&needle, run).into_iter().filter(|&p| p != me).collect() };
    let t0 = Instant::now();
    let (sup, workers) = loop {
        let procs = stack_procs(child.id());
        let sup = procs.iter().copied().find(|&p| ppid(p) == Some(child.id()));
        if let Some(sup) = sup {
            let workers: Vec<u32> = procs.iter().copied().filter(|&p| ppid(p) == Some(sup)).collect();
            if workers.len() >= 2 {
                break (sup, workers);
            }
        }
        assert!(t0.elapsed() < Duration::from_secs(90), "the stack did not start");
        assert!(child.try_wait().unwrap().is_none(), "drivingagent run ended early");
        std::thread::sleep(Duration::from_millis(100));
    };
    let before = wait_frames(&mut child, 3);
    unsafe { libc::kill(sup as i32, libc::SIGKILL) };
    // Its workers go with it.
    let t1 = Instant::now();
    while workers.iter().any(|&w| alive(w)) {
        assert!(t1.elapsed() < Duration::from_secs(10), "workers orphaned by the supervisor's death: {workers:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
    // A new supervisor with new workers.
    let t1 = Instant::now();
    let new_sup = loop {
        let procs = stack_procs(child.id());
        if let Some(s) = procs.iter().copied().find(|&p| p != sup && ppid(p) == Some(child.id()))
            && procs.iter().filter(|&&p| ppid(p) == Some(s)).count() >= workers.len()
        {
            break s;
        }
        assert!(
            t1.elapsed() < Duration::from_secs(60),
            "no new supervisor with {} workers (run {}, old supervisor {sup}): {:?}",
            workers.len(),
            child.id(),
            procs.iter().map(|&p| (p, ppid(p))).collect::<Vec<_>>()
        );
        if child.try_wait().unwrap().is_some() {
            let mut e = String::new();
            std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut e).unwrap();
            panic!("drivingagent run ended after the supervisor's death:\n{e}");
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_ne!(new_sup, sup);
    // Long enough for its workers to be ready and used (frames are 0.5 s apart).
    wait_frames(&mut child, before + 16);
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let status = wait_exit(&mut child, Duration::from_secs(20));
    let mut stderr = String::new();
    use std::io::Read;
    child.stderr.take().unwrap().read_to_string(&mut stderr).unwrap();
    assert!(status.success(), "{status:?}\n{stderr}");
    assert!(stderr.contains(&format!("the supervisor (pid {sup}) exited")), "{stderr}");
    assert_complete_logs(out.path());
    let frames = std::fs::read_to_string(out.path().join("frames.csv")).unwrap();
    let mut rd = csv::Reader::from_reader(frames.as_bytes());
    let col = rd.headers().unwrap().iter().position(|h| h == "control_from").unwrap();
    let rows: Vec<csv::StringRecord> = rd.records().map(|r| r.unwrap()).collect();
    // Frame ids count up within a scene and start again at a scene change: each frame of the
    // source is logged once, in order (none lost, none duplicated).
    let ids: Vec<u64> = rows.iter().map(|r| r[0].parse().unwrap()).collect();
    assert!(ids.windows(2).all(|w| w[1] == w[0] + 1 || w[1] < w[0]), "a frame was lost or duplicated: {ids:?}");
    let from: Vec<&str> = rows.iter().map(|r| &r[col]).collect();
    let first_fallback = from.iter().position(|&f| f == "fallback").expect("no frame got the held fallback");
    assert!(from[..first_fallback].iter().all(|&f| f != "fallback"));
    assert!(
        from[first_fallback..].iter().any(|&f| f != "fallback"),
        "outputs never fresh again after the restart: {from:?}"
    );
    assert_ne!(from.last().copied(), Some("fallback"), "{from:?}");
    let summary = std::fs::read_to_string(out.path().join("summary.md")).unwrap();
    assert!(summary.contains("The supervisor exited and was started again 1 time(s)"), "{summary}");
    let t1 = Instant::now();
    while !stack_procs(child.id()).is_empty() {
        assert!(t1.elapsed() < Duration::from_secs(15), "left running: {:?}", stack_procs(child.id()));
        std::thread::sleep(Duration::from_millis(100));
    }
}
