//! A subscriber keeps the samples it holds from publishers that went away (a worker that
//! restarted), one dead publisher per held sample, as many as its window holds: the node's
//! expired-connection buffer (`ipc::EXPIRED_CONNECTIONS`, smaller than iceoryx2's default so
//! that each receive scans fewer slots) is large enough for every window here.

use drivingagent_runtime::ipc::{self, SampleMeta, Sizing, TensorPublisher, TensorSubscriber};
use drivingagent_schemas::DType;

#[test]
fn samples_held_from_publishers_that_went_away_stay_readable() {
    // The largest window a service here has (the frames service's).
    let hold = drivingagent_runtime::worker::frames_sizing(1).hold;
    assert!(ipc::EXPIRED_CONNECTIONS > hold, "the buffer covers a full window of dead publishers");
    let tag = format!("expired-{}-{}", std::process::id(), std::time::UNIX_EPOCH.elapsed().unwrap().as_nanos());
    let node = ipc::node(&tag).unwrap();
    let sizing = Sizing { max_subscribers: 1, hold, buffer: 8, history: 0 };
    let name = format!("da/{tag}/t");
    let mut sub = TensorSubscriber::open(&node, &name, sizing).unwrap();
    let publish = |p: &mut TensorPublisher, v: f32| {
        p.publish(SampleMeta::request(0, 0, 0), &[(DType::F32, &[1u64][..])], |_, dst| {
            dst.copy_from_slice(&v.to_le_bytes())
        })
        .unwrap()
    };
    // `hold` publishers one after another (a worker restarted `hold` times), each gone once
    // the subscriber has its one sample.
    for i in 0..hold {
        let publisher_node = ipc::node(&format!("{tag}-p{i}")).unwrap();
        let mut p = TensorPublisher::open(&publisher_node, &name, sizing, 64).unwrap();
        publish(&mut p, i as f32);
        assert_eq!(sub.drain().unwrap(), 1, "publisher {i}'s sample");
        drop(p);
        drop(publisher_node);
    }
    // A live publisher again: the subscriber connects to it and receives, holding on to the
    // dead ones' samples (the oldest one lets go of to take the new one).
    let mut live = TensorPublisher::open(&node, &name, sizing, 64).unwrap();
    let values = |sub: &TensorSubscriber| -> Vec<f32> { sub.held().map(|s| s.f32s(0).unwrap()[0]).collect() };
    assert_eq!(sub.drain().unwrap(), 0);
    assert_eq!(values(&sub), (0..hold).map(|i| i as f32).collect::<Vec<_>>(), "every dead publisher's sample");
    let next = publish(&mut live, 100.0);
    assert_eq!(sub.drain().unwrap(), 1);
    assert_eq!(sub.find(next).unwrap().f32s(0).unwrap(), &[100.0]);
    let mut want: Vec<f32> = (1..hold).map(|i| i as f32).collect();
    want.push(100.0);
    assert_eq!(values(&sub), want, "the oldest let go of, the rest still readable");
}
