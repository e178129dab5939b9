//! The heartbeat's shared-memory commit (`ipc::ShmCommit`) looks at the process's `VmSize` and
//! scans `/proc/self/maps` only when it changed. Alone in its own test binary: any other test
//! thread of a harness maps memory (its stack, a malloc arena) whenever it starts, which rightly
//! makes a look scan, so beside other tests the "nothing was mapped" step could not hold.

use std::os::unix::fs::MetadataExt;

use drivingagent_runtime::ipc::{COMMIT_RESCAN_EVERY, ShmCommit};

/// A sparse file of `len` bytes in `/dev/shm`, mapped shared (unmapped and removed on drop).
struct Mapped {
    path: std::path::PathBuf,
    ptr: *mut libc::c_void,
    len: usize,
}

impl Mapped {
    fn new(len: usize) -> Mapped {
        let path = std::path::PathBuf::from(format!("/dev/shm/drivingagent-commit-test-{}", std::process::id()));
        let file = std::fs::OpenOptions::new().read(true).write(true).create(true).truncate(true).open(&path).unwrap();
        file.set_len(len as u64).unwrap();
        // SAFETY: a fresh shared mapping of a file we own, `len` bytes, never touched here.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                std::os::fd::AsRawFd::as_raw_fd(&file),
                0,
            )
        };
        assert_ne!(ptr, libc::MAP_FAILED);
        Mapped { path, ptr, len }
    }

    fn allocated(&self) -> u64 {
        std::fs::metadata(&self.path).unwrap().blocks() * 512
    }
}

impl Drop for Mapped {
    fn drop(&mut self) {
        // SAFETY: the mapping made in `new`, unmapped once.
        unsafe { libc::munmap(self.ptr, self.len) };
        let _ = std::fs::remove_file(&self.path);
    }
}

#[test]
fn the_periodic_look_scans_only_when_something_was_mapped_and_commits_it() {
    let mut commit = ShmCommit::default();
    commit.commit_if_mapped().unwrap(); // the first look scans (no baseline yet)
    let scans = commit.scans;
    commit.commit_if_mapped().unwrap();
    assert_eq!(commit.scans, scans, "nothing was mapped between two looks, yet the second scanned");

    let file = Mapped::new(4 << 20);
    assert_eq!(file.allocated(), 0, "the test file should start sparse");
    assert_eq!(commit.commit_if_mapped().unwrap(), 1, "a file mapped since the last look is committed");
    assert_eq!(commit.scans, scans + 1);
    assert!(file.allocated() >= 4 << 20, "committed: {} bytes allocated of {}", file.allocated(), 4 << 20);

    // Unchanged, it still rescans once every COMMIT_RESCAN_EVERY looks (a mapping that
    // replaced one of the same size is not seen in VmSize).
    for _ in 0..COMMIT_RESCAN_EVERY {
        commit.commit_if_mapped().unwrap();
    }
    assert_eq!(commit.scans, scans + 2);
}
