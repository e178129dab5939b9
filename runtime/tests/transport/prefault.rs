//! A publisher's samples can be faulted in before the first is written: a sample's first use
//! otherwise pays a page fault per 4 KiB page on the writer's path (a 128 KiB frame took
//! 150–170 µs instead of ~12 on this machine's VM). Counted by the kernel, not timed: the
//! minor page faults of this thread while it writes eight 1 MiB samples that a subscriber holds
//! (so each is a different sample of the pool).

use drivingagent_runtime::ipc::{self, SampleMeta, Sizing, TensorPublisher, TensorSubscriber};
use drivingagent_schemas::DType;

const SAMPLE: usize = 1 << 20;

fn thread_minor_faults() -> u64 {
    // SAFETY: getrusage writes one struct we own.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    assert_eq!(unsafe { libc::getrusage(libc::RUSAGE_THREAD, &mut u) }, 0);
    u.ru_minflt as u64
}

/// Minor faults while publishing eight fresh samples, with or without `prefault` first.
fn faults_writing_eight(prefault: bool) -> (u64, usize) {
    let tag =
        format!("prefault-{prefault}-{}-{}", std::process::id(), std::time::UNIX_EPOCH.elapsed().unwrap().as_nanos());
    let node = ipc::node(&tag).unwrap();
    let sizing = Sizing { max_subscribers: 1, hold: 8, buffer: 8, history: 0 };
    let name = format!("da/{tag}/t");
    let mut publisher = TensorPublisher::open(&node, &name, sizing, SAMPLE + 4096).unwrap();
    let mut sub = TensorSubscriber::open(&node, &name, sizing).unwrap();
    let faulted = if prefault { publisher.prefault().unwrap() } else { 0 };
    let dims = [(SAMPLE / 4) as u64];
    let before = thread_minor_faults();
    for _ in 0..8 {
        publisher.publish(SampleMeta::request(0, 0, 0), &[(DType::F32, &dims[..])], |_, dst| dst.fill(7)).unwrap();
    }
    let faults = thread_minor_faults() - before;
    assert_eq!(sub.drain().unwrap(), 8, "all eight arrived");
    (faults, faulted)
}

#[test]
fn prefaulted_samples_are_written_without_page_faults() {
    let pages = 8 * SAMPLE / 4096;
    let (cold, _) = faults_writing_eight(false);
    assert!(
        cold >= pages as u64 / 2,
        "without prefault each fresh sample faults its pages: {cold} faults for {pages} pages"
    );
    let (warm, faulted) = faults_writing_eight(true);
    assert!(faulted >= 8 * SAMPLE, "the whole pool's segment is faulted in: {faulted} bytes");
    assert!(warm < pages as u64 / 20, "after prefault: {warm} faults for {pages} pages (without it: {cold})");
}
