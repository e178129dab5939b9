//! What a tensor sample holds besides its tensors: padding is zero (never left as whatever the
//! reused shared memory held), and reading a tensor as f32 that is not f32 is a typed error.

use drivingagent_runtime::ipc::{self, SampleMeta, Sizing, TensorPublisher, TensorSubscriber};
use drivingagent_schemas::DType;
use drivingagent_schemas::wire::{HEADER_SIZE, WireError};

#[test]
fn padding_is_zero_and_a_non_f32_tensor_is_not_read_as_f32() {
    let tag = format!("bytes-{}-{}", std::process::id(), std::time::UNIX_EPOCH.elapsed().unwrap().as_nanos());
    let node = ipc::node(&tag).unwrap();
    let sizing = Sizing { max_subscribers: 1, hold: 1, buffer: 8, history: 0 };
    let name = format!("da/{tag}/t");
    let mut publisher = TensorPublisher::open(&node, &name, sizing, 4096).unwrap();
    let mut sub = TensorSubscriber::open(&node, &name, sizing).unwrap();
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
