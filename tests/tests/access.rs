//! Who may talk to a stack. iceoryx2 keeps a stack's services as files: shared-memory segments
//! in `/dev/shm` (the tensors, the ports' bookkeeping), service descriptions and event sockets
//! under its root folder (`/tmp/iceoryx2`). With iceoryx2's default build (no `dev_permissions`
//! feature, which this workspace does not enable) every one of them is owner-only, so a process
//! of another, unprivileged user can neither read a stack's tensors, nor write forged frames or
//! commands into its segments, nor reach its event sockets; and the OS keeps it from signalling
//! the workers. The one exception is iceoryx2's own 16-byte global management segment
//! (`*.global_mgmt`, world-writable by iceoryx2's design): it holds no stack data.
//!
//! The test runs the attempts as uid/gid 65534 (`nobody`) through `sh`, and the same script as
//! this user as a control that each attempt would be seen to succeed where it is allowed.

use std::os::unix::fs::PermissionsExt;
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use drivingagent_runtime::{Client, ClientSettings, Input};
use drivingagent_tests::TestStack;

const NOBODY: u32 = 65534;

fn iceoryx_files() -> (Vec<PathBuf>, PathBuf) {
    let shm: Vec<PathBuf> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            let n = p.file_name().unwrap().to_string_lossy().into_owned();
            n.starts_with("iox2_") && !n.ends_with(".global_mgmt")
        })
        .collect();
    (shm, PathBuf::from("/tmp/iceoryx2"))
}

/// A script that tries each access and prints `ALLOWED <what>` for each that works.
fn attempts(shm: &[PathBuf], root: &std::path::Path, worker: u32) -> String {
    let mut s = String::new();
    for f in shm.iter().take(40) {
        let f = f.display();
        s += &format!("cat '{f}' >/dev/null 2>&1 && echo 'ALLOWED read {f}'\n");
        s += &format!("( : >> '{f}' ) 2>/dev/null && echo 'ALLOWED write {f}'\n");
    }
    let r = root.display();
    s += &format!("ls '{r}' >/dev/null 2>&1 && echo 'ALLOWED list {r}'\n");
    s += &format!("ls '{r}/services' >/dev/null 2>&1 && echo 'ALLOWED list {r}/services'\n");
    s += &format!("kill -0 {worker} 2>/dev/null && echo 'ALLOWED signal worker {worker}'\n");
    s += "exit 0\n";
    s
}

#[test]
fn another_user_can_neither_read_nor_write_a_stacks_shared_memory_nor_signal_its_workers() {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("skipped: running a process as another user (uid {NOBODY}) needs root");
        return;
    }
    let stack = TestStack::new("access");
    let up = stack.up();
    let loaded = stack.load();
    let mut client = Client::connect(&loaded, ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(30)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    // One call, so the input and output segments hold a tensor.
    let x: Vec<f32> = (0..256).map(|i| i as f32 / 256.0).collect();
    client.call(0, 0, 0, &[Input::f32(&[1, 4, 8, 8], &x)], Duration::from_secs(5)).unwrap();
    let worker = client.health(0).unwrap().pid;

    let (shm, root) = iceoryx_files();
    assert!(!shm.is_empty(), "no iceoryx2 segment in /dev/shm");
    for f in &shm {
        let mode = std::fs::metadata(f).map(|m| m.permissions().mode()).unwrap_or(0);
        assert_eq!(mode & 0o077, 0, "{} is open to group or others: {:o}", f.display(), mode & 0o777);
    }
    let root_mode = std::fs::metadata(&root).unwrap().permissions().mode();
    assert_eq!(root_mode & 0o007, 0, "{} is open to others: {:o}", root.display(), root_mode & 0o777);

    let script = attempts(&shm, &root, worker);
    let as_owner = Command::new("sh").arg("-c").arg(&script).output().unwrap();
    let owner = String::from_utf8_lossy(&as_owner.stdout);
    assert!(
        owner.contains("ALLOWED read") && owner.contains("ALLOWED write") && owner.contains("ALLOWED signal"),
        "the control (the stack's own user) should be allowed everything:\n{owner}"
    );
    let as_nobody = Command::new("sh").arg("-c").arg(&script).uid(NOBODY).gid(NOBODY).output().unwrap();
    assert!(as_nobody.status.success(), "{:?}", as_nobody);
    let nobody = String::from_utf8_lossy(&as_nobody.stdout);
    assert!(nobody.trim().is_empty(), "another user reached the stack:\n{nobody}");
    // And the stack still works after the attempts.
    client.call(0, 1, 1, &[Input::f32(&[1, 4, 8, 8], &x)], Duration::from_secs(5)).unwrap();
}
