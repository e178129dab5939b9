//! A subscriber holds exactly its window: the newest `hold` samples, also across drains that
//! receive nothing, and it releases the oldest only when a newer one has arrived.

use drivingagent_runtime::ipc::{self, SampleMeta, Sizing, TensorPublisher, TensorSubscriber};
use drivingagent_schemas::DType;

#[test]
fn the_hold_window_keeps_the_newest_samples_across_empty_drains() {
    let tag = format!("hold-{}-{}", std::process::id(), std::time::UNIX_EPOCH.elapsed().unwrap().as_nanos());
    let node = ipc::node(&tag).unwrap();
    let sizing = Sizing { max_subscribers: 1, hold: 3, buffer: 8, history: 0 };
    let name = format!("da/{tag}/t");
    let mut publisher = TensorPublisher::open(&node, &name, sizing, 64).unwrap();
    let mut sub = TensorSubscriber::open(&node, &name, sizing).unwrap();
    let mut publish = |v: f32| {
        publisher
            .publish(SampleMeta::request(0, 0, 0), &[(DType::F32, &[1u64][..])], |_, dst| {
                dst.copy_from_slice(&v.to_le_bytes())
            })
            .unwrap()
    };
    let seqs: Vec<u64> = (0..5).map(|i| publish(i as f32)).collect();
    assert_eq!(sub.drain().unwrap(), 5);
    assert_eq!(sub.held_sequences().collect::<Vec<_>>(), seqs[2..].to_vec(), "the newest 3 after a burst");
    for _ in 0..3 {
        assert_eq!(sub.drain().unwrap(), 0);
        assert_eq!(sub.held_sequences().collect::<Vec<_>>(), seqs[2..].to_vec(), "an empty drain released a sample");
    }
    let next = publish(5.0);
    assert_eq!(sub.drain().unwrap(), 1);
    assert_eq!(sub.held_sequences().collect::<Vec<_>>(), vec![seqs[3], seqs[4], next]);
    assert_eq!(sub.find(next).unwrap().f32s(0).unwrap(), &[5.0]);
}
