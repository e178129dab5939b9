//! Peers that do not follow the protocol, against a live worker process: malformed commands
//! (every field mutated, seeded), messages of the wrong size on the command service, forged
//! completions to a client, and a consumer that holds output samples past its window. In each
//! case the worker answers what can be answered, counts what cannot, never crashes, and the
//! stack's own calls go on.

use std::time::{Duration, Instant};

use bytemuck::Zeroable;
use drivingagent_nn::fixtures::{Kind, StackOpts, ToolDef, write_stack};
use drivingagent_runtime::ipc::{self, MsgPublisher, MsgSubscriber, SampleMeta, TensorPublisher, TensorSubscriber};
use drivingagent_runtime::protocol::{
    Command, CommandKind, Completion, Health, MAX_INPUTS, Names, SOURCE_CLIENT, SOURCE_FRAMES, Status, WorkerState,
};
use drivingagent_runtime::worker::{input_sizing, stack_sizing};
use drivingagent_runtime::{Client, ClientSettings, Input};
use drivingagent_schemas::{DType, load_stack};
use drivingagent_tests::{Up, unique_name, up_stack};

const T: Duration = Duration::from_secs(10);

fn relu_stack(tag: &str) -> (tempfile::TempDir, std::path::PathBuf, Up) {
    let dir = tempfile::tempdir().unwrap();
    let defs = [ToolDef { name: "relu".into(), kind: Kind::Relu, input_field: "x0".into(), output_field: "y0".into() }];
    let path = write_stack(dir.path(), &unique_name(tag), &defs, &StackOpts::default()).unwrap();
    let up = up_stack(&path);
    (dir, path, up)
}

/// xorshift64*: the same mutations on every run.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

/// A command derived from a valid one with some fields replaced by hostile values. Never a
/// Stop (that one is obeyed by design). Sequences far in the future are rare: the worker waits
/// up to its delivery grace (20 ms) for each such input.
fn mutate(rng: &mut Rng, valid: &Command) -> Command {
    let mut c = *valid;
    let pick = |rng: &mut Rng, vals: &[u64]| vals[rng.below(vals.len() as u64) as usize];
    for _ in 0..1 + rng.below(3) {
        let any = rng.next();
        match rng.below(8) {
            0 => {
                c.kind = loop {
                    let k = pick(rng, &[0, 3, 7, u32::MAX as u64, any & 0xffff_ffff]) as u32;
                    if k != CommandKind::Stop as u32 {
                        break k;
                    }
                }
            }
            1 => c.input_count = pick(rng, &[0, 2, MAX_INPUTS as u64, MAX_INPUTS as u64 + 1, u32::MAX as u64]) as u32,
            2 => c.inputs[0].source = pick(rng, &[1, 2, 9, SOURCE_FRAMES as u64, any & 0xffff_ffff]) as u32,
            3 => c.inputs[0].tensor = pick(rng, &[1, 7, 8, 64, u32::MAX as u64]) as u32,
            4 => {
                c.inputs[0].sequence = if rng.below(50) == 0 {
                    pick(rng, &[u64::MAX, valid.inputs[0].sequence + 1000])
                } else {
                    pick(rng, &[0, valid.inputs[0].sequence.saturating_sub(40)])
                }
            }
            5 => {
                let slot = 1 + rng.below(MAX_INPUTS as u64 - 1) as usize;
                c.inputs[slot].source = rng.next() as u32;
                c.inputs[slot].sequence = rng.next();
            }
            6 => c.frame_id = rng.next(),
            _ => c.event_time_ns = rng.next(),
        }
    }
    c
}

#[test]
fn malformed_commands_to_a_live_worker_are_each_answered_and_it_keeps_serving() {
    let (_dir, path, up) = relu_stack("hostile-cmd");
    let stack = load_stack(&path, None).unwrap();
    let name = &stack.stack.value.name;
    let names = Names::new(name);
    let node = ipc::node(&format!("{name}-hostile")).unwrap();
    let health = MsgSubscriber::<Health>::open(&node, &names.health("relu"), 4, 1).unwrap();
    let t0 = Instant::now();
    let first = loop {
        if let Some(h) = health.try_recv().unwrap()
            && h.state == WorkerState::Ready as u32
        {
            break h;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "worker not ready:\n{}", up.log());
        std::thread::sleep(Duration::from_millis(5));
    };
    let mut input =
        TensorPublisher::open(&node, &names.input("relu"), input_sizing(stack_sizing(&stack)), 4096).unwrap();
    let mut out = TensorSubscriber::open(&node, &names.output("relu"), stack_sizing(&stack)).unwrap();
    let cmd = MsgPublisher::<Command>::open(&node, &names.command("relu"), 16, 0).unwrap();
    let garbage = MsgPublisher::<[u64; 5]>::open(&node, &names.command("relu"), 16, 0).unwrap();
    let done = MsgSubscriber::<Completion>::open(&node, &names.completion("relu"), 16, 0).unwrap();
    let wake = ipc::notifier(&node, &names.worker_wake("relu")).unwrap();

    let x = [1.0f32, -2.0, 3.0, -4.0];
    let seq = input
        .publish(SampleMeta::request(0, 0, 0), &[(DType::F32, &[1, 4][..])], |_, d| {
            d.copy_from_slice(bytemuck::cast_slice(&x))
        })
        .unwrap();
    let mut valid = Command::zeroed();
    valid.kind = CommandKind::Run as u32;
    valid.input_count = 1;
    valid.inputs[0].source = SOURCE_CLIENT;
    valid.inputs[0].sequence = seq;

    let mut rng = Rng(0x5eed_c0de);
    let (mut outputs, mut failures, mut garbage_sent) = (0u64, [0u64; 6], 0u32);
    const N: u64 = 3000;
    for id in 1..=N {
        if rng.below(10) == 0 {
            garbage.send(&[rng.next(); 5]).unwrap();
            garbage_sent += 1;
        }
        // One in five is the valid command, so the worker is seen serving throughout.
        let mut c = if rng.below(5) == 0 { valid } else { mutate(&mut rng, &valid) };
        c.request_id = id;
        cmd.send(&c).unwrap();
        let _ = wake.notify();
        // Exactly one reply: an output sample or a completion, with this request id.
        let t0 = Instant::now();
        let mut replies = 0;
        while replies == 0 {
            assert!(t0.elapsed() < T, "command {id} ({c:?}) got no reply:\n{}", up.log());
            out.drain_with(|h| {
                assert_eq!(h.request_id, id, "a reply to another command");
                replies += 1;
                outputs += 1;
            })
            .unwrap();
            while let Some(d) = done.try_recv().unwrap() {
                assert_eq!(d.request_id, id, "a completion of another command: {}", d.message());
                assert_ne!(d.status, Status::Ok as u32);
                assert!(!d.message().is_empty(), "a failure names its cause");
                failures[d.status.min(5) as usize] += 1;
                replies += 1;
            }
            std::hint::spin_loop();
        }
        assert_eq!(replies, 1, "command {id} was answered twice");
    }
    assert_eq!(outputs + failures.iter().sum::<u64>(), N);
    assert!(outputs >= N / 5, "the valid commands were served: {outputs}");
    assert!(failures[Status::BadCommand as usize] > 0 && failures[Status::InputMissing as usize] > 0, "{failures:?}");
    // The same process served all of it, it is ready, and it counted the wrong-size messages.
    let t0 = Instant::now();
    let last = loop {
        let mut last = None;
        while let Some(h) = health.try_recv().unwrap() {
            last = Some(h);
        }
        if let Some(h) = last
            && h.malformed == garbage_sent
        {
            break h;
        }
        assert!(t0.elapsed() < T, "the worker's health never counted {garbage_sent} malformed message(s)");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(last.pid, first.pid, "the worker was replaced:\n{}", up.log());
    assert_eq!(last.state, WorkerState::Ready as u32);
    assert!(garbage_sent > 0);
    // And the stack's own client is served as before.
    drop((cmd, garbage, done, wake));
    let mut client = Client::connect(&stack, ClientSettings::default()).unwrap();
    client.wait_ready(T).unwrap();
    let r = client.call(0, 0, 0, &[Input::f32(&[1, 4], &x)], T).unwrap();
    assert_eq!(client.output(0, r.out_sequence).unwrap().f32s(0).unwrap(), &[1.0, 0.0, 3.0, 0.0]);
}

#[test]
fn a_command_of_no_kind_is_refused_by_name_not_run() {
    let (_dir, path, up) = relu_stack("hostile-kind");
    let stack = load_stack(&path, None).unwrap();
    let names = Names::new(&stack.stack.value.name);
    let mut client = Client::connect(&stack, ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(60)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    let node = ipc::node(&format!("{}-kind", stack.stack.value.name)).unwrap();
    let cmd = MsgPublisher::<Command>::open(&node, &names.command("relu"), 16, 0).unwrap();
    let done = MsgSubscriber::<Completion>::open(&node, &names.completion("relu"), 16, 0).unwrap();
    let wake = ipc::notifier(&node, &names.worker_wake("relu")).unwrap();
    let mut c = Command::zeroed();
    c.request_id = 1 << 50;
    c.kind = 0;
    cmd.send(&c).unwrap();
    let _ = wake.notify();
    let t0 = Instant::now();
    let d = loop {
        if let Some(d) = done.try_recv().unwrap() {
            break d;
        }
        assert!(t0.elapsed() < T, "no answer to a command of kind 0");
        std::thread::sleep(Duration::from_millis(1));
    };
    assert_eq!(d.request_id, 1 << 50);
    assert_eq!(d.status, Status::BadCommand as u32);
    assert!(d.message().contains("command kind 0 is not a kind"), "{}", d.message());
    // Before, any kind but Stop ran the model: the worker's call count says it did not.
    let h = client.health(0).unwrap();
    assert_eq!(h.calls, 0, "a command of no kind was run");
}

#[test]
fn forged_completions_do_not_reach_a_call_and_are_counted() {
    let (_dir, path, up) = relu_stack("hostile-done");
    let stack = load_stack(&path, None).unwrap();
    let names = Names::new(&stack.stack.value.name);
    let mut client = Client::connect(&stack, ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(60)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    let node = ipc::node(&format!("{}-forger", stack.stack.value.name)).unwrap();
    let forger = MsgPublisher::<Completion>::open(&node, &names.completion("relu"), 16, 0).unwrap();
    let mut rng = Rng(7);
    let x = [0.5f32, -0.5];
    let mut forged = 0;
    for frame in 0..200u64 {
        // Garbage in every field, for request ids this client has not used (it counts from 1).
        for _ in 0..2 {
            let mut f = Completion::zeroed();
            f.request_id = (1 << 40) + rng.next() % (1 << 20);
            f.status = rng.next() as u32;
            f.message_len = rng.next() as u32;
            for b in f.message.iter_mut() {
                *b = rng.next() as u8;
            }
            forger.send(&f).unwrap();
            forged += 1;
        }
        let r = client.call(0, frame, 0, &[Input::f32(&[1, 2], &x)], T).unwrap();
        assert_eq!(client.output(0, r.out_sequence).unwrap().f32s(0).unwrap(), &[0.5, 0.0]);
    }
    // Every forged completion was read and dropped as a reply to no call of this client (the
    // done service keeps 16 per reader: a few may have been overwritten before they were read).
    assert!(client.stats.dropped_replies > forged / 2, "{} of {forged}", client.stats.dropped_replies);
    assert_eq!(client.stats.completed, 200);
    assert_eq!(client.stats.failed, 0);
}

#[test]
fn a_consumer_that_holds_output_samples_past_its_window_does_not_starve_the_worker() {
    use iceoryx2::prelude::*;
    let (_dir, path, up) = relu_stack("hoarder");
    let stack = load_stack(&path, None).unwrap();
    let names = Names::new(&stack.stack.value.name);
    let mut client = Client::connect(&stack, ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(60)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    // A raw iceoryx2 subscriber on the tool's output service, opened with the stack's settings
    // (as any outside reader must), that keeps every sample it can get and never lets go.
    let st = stack_sizing(&stack).settings();
    let node = NodeBuilder::new().create::<drivingagent_runtime::ipc::Svc>().unwrap();
    let service = node
        .service_builder(&names.output("relu").as_str().try_into().unwrap())
        .publish_subscribe::<[u64]>()
        .max_publishers(st.max_publishers)
        .max_subscribers(st.max_subscribers)
        .subscriber_max_buffer_size(st.subscriber_max_buffer_size)
        .subscriber_max_borrowed_samples(st.subscriber_max_borrowed_samples)
        .history_size(st.history_size)
        .enable_safe_overflow(st.enable_safe_overflow)
        .open()
        .unwrap();
    let hoarder = service.subscriber_builder().buffer_size(st.subscriber_max_buffer_size).create().unwrap();
    let mut hoard = Vec::new();
    let mut refused = None;
    let x = vec![1.0f32; 1000];
    for frame in 0..300u64 {
        let r = client.call(0, frame, 0, &[Input::f32(&[1, 1000], &x)], T);
        let r = r.unwrap_or_else(|e| panic!("call {frame} with {} samples hoarded: {e}", hoard.len()));
        assert_eq!(client.output(0, r.out_sequence).unwrap().f32s(0).unwrap().len(), 1000);
        if refused.is_none() {
            match hoarder.receive() {
                Ok(Some(s)) => hoard.push(s),
                Ok(None) => {}
                Err(e) => refused = Some(format!("{e:?}")),
            }
        }
    }
    // The hoarder got as many as it may borrow, then a typed refusal; the worker never lacked a
    // sample, because iceoryx2 sized its pool for every reader's buffer and borrows.
    assert_eq!(hoard.len(), st.subscriber_max_borrowed_samples);
    let refused = refused.expect("the hoarder was never refused");
    assert!(refused.contains("ExceedsMaxBorrow"), "{refused}");
    assert_eq!(client.stats.completed, 300);
}
