//! A tensor service grows its shared memory for larger samples only up to its limit: a sample
//! over it is refused by name before any memory is touched, nothing is sent, and the service
//! goes on serving samples within the limit.

use drivingagent_runtime::ipc::{self, SampleMeta, Sizing, TensorPublisher, TensorSubscriber, TransportError};
use drivingagent_schemas::{DType, SAMPLE_GROWTH};

fn tag(what: &str) -> String {
    format!("{what}-{}-{}", std::process::id(), std::time::UNIX_EPOCH.elapsed().unwrap().as_nanos())
}

#[test]
fn a_sample_over_the_growth_limit_is_refused_by_name_and_nothing_is_sent() {
    let tag = tag("limit");
    let node = ipc::node(&tag).unwrap();
    let sizing = Sizing { max_subscribers: 1, hold: 2, buffer: 4, history: 0 };
    let name = format!("da/{tag}/t");
    let publisher = TensorPublisher::open(&node, &name, sizing, 4096).unwrap();
    assert_eq!(publisher.limit(), 4096 * SAMPLE_GROWTH, "the default limit");
    let mut publisher = publisher.with_limit(64 << 10);
    let mut sub = TensorSubscriber::open(&node, &name, sizing).unwrap();
    let mut send =
        |n: u64| publisher.publish(SampleMeta::request(0, 0, 0), &[(DType::F32, &[1, n][..])], |_, dst| dst.fill(1));
    // Growing within the limit works (the segment is reallocated: 4 KiB -> 32 KiB).
    let a = send(8000).unwrap();
    let e = send(100_000).unwrap_err();
    match &e {
        TransportError::TooLarge { name: n, bytes, limit } => {
            assert_eq!(n, &name);
            assert!(*bytes > 400_000, "{bytes}");
            assert_eq!(*limit, 64 << 10);
        }
        other => panic!("expected TooLarge, got {other:?}"),
    }
    let text = e.to_string();
    assert!(text.contains(&name) && text.contains("65536 bytes") && text.contains("max_sample_mib"), "{text}");
    // Nothing was sent, and the sequence did not move.
    let b = send(10).unwrap();
    assert_eq!(b, a + 1);
    assert_eq!(sub.drain().unwrap(), 2);
    assert_eq!(sub.held_sequences().collect::<Vec<_>>(), vec![a, b]);
    assert_eq!(sub.find(b).unwrap().f32s(0).unwrap().len(), 10);
}

#[test]
fn a_worker_setting_sets_the_limit_and_its_default_follows_the_tensors() {
    let w = drivingagent_schemas::WorkerSettings { max_sample_mib: Some(2.0), ..Default::default() };
    assert_eq!(w.sample_limit(100), 2 << 20);
    let w = drivingagent_schemas::WorkerSettings::default();
    assert_eq!(w.sample_limit(5000), 5000 * SAMPLE_GROWTH);
}
