//! The stack's report generation: a counter in a small shared-memory object that the processes
//! which publish reports (the workers on `health`, the supervisor on `status`) increment after
//! each report a client must read, and that the client compares with one atomic load at each
//! frame's look, where the look was a system call on the `client/reports` event (a
//! non-blocking `recvfrom`, 3–4 µs on the 2-core machine, on the control path of every frame).
//!
//! The supervisor makes it ([`ReportGeneration::create`]) before it spawns a worker, so every
//! worker it spawns finds it ([`ReportGeneration::open`]); a client opens it when it connects
//! and again, at most once a second, while it has none. Without a supervisor there is none, and
//! the client takes its looks on the event as before (workers still notify it).
//!
//! Its life: a supervisor that stops marks it retired and unlinks it; a client that finds it
//! retired lets it go and looks for the next supervisor's. A supervisor that was killed leaves
//! it linked, and the next one of the stack takes it over as it is (a count that only grows:
//! the clients still mapping it keep seeing every change). So what is left behind after a crash
//! is one 64-byte object per stack name, reused by that stack's next supervisor.

use std::ffi::CString;
use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::sync::atomic::{AtomicU64, Ordering};

/// The object's size: the generation and the retired flag, in one cache line.
const LEN: usize = 64;

/// A mapping of the stack's report generation.
pub struct ReportGeneration {
    /// `[0]`: the generation; `[1]`: nonzero once its supervisor stopped.
    words: *const AtomicU64,
    name: CString,
}

// SAFETY: the mapping is shared memory accessed only through atomics, and lives as long as
// the value (unmapped in `drop`).
unsafe impl Send for ReportGeneration {}
unsafe impl Sync for ReportGeneration {}

impl ReportGeneration {
    /// The POSIX shared-memory name of `stack`'s generation.
    pub fn name(stack: &str) -> String {
        format!("/drivingagent-{}.reports", stack.replace('/', "_"))
    }

    /// The supervisor's: the stack's generation, made if there is none (one left by a
    /// supervisor that was killed is taken over as it is).
    pub fn create(stack: &str) -> io::Result<ReportGeneration> {
        Self::map(stack, true)
    }

    /// A worker's or a client's: the generation of the stack's supervisor, None if there is
    /// none (no supervisor, or one not yet far enough to have sized it).
    pub fn open(stack: &str) -> io::Result<Option<ReportGeneration>> {
        match Self::map(stack, false) {
            Ok(g) => Ok(Some(g)),
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e),
        }
    }

    fn map(stack: &str, create: bool) -> io::Result<ReportGeneration> {
        let name = CString::new(Self::name(stack))
            .map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, "a stack name with a NUL byte"))?;
        let flags = libc::O_RDWR | libc::O_CLOEXEC | if create { libc::O_CREAT } else { 0 };
        // SAFETY: a valid NUL-terminated name; the descriptor is owned right below.
        let fd = unsafe { libc::shm_open(name.as_ptr(), flags, 0o600) };
        if fd < 0 {
            return Err(io::Error::last_os_error());
        }
        // SAFETY: `fd` was just opened and is owned by nothing else.
        let fd = unsafe { OwnedFd::from_raw_fd(fd) };
        // SAFETY: fstat into a zeroed stat of our own.
        let mut st: libc::stat = unsafe { std::mem::zeroed() };
        if unsafe { libc::fstat(fd.as_raw_fd(), &mut st) } != 0 {
            return Err(io::Error::last_os_error());
        }
        if (st.st_size as usize) < LEN {
            if !create {
                // Made by a supervisor that has not sized it yet: there is none to read so far.
                return Err(io::Error::new(io::ErrorKind::NotFound, "not sized yet"));
            }
            // Zero-filled by the kernel; two supervisors sizing it agree.
            // SAFETY: ftruncate on a descriptor we own.
            if unsafe { libc::ftruncate(fd.as_raw_fd(), LEN as libc::off_t) } != 0 {
                return Err(io::Error::last_os_error());
            }
        }
        // SAFETY: a shared mapping of LEN bytes of an object at least that long; the pointer is
        // checked before use and unmapped in `drop`.
        let p = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                LEN,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                fd.as_raw_fd(),
                0,
            )
        };
        if p == libc::MAP_FAILED {
            return Err(io::Error::last_os_error());
        }
        Ok(ReportGeneration { words: p as *const AtomicU64, name })
    }

    fn word(&self, i: usize) -> &AtomicU64 {
        // SAFETY: the mapping holds LEN / 8 page-aligned words and lives as long as `self`.
        unsafe { &*self.words.add(i) }
    }

    /// After publishing a report a client must read: the next load sees a new generation, and
    /// the report itself (published before, and released by this increment).
    pub fn bump(&self) {
        self.word(0).fetch_add(1, Ordering::Release);
    }

    /// The generation now (one atomic load: no system call).
    pub fn load(&self) -> u64 {
        self.word(0).load(Ordering::Acquire)
    }

    /// Whether the supervisor that made it has stopped (its successor makes a new one).
    pub fn retired(&self) -> bool {
        self.word(1).load(Ordering::Acquire) != 0
    }

    /// The supervisor's, as it stops: mark it retired (a last change for the clients), then
    /// unlink it so that the next supervisor makes a new one. Once only: the name may by then
    /// be a newer supervisor's.
    pub fn retire(&self) {
        if self.word(1).swap(1, Ordering::AcqRel) != 0 {
            return;
        }
        self.bump();
        // SAFETY: a valid NUL-terminated name; unlinking an object already gone is harmless.
        unsafe { libc::shm_unlink(self.name.as_ptr()) };
    }
}

impl Drop for ReportGeneration {
    fn drop(&mut self) {
        // SAFETY: the mapping made in `map`, LEN bytes, not used after this.
        unsafe { libc::munmap(self.words as *mut libc::c_void, LEN) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stack() -> String {
        format!("reports-unit-{}", std::process::id())
    }

    /// A supervisor's increments are seen by a client's mapping; once retired, the object is
    /// gone for new openers and the old mapping says so; a new supervisor's is a new one.
    #[test]
    fn a_generation_is_shared_retired_and_made_anew() {
        let s = stack();
        assert!(ReportGeneration::open(&s).unwrap().is_none(), "none before a supervisor made it");
        let made = ReportGeneration::create(&s).unwrap();
        let seen = ReportGeneration::open(&s).unwrap().expect("made");
        let g0 = seen.load();
        made.bump();
        made.bump();
        assert_eq!(seen.load(), g0 + 2);
        assert!(!seen.retired());
        made.retire();
        assert!(seen.retired(), "the client's mapping says its supervisor stopped");
        assert!(ReportGeneration::open(&s).unwrap().is_none(), "unlinked");
        let next = ReportGeneration::create(&s).unwrap();
        let again = ReportGeneration::open(&s).unwrap().expect("made anew");
        assert!(!again.retired());
        next.bump();
        assert_eq!(again.load(), 1);
        assert!(seen.retired(), "the old mapping stays retired");
        made.retire(); // again: must not unlink the new supervisor's
        assert!(ReportGeneration::open(&s).unwrap().is_some(), "a second retire unlinked the successor's");
        next.retire();
    }

    /// A killed supervisor leaves its generation linked; the next one takes it over, and a
    /// client mapping it keeps seeing the changes.
    #[test]
    fn a_generation_left_behind_is_taken_over() {
        let s = format!("{}-left", stack());
        let first = ReportGeneration::create(&s).unwrap();
        first.bump();
        let client = ReportGeneration::open(&s).unwrap().unwrap();
        drop(first); // killed: never retired
        let second = ReportGeneration::create(&s).unwrap();
        let g = client.load();
        second.bump();
        assert_eq!(client.load(), g + 1);
        assert!(!client.retired());
        second.retire();
    }
}
