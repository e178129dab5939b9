//! What a tensor sample holds besides its tensors: padding is zero (never left as whatever the
//! reused shared memory held), and reading a tensor as f32 that is not f32 is a typed error.

use drivingagent_runtime::ipc::{self, SampleMeta, Sizing, TensorPublisher, TensorSubscriber};
use drivingagent_schemas::DType;
use drivingagent_schemas::wire::{HEADER_SIZE, WireError};

/// A tensor service of its own (4 KiB samples, the newest held) with one subscriber.
fn service(tag: &str) -> (iceoryx2::node::Node<ipc::Svc>, TensorPublisher, TensorSubscriber) {
    let tag = format!("{tag}-{}-{}", std::process::id(), std::time::UNIX_EPOCH.elapsed().unwrap().as_nanos());
    let node = ipc::node(&tag).unwrap();
    let sizing = Sizing { max_subscribers: 1, hold: 1, buffer: 8, history: 0 };
    let name = format!("da/{tag}/t");
    let publisher = TensorPublisher::open(&node, &name, sizing, 4096).unwrap();
    let sub = TensorSubscriber::open(&node, &name, sizing).unwrap();
    (node, publisher, sub)
}

#[test]
fn padding_is_zero_and_a_non_f32_tensor_is_not_read_as_f32() {
    let (_node, mut publisher, mut sub) = service("bytes");
    // Fill the pool's memory with a pattern first: one large sample of 0xAB everywhere.
    let dims = [1u64, 2048];
    for _ in 0..4 {
        publisher.publish(SampleMeta::request(0, 0, 0), &[(DType::U8, &dims[..])], |_, dst| dst.fill(0xAB)).unwrap();
        publisher.prepare();
    }
    sub.drain().unwrap();
    // Then a sample whose 3-byte u8 tensor leaves gaps: before the second tensor and at the end.
    let (a, b) = ([1u64, 3], [1u64, 5]);
    let seq = publisher
        .publish(SampleMeta::request(0, 0, 0), &[(DType::U8, &a[..]), (DType::I8, &b[..])], |i, dst| {
            dst.fill(i as u8 + 1)
        })
        .unwrap();
    sub.drain().unwrap();
    let s = sub.find(seq).expect("held");
    let bytes = s.bytes();
    let (t0, d0) = s.tensor(0).unwrap();
    let (t1, d1) = s.tensor(1).unwrap();
    assert_eq!((d0, d1), (&[1u8; 3][..], &[2u8; 5][..]));
    let gaps = [HEADER_SIZE..t0.byte_offset, t0.byte_offset + 3..t1.byte_offset, t1.byte_offset + 5..bytes.len()];
    for g in gaps {
        assert!(bytes[g.clone()].iter().all(|&x| x == 0), "padding {g:?} holds old bytes");
    }
    assert!(!bytes[HEADER_SIZE..t0.byte_offset].is_empty(), "the test needs a gap after the header");
    match s.f32s(0) {
        Err(WireError::WrongDType { index: 0, expected: DType::F32, found: DType::U8 }) => {}
        other => panic!("expected a dtype error, got {other:?}"),
    }
    assert_eq!(s.f32s(0).unwrap_err().to_string(), "tensor 0 is u8, f32 was asked for");
}

/// A sample written in place (`publish_in_place`, how a worker lets ONNX Runtime write its
/// outputs): a write that fails sends nothing and does not advance the sequence, so the next
/// sample is the one after the last sent; one that succeeds carries the header fields it
/// returned, `copy_ns` 0, its tensors as written and its gaps zeroed.
#[test]
fn a_failed_in_place_write_sends_nothing_and_a_good_one_is_whole() {
    let (_node, mut publisher, mut sub) = service("inplace");
    // Old bytes in the pool's memory first.
    let dims = [1u64, 2048];
    let first =
        publisher.publish(SampleMeta::request(0, 0, 0), &[(DType::U8, &dims[..])], |_, d| d.fill(0xAB)).unwrap();
    let (a, b) = ([1u64, 3], [2u64, 2]);
    let shapes = [(DType::U8, &a[..]), (DType::F32, &b[..])];
    let failed = publisher
        .publish_in_place(&shapes, |parts| -> Result<SampleMeta, String> {
            assert_eq!((parts.len(), parts[0].len(), parts[1].len()), (2, 3, 16));
            parts[0].fill(9);
            Err("the model failed".into())
        })
        .unwrap();
    assert_eq!(failed, Err("the model failed".to_string()));
    sub.drain().unwrap();
    assert_eq!(sub.held_sequences().collect::<Vec<_>>(), vec![first], "a failed write sent a sample");
    let seq = publisher
        .publish_in_place(&shapes, |parts| -> Result<SampleMeta, String> {
            parts[0].copy_from_slice(&[1, 2, 3]);
            parts[1].copy_from_slice(bytemuck::cast_slice(&[0.5f32, -1.0, 2.0, 4.0]));
            let mut meta = SampleMeta::request(7, 8, 9);
            meta.compute_ns = 1234;
            Ok(meta)
        })
        .unwrap()
        .unwrap();
    assert_eq!(seq, first + 1, "the sequence advanced past a sample never sent");
    sub.drain().unwrap();
    let s = sub.find(seq).expect("held");
    assert_eq!((s.header.request_id, s.header.frame_id, s.header.compute_ns, s.header.copy_ns), (7, 8, 1234, 0));
    let (t0, d0) = s.tensor(0).unwrap();
    let (t1, _) = s.tensor(1).unwrap();
    assert_eq!(d0, &[1u8, 2, 3][..]);
    assert_eq!(s.f32s(1).unwrap(), &[0.5f32, -1.0, 2.0, 4.0][..]);
    let bytes = s.bytes();
    let gaps = [HEADER_SIZE..t0.byte_offset, t0.byte_offset + 3..t1.byte_offset, t1.byte_offset + 16..bytes.len()];
    for g in gaps {
        assert!(bytes[g.clone()].iter().all(|&x| x == 0), "padding {g:?} holds old bytes");
    }
}
