//! `drivingagent top` beside a kernel-mode run: under a pseudo-terminal (140 × 45) its screen,
//! rebuilt from the bytes it writes, shows every tool with a live state and calls, the active
//! plan, the FPS line and the memory bank's fields; `q` ends it. `--once` prints the same as
//! text, and the diagnostics service's JSON names every tool.

mod common;

use std::io::{Read, Write};
use std::os::fd::{FromRawFd, OwnedFd};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

fn stack() -> PathBuf {
    common::smoke_stack("top-reference")
}

const TOOLS: [&str; 4] = ["henet-backbone", "henet-detection", "henet-occupancy", "henet-planner"];

/// A child process killed when dropped (a failed assertion must not leave a run publishing
/// on the stack's services for the next test).
struct Guard(Option<Child>);

impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// A kernel-mode run paced to event time (2 frames a second), long enough to be looked at.
fn running() -> Guard {
    Guard(Some(
        Command::new(env!("CARGO_BIN_EXE_drivingagent"))
            .arg("run")
            .arg(stack())
            .args(["--source", "world:val:0..2", "--kernel", "--realtime", "--policy", "zero-shot"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    ))
}

fn stop(mut run: Guard) {
    let mut c = run.0.take().unwrap();
    // SAFETY: signalling our own child.
    unsafe { libc::kill(c.id() as i32, libc::SIGINT) };
    let status = c.wait().unwrap();
    assert!(status.success(), "the run did not stop cleanly: {status:?}");
}

/// Spawn `drivingagent top STACK` on a new pseudo-terminal; returns the child, the master side
/// and a screen that a reader thread keeps up to date.
fn top_on_a_pty() -> (Child, std::fs::File, Arc<Mutex<vt100::Parser>>) {
    let (mut master, mut slave) = (0, 0);
    let ws = libc::winsize { ws_row: 45, ws_col: 140, ws_xpixel: 0, ws_ypixel: 0 };
    // SAFETY: out-pointers to two ints and a valid winsize; no name buffer.
    let rc = unsafe { libc::openpty(&mut master, &mut slave, std::ptr::null_mut(), std::ptr::null(), &ws) };
    assert_eq!(rc, 0, "openpty");
    // The child must not inherit the master side (it would keep its own terminal open and,
    // with nobody reading, block on a full buffer once the test is gone).
    // SAFETY: fcntl on a descriptor openpty just returned.
    unsafe { libc::fcntl(master, libc::F_SETFD, libc::FD_CLOEXEC) };
    // SAFETY: openpty returned two fresh descriptors that we now own.
    let (master, slave) = unsafe { (OwnedFd::from_raw_fd(master), OwnedFd::from_raw_fd(slave)) };
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_drivingagent"));
    cmd.arg("top").arg(stack()).env("TERM", "xterm-256color");
    cmd.stdin(slave.try_clone().unwrap()).stdout(slave.try_clone().unwrap()).stderr(slave);
    // SAFETY: setsid in the child before exec makes the pty its controlling terminal.
    unsafe {
        use std::os::unix::process::CommandExt;
        cmd.pre_exec(|| {
            libc::setsid();
            libc::ioctl(0, libc::TIOCSCTTY, 0);
            Ok(())
        });
    }
    let child = cmd.spawn().unwrap();
    let screen = Arc::new(Mutex::new(vt100::Parser::new(45, 140, 0)));
    let mut reader = std::fs::File::from(master.try_clone().unwrap());
    let s = screen.clone();
    std::thread::spawn(move || {
        let mut buf = [0u8; 8192];
        while let Ok(n) = reader.read(&mut buf) {
            if n == 0 {
                break;
            }
            s.lock().unwrap().process(&buf[..n]);
        }
    });
    (child, std::fs::File::from(master), screen)
}

/// One test: two kernel-mode runs of one stack at once would share its services.
#[test]
fn top_live_under_a_pty_and_once_as_text() {
    live_under_a_pty();
    once_as_text();
}

fn live_under_a_pty() {
    let run = running();
    let (top, mut master, screen) = top_on_a_pty();
    let mut top = Guard(Some(top));
    let t0 = Instant::now();
    let mut text = String::new();
    let ready = |t: &str| {
        TOOLS.iter().all(|n| t.contains(n))
            && t.contains("FPS required")
            && t.contains("plan ")
            && t.contains("MEMORY BANK FIELD")
            && t.contains("bev")
            && (t.contains("ready") || t.contains("busy"))
    };
    while t0.elapsed() < Duration::from_secs(60) {
        text = screen.lock().unwrap().screen().contents();
        if ready(&text) {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(ready(&text), "top's screen after {:?}:\n{text}", t0.elapsed());
    assert!(text.contains("drivingagent top"), "{text}");
    // The calls column of the planner counts up while the run goes on.
    let calls = |t: &str| -> u64 {
        let line = t
            .lines()
            .map(|l| l.trim_start_matches(|c: char| c == '│' || c.is_whitespace()))
            .find(|l| l.starts_with("henet-planner"))
            .unwrap_or("");
        line.split_whitespace().nth(4).and_then(|c| c.parse().ok()).unwrap_or(0)
    };
    let first = calls(&text);
    let t1 = Instant::now();
    while calls(&screen.lock().unwrap().screen().contents()) <= first && t1.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(100));
    }
    let later = screen.lock().unwrap().screen().contents();
    assert!(calls(&later) > first, "the planner's calls did not move from {first}:\n{later}");
    master.write_all(b"q").unwrap();
    let t2 = Instant::now();
    let status = loop {
        if let Some(s) = top.0.as_mut().unwrap().try_wait().unwrap() {
            break s;
        }
        assert!(t2.elapsed() < Duration::from_secs(10), "top did not quit on q");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "{status:?}");
    stop(run);
}

fn once_as_text() {
    let run = running();
    let o = Command::new(env!("CARGO_BIN_EXE_drivingagent"))
        .arg("top")
        .arg(stack())
        .args(["--once", "--timeout-s", "60"])
        .output()
        .unwrap();
    stop(run);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(TOOLS.iter().all(|n| text.contains(n)) && text.contains("mode kernel"), "{text}");
    // Nothing running on a stack of another name: a clear error after the timeout.
    let dir = tempfile::tempdir().unwrap();
    let other = dir.path().join("stack.ron");
    let src = std::fs::read_to_string(stack()).unwrap();
    std::fs::write(&other, src.replacen("name: \"reference\"", "name: \"top-nothing-runs\"", 1)).unwrap();
    for sub in ["blueprint.ron", "latency_a100.ron", "models", "profiles"] {
        std::os::unix::fs::symlink(stack().parent().unwrap().join(sub), dir.path().join(sub)).unwrap();
    }
    let o = Command::new(env!("CARGO_BIN_EXE_drivingagent"))
        .arg("top")
        .arg(&other)
        .args(["--once", "--timeout-s", "0.5"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("no diagnostics on da/top-nothing-runs/diagnostics"), "{err}");
}
