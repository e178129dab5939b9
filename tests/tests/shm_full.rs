//! `/dev/shm` full, tested without touching the machine's: the test runs itself again inside a
//! private mount namespace (`unshare --mount`) with a small tmpfs on `/dev/shm` and on
//! iceoryx2's `/tmp/iceoryx2`, and fills that tmpfs. Skipped, with a message, where the test may
//! not create a mount namespace (not root, no `unshare`).
//!
//! What it shows: iceoryx2 zeroes each data segment when it creates it, so a running stack's
//! memory is committed; a `/dev/shm` that fills later does not touch its calls. A sample that
//! must grow its segment then fails with a typed error naming `/dev/shm`'s free space (no
//! SIGBUS, no crash), the worker goes on, and the same call works once there is room again. A
//! stack started on a full `/dev/shm` fails to start by name.

use std::io::Write;
use std::process::Command;
use std::time::Duration;

use drivingagent_nn::fixtures::{Kind, StackOpts, ToolDef, write_stack};
use drivingagent_runtime::ipc::TransportError;
use drivingagent_runtime::{CallError, Client, ClientSettings, Input};
use drivingagent_schemas::load_stack;
use drivingagent_tests::{unique_name, up_stack};

const INNER: &str = "DRIVINGAGENT_SHM_FULL_INNER";
const T: Duration = Duration::from_secs(20);

#[test]
fn a_full_dev_shm_is_a_typed_error_and_a_running_stack_goes_on() {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("skipped: mounting a private /dev/shm needs root (a mount namespace)");
        return;
    }
    let exe = std::env::current_exe().unwrap();
    let script = "mount -t tmpfs -o size=48m tmpfs /dev/shm || exit 90; \
                  mkdir -p /tmp/iceoryx2 && mount -t tmpfs -o size=16m tmpfs /tmp/iceoryx2 || exit 90; \
                  exec \"$0\" --exact inside_a_private_dev_shm --ignored --nocapture --test-threads 1";
    let out = match Command::new("unshare")
        .args(["--mount", "--propagation", "private", "sh", "-c", script])
        .arg(&exe)
        .env(INNER, "1")
        .output()
    {
        Ok(o) => o,
        Err(e) => {
            eprintln!("skipped: cannot run unshare: {e}");
            return;
        }
    };
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    if out.status.code() == Some(90) || (!out.status.success() && text.contains("unshare:")) {
        eprintln!("skipped: this machine does not let the test create a mount namespace:\n{text}");
        return;
    }
    assert!(out.status.success(), "inside the namespace ({}):\n{text}", out.status);
    assert!(text.contains("1 passed"), "the inner test did not run:\n{text}");
}

/// Fill `/dev/shm` to the last byte; returns the filler's path.
fn fill_dev_shm() -> std::path::PathBuf {
    let path = std::path::PathBuf::from("/dev/shm/drivingagent-test-filler");
    let mut f = std::fs::File::create(&path).unwrap();
    let chunk = vec![0u8; 1 << 20];
    while f.write_all(&chunk).is_ok() {}
    while f.write_all(&chunk[..4096]).is_ok() {}
    let _ = f.flush();
    path
}

#[test]
#[ignore = "run by a_full_dev_shm_is_a_typed_error_and_a_running_stack_goes_on inside a mount namespace"]
fn inside_a_private_dev_shm() {
    if std::env::var_os(INNER).is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let defs = [ToolDef { name: "relu".into(), kind: Kind::Relu, input_field: "x0".into(), output_field: "y0".into() }];
    let path = write_stack(dir.path(), &unique_name("shm-full"), &defs, &StackOpts::default()).unwrap();
    let up = up_stack(&path);
    let stack = load_stack(&path, None).unwrap();
    let mut client = Client::connect(&stack, ClientSettings::default()).unwrap();
    client.wait_ready(T).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    let small = vec![-1.0f32; 1000];
    let big = vec![2.0f32; 64 << 10]; // 256 KiB: the input service must grow its segment
    for i in 0..5 {
        client.call(0, i, 0, &[Input::f32(&[1, 1000], &small)], T).unwrap();
    }
    // The connections the calls made are committed at the worker's next heartbeat (200 ms) and
    // the client's next look (250 ms).
    std::thread::sleep(Duration::from_millis(600));
    client.poll();
    print_shm("before filling");
    let filler = fill_dev_shm();

    // The running stack's memory was committed when its segments were made: calls go on.
    for i in 0..50 {
        let r =
            client.call(0, i, 0, &[Input::f32(&[1, 1000], &small)], T).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
        assert_eq!(client.output(0, r.out_sequence).unwrap().f32s(0).unwrap()[0], 0.0);
    }
    print_shm("filled, 50 calls later");
    // A sample that needs a larger segment: a typed error naming /dev/shm, not a SIGBUS.
    let e = client.call(0, 99, 0, &[Input::f32(&[1, big.len() as u64], &big)], T).unwrap_err();
    let text = e.to_string();
    assert!(matches!(e, CallError::Transport(TransportError::Exhausted { .. })), "{e:?}");
    assert!(text.contains("/dev/shm has") && text.contains("relu/in"), "{text}");
    eprintln!("the error: {text}");
    // The worker and the client go on.
    let r = client.call(0, 100, 0, &[Input::f32(&[1, 1000], &small)], T).unwrap();
    assert_eq!(client.output(0, r.out_sequence).unwrap().f32s(0).unwrap().len(), 1000);

    // A stack started now cannot make its segments: it fails to start, by name.
    let dir2 = tempfile::tempdir().unwrap();
    let path2 = write_stack(dir2.path(), &unique_name("shm-full-2"), &defs, &StackOpts::default()).unwrap();
    let mut second = up_stack(&path2);
    let status = wait_exit(&mut second.child, Duration::from_secs(60));
    let log2 = second.log();
    eprintln!("`up` on a full /dev/shm ({status:?}):\n{log2}");
    assert!(status.is_some_and(|s| !s.success() && s.code().is_some()), "{status:?}: {log2}");
    assert!(log2.contains("of /dev/shm for its services and /dev/shm has 0 KiB free"), "{log2}");

    // Room again: the same large call goes through.
    std::fs::remove_file(&filler).unwrap();
    let r = client.call(0, 101, 0, &[Input::f32(&[1, big.len() as u64], &big)], T).unwrap();
    assert_eq!(client.output(0, r.out_sequence).unwrap().f32s(0).unwrap()[7], 2.0);
    println!("inner test done");
}

/// What the stack's files in /dev/shm take: their sizes and the memory allocated to them.
fn print_shm(when: &str) {
    use std::os::unix::fs::MetadataExt;
    let (mut n, mut len, mut alloc) = (0, 0, 0);
    for e in std::fs::read_dir("/dev/shm").unwrap().flatten() {
        if let Ok(m) = e.metadata() {
            n += 1;
            len += m.len();
            alloc += m.blocks() * 512;
        }
    }
    eprintln!("/dev/shm {when}: {n} files, {} KiB in size, {} KiB allocated", len >> 10, alloc >> 10);
}

fn wait_exit(child: &mut Option<std::process::Child>, timeout: Duration) -> Option<std::process::ExitStatus> {
    let c = child.as_mut()?;
    let t0 = std::time::Instant::now();
    while t0.elapsed() < timeout {
        if let Some(s) = c.try_wait().unwrap() {
            child.take();
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    None
}
