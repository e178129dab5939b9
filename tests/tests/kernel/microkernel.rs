//! The microkernel across processes: supervisor, workers, client.

use std::time::{Duration, Instant};

use drivingagent_runtime::ipc::services_under;
use drivingagent_runtime::{CallError, Client, ClientSettings, Input, OrtModel};
use drivingagent_tests::{TestStack, alive};

const T: Duration = Duration::from_secs(5);

fn bev(frame: u64) -> Vec<f32> {
    (0..256).map(|i| ((i as u64 * 7 + frame * 13) % 17) as f32 / 17.0 - 0.5).collect()
}

fn command(frame: u64) -> [f32; 3] {
    let mut c = [0.0; 3];
    c[(frame % 3) as usize] = 1.0;
    c
}

#[test]
fn three_workers_1000_chained_calls_match_in_process_ort() {
    let stack = TestStack::new("chain");
    let up = stack.up();
    let loaded = stack.load();
    let mut client = Client::connect(&loaded, ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(30)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    let (enc, plan, score) = (0, 1, 2);

    let mut ref_enc = OrtModel::load(&stack.path("models/encoder.onnx"), 1).unwrap();
    let mut ref_plan = OrtModel::load(&stack.path("models/planner.onnx"), 1).unwrap();
    let mut ref_score = OrtModel::load(&stack.path("models/scorer.onnx"), 1).unwrap();

    let mut calls = 0;
    let mut frame = 0u64;
    while calls < 1000 {
        let (x, c) = (bev(frame), command(frame));
        let t = frame * 500_000_000;
        let e = client.call(enc, frame, t, &[Input::f32(&[1, 4, 8, 8], &x)], T).unwrap();
        // The planner reads the encoder's output in place (no copy) plus its own command.
        let p = client
            .call(
                plan,
                frame,
                t,
                &[Input::Output { tool: enc, sequence: e.out_sequence, tensor: 0 }, Input::f32(&[1, 3], &c)],
                T,
            )
            .unwrap();
        let s = client
            .call(score, frame, t, &[Input::Output { tool: plan, sequence: p.out_sequence, tensor: 0 }], T)
            .unwrap();
        calls += 3;

        let want_feat = ref_enc.run_f32(&[("bev", &[1, 4, 8, 8], &x)]).unwrap().remove(0).2;
        let want_traj = ref_plan.run_f32(&[("feat", &[1, 16], &want_feat), ("cmd", &[1, 3], &c)]).unwrap().remove(0).2;
        let want_score = ref_score.run_f32(&[("traj", &[1, 12], &want_traj)]).unwrap().remove(0).2;
        assert_eq!(client.output(enc, e.out_sequence).unwrap().f32s(0).unwrap(), &want_feat[..], "frame {frame}");
        assert_eq!(client.output(plan, p.out_sequence).unwrap().f32s(0).unwrap(), &want_traj[..], "frame {frame}");
        let got = client.output(score, s.out_sequence).unwrap();
        assert_eq!(got.f32s(0).unwrap(), &want_score[..], "frame {frame}");
        assert_eq!(got.header.frame_id, frame);
        frame += 1;
    }
    assert_eq!(client.stats.completed, calls as u64);
    assert_eq!(client.stats.failed + client.stats.timed_out, 0);
}

#[test]
fn a_wrong_shape_gets_an_error_reply_and_the_next_call_succeeds() {
    let stack = TestStack::new("shape");
    let up = stack.up();
    let mut client = Client::connect(&stack.load(), ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(30)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    let bad = vec![0.0f32; 4 * 8 * 7];
    let e = client.call(0, 0, 0, &[Input::f32(&[1, 4, 8, 7], &bad)], T).unwrap_err();
    match &e {
        CallError::ShapeRejected { tool, message } => {
            assert_eq!(tool, "demo-encoder");
            assert!(message.starts_with("input `bev`: expected f32 (B, 4, 8, 8), given f32 (1, 4, 8, 7)"), "{message}");
        }
        other => panic!("expected ShapeRejected, got {other}"),
    }
    let wrong_dtype = vec![0i64; 256];
    let e = client
        .call(
            0,
            0,
            0,
            &[Input::Tensor {
                dtype: drivingagent_schemas::DType::I64,
                dims: &[1, 4, 8, 8],
                data: bytemuck_bytes(&wrong_dtype),
            }],
            T,
        )
        .unwrap_err();
    assert!(e.to_string().contains("expected f32 (B, 4, 8, 8), given i64 (1, 4, 8, 8)"), "{e}");
    // A reference to a sample the worker does not hold.
    let e = client
        .call(1, 0, 0, &[Input::Output { tool: 0, sequence: 999, tensor: 0 }, Input::f32(&[1, 3], &[1.0, 0.0, 0.0])], T)
        .unwrap_err();
    assert!(matches!(e, CallError::InputMissing { .. }) && e.to_string().contains("sample 999 is not held"), "{e}");
    // Batch symbols must agree across inputs.
    let feat = vec![0.0f32; 32];
    let e = client.call(1, 0, 0, &[Input::f32(&[2, 16], &feat), Input::f32(&[1, 3], &[1.0, 0.0, 0.0])], T).unwrap_err();
    assert!(e.to_string().contains("`B` is 2 in another input"), "{e}");
    // The worker kept serving.
    let ok = client.call(0, 1, 1, &[Input::f32(&[1, 4, 8, 8], &bev(1))], T).unwrap();
    assert_eq!(client.output(0, ok.out_sequence).unwrap().f32s(0).unwrap().len(), 16);
    // A batch of 3 works too (symbolic B).
    let x3: Vec<f32> = (0..3).flat_map(bev).collect();
    let ok = client.call(0, 2, 2, &[Input::f32(&[3, 4, 8, 8], &x3)], T).unwrap();
    assert_eq!(client.output(0, ok.out_sequence).unwrap().tensor(0).unwrap().0.dims, &[3, 16]);
}

fn bytemuck_bytes(v: &[i64]) -> &[u8] {
    // SAFETY: i64 has no padding; any byte view of it is valid.
    unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<u8>(), std::mem::size_of_val(v)) }
}

#[test]
fn a_killed_worker_is_restarted_and_in_flight_calls_fail_with_a_typed_error() {
    let stack = TestStack::new("kill");
    let up = stack.up();
    let mut client = Client::connect(&stack.load(), ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(30)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    let x = bev(0);
    client.call(0, 0, 0, &[Input::f32(&[1, 4, 8, 8], &x)], T).unwrap();
    let old_pid = client.health(0).unwrap().pid;

    // Calls in flight when the worker dies: two, what a tool's input service buffers per
    // subscriber (`worker::stack_sizing`) and the client's `max_in_flight` allows. With four
    // (before the client refused it), one clean-clone CI run got a typed `InputMissing` ("sample
    // 2 is not held"): the busy worker's oldest undelivered inputs had been overwritten.
    let tickets: Vec<_> =
        (0..2).map(|i| client.submit(0, i, i, &[Input::f32(&[1, 4, 8, 8], &x)], T).unwrap()).collect();
    // SAFETY: killing the worker process under test.
    unsafe { libc::kill(old_pid as i32, libc::SIGKILL) };
    let t0 = Instant::now();
    let mut lost = 0;
    for t in &tickets {
        match client.wait(t) {
            Ok(_) => {} // finished before the kill landed
            Err(CallError::WorkerGone { pid, .. }) => {
                assert_eq!(pid, old_pid);
                lost += 1;
            }
            Err(CallError::Timeout { .. }) => lost += 1,
            Err(e) => panic!("unexpected error {e}"),
        }
    }
    assert!(t0.elapsed() < Duration::from_secs(6), "waiting on a dead worker must not hang");
    up.wait_for_log("restarting demo-encoder", Duration::from_secs(10));
    client.wait_ready(Duration::from_secs(30)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    let new_pid = client.health(0).unwrap().pid;
    assert_ne!(new_pid, old_pid);
    for i in 0..20 {
        let r = client.call(0, 100 + i, 0, &[Input::f32(&[1, 4, 8, 8], &x)], T).unwrap();
        assert_eq!(client.output(0, r.out_sequence).unwrap().f32s(0).unwrap().len(), 16);
    }
    eprintln!("{lost} call(s) lost to the kill");
    assert!(up.log().contains("worker demo-encoder exited"), "{}", up.log());
}

/// The client reads a tool's reports (its worker's health, the supervisor's status) when a
/// worker or the supervisor wakes it with a report event, not at each readiness check: ten
/// heartbeats of every worker cost no read, and a killed worker's tool still stops being
/// offered at once and is offered again once its new process is Ready.
#[test]
fn readiness_reads_the_reports_only_after_a_report_event() {
    let stack = TestStack::new("reports");
    let up = stack.up();
    let mut client = Client::connect(&stack.load(), ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(30)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    let old_pid = client.health(0).unwrap().pid;
    client.poll();
    for i in 0..3 {
        assert_eq!(client.readiness(i), (true, 0));
    }
    let before = client.stats.report_reads;
    // The test stack's workers beat every 100 ms: ten heartbeats each, published and unread.
    for _ in 0..100 {
        std::thread::sleep(Duration::from_millis(10));
        client.poll();
        for i in 0..3 {
            assert_eq!(client.readiness(i), (true, 0), "{}", up.log());
        }
    }
    assert_eq!(client.stats.report_reads, before, "heartbeats alone made the client read the reports");

    // SAFETY: killing the worker process under test.
    unsafe { libc::kill(old_pid as i32, libc::SIGKILL) };
    let t0 = Instant::now();
    while client.readiness(0).0 {
        assert!(t0.elapsed() < Duration::from_secs(10), "the killed worker's tool is still offered\n{}", up.log());
        std::thread::sleep(Duration::from_millis(1));
        client.poll();
    }
    assert!(client.stats.report_reads > before, "the tool went unready without a read of its reports");
    while !client.readiness(0).0 {
        assert!(t0.elapsed() < Duration::from_secs(40), "the restarted worker's tool is not offered\n{}", up.log());
        std::thread::sleep(Duration::from_millis(5));
        client.poll();
    }
    assert_ne!(client.health(0).unwrap().pid, old_pid, "offered again only with a new process");
    let r = client.call(0, 1, 0, &[Input::f32(&[1, 4, 8, 8], &bev(0))], T).unwrap();
    assert_eq!(client.output(0, r.out_sequence).unwrap().f32s(0).unwrap().len(), 16);
    // All of it seen through the supervisor's report generation, without a system call.
    assert_eq!(client.stats.report_looks, 0, "looks on the event under a supervisor");
}

/// Without a supervisor (a worker started by hand) there is no report generation, and the
/// client looks for report events on the event service (a system call). A wait takes that look
/// only once its reply is overdue (its blocking slices), where each wait took one per poll (at
/// least two) before. With a spin window of 30 s no call here is overdue, however loaded the
/// machine: the 100 calls take no look at all. A poll still looks. A worker that dies in a call
/// is still noticed (the kill test above).
#[test]
fn without_a_supervisor_a_wait_takes_no_report_look_while_the_reply_is_due() {
    let stack = TestStack::new("looks");
    let loaded = stack.load();
    let mut workers: Vec<_> = loaded
        .profiles
        .iter()
        .map(|p| {
            std::process::Command::new(drivingagent_tests::drivingagent_bin())
                .arg("worker")
                .arg("--stack")
                .arg(stack.path("stack.ron"))
                .args(["--tool", &p.value.name])
                .stdout(std::process::Stdio::null())
                .spawn()
                .unwrap()
        })
        .collect();
    let settings = ClientSettings { spin: Duration::from_secs(30), ..ClientSettings::default() };
    let mut client = Client::connect(&loaded, settings).unwrap();
    client.wait_ready(Duration::from_secs(30)).unwrap();
    let x = bev(0);
    let (looks, calls) = (client.stats.report_looks, 100);
    for i in 0..calls {
        let r = client.call(0, i, 0, &[Input::f32(&[1, 4, 8, 8], &x)], T).unwrap();
        assert_eq!(client.output(0, r.out_sequence).unwrap().f32s(0).unwrap().len(), 16);
    }
    assert_eq!(client.stats.report_looks - looks, 0, "report looks over {calls} calls, none overdue");
    client.poll();
    assert_eq!(client.stats.report_looks - looks, 1, "a poll looks");
    client.stop_workers();
    for w in &mut workers {
        let _ = w.wait();
    }
}

/// Under a supervisor a client's look for report events is an atomic load of the
/// supervisor's report generation: 100 calls and 100 polls take no look on the event. When
/// that supervisor stops, it retires its generation: the client, which outlives it, sees its
/// tools stop being offered, looks on the event meanwhile, and takes up the generation of the
/// next supervisor of the stack, whose workers it then calls, again without a look.
#[test]
fn a_client_follows_its_stack_from_one_supervisor_to_the_next() {
    let stack = TestStack::new("gens");
    let mut up = stack.up();
    let mut client = Client::connect(&stack.load(), ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(30)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    for i in 0..100 {
        let r = client.call(0, i, 0, &[Input::f32(&[1, 4, 8, 8], &bev(i))], T).unwrap();
        assert_eq!(client.output(0, r.out_sequence).unwrap().f32s(0).unwrap().len(), 16);
        client.poll();
    }
    assert_eq!(client.stats.report_looks, 0, "looks on the event under a supervisor");
    let old_pid = client.health(0).unwrap().pid;
    up.stop();
    let t0 = Instant::now();
    while client.readiness(0).0 {
        assert!(t0.elapsed() < Duration::from_secs(10), "a stopped supervisor's tool is still offered");
        std::thread::sleep(Duration::from_millis(1));
        client.poll();
    }
    let up = stack.up();
    let t0 = Instant::now();
    while !client.readiness(0).0 {
        assert!(t0.elapsed() < Duration::from_secs(40), "the next supervisor's tool is not offered\n{}", up.log());
        std::thread::sleep(Duration::from_millis(5));
        client.poll();
    }
    assert_ne!(client.health(0).unwrap().pid, old_pid);
    // The next supervisor made its generation before it spawned the workers now ready; a
    // client without one tries to open one once a second, so the poll after a second does.
    std::thread::sleep(Duration::from_millis(1100));
    client.poll();
    let looks = client.stats.report_looks;
    for i in 0..100 {
        let r = client.call(0, i, 0, &[Input::f32(&[1, 4, 8, 8], &bev(i))], T).unwrap();
        assert_eq!(client.output(0, r.out_sequence).unwrap().f32s(0).unwrap().len(), 16);
        client.poll();
    }
    assert_eq!(client.stats.report_looks, looks, "looks on the event under the next supervisor");
}

/// A poll receives what it is owed and no more: a reply that is waiting costs the poll that
/// takes it one receive (before: that one, the empty one that ended the outputs' drain, and
/// one of the failure messages), and a poll owed nothing makes none (before: two per tool with
/// a call not yet taken). A second reader of the tool's outputs says when the reply is there.
#[test]
fn a_poll_receives_only_the_replies_it_is_owed() {
    use drivingagent_runtime::ipc::{self, TensorSubscriber};
    use drivingagent_runtime::protocol::Names;
    use drivingagent_runtime::worker::stack_sizing;
    let stack = TestStack::new("owed");
    let up = stack.up();
    let loaded = stack.load();
    let mut client = Client::connect(&loaded, ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(30)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    let node = ipc::node(&format!("{}-watch", stack.name)).unwrap();
    let tool = client.tool_name(0).to_string();
    let mut watch =
        TensorSubscriber::open(&node, &Names::new(&stack.name).output(&tool), stack_sizing(&loaded)).unwrap();
    for i in 0..20 {
        let ticket = client.submit(0, i, 0, &[Input::f32(&[1, 4, 8, 8], &bev(i))], T).unwrap();
        let t0 = Instant::now();
        while watch.drain().unwrap() == 0 {
            assert!(t0.elapsed() < T, "call {i} not answered\n{}", up.log());
            std::thread::sleep(Duration::from_micros(200));
        }
        // The worker's send puts the sample in each reader's queue in turn: let it finish.
        std::thread::sleep(Duration::from_millis(2));
        let before = client.stats.reply_receives;
        client.poll();
        assert_eq!(client.stats.reply_receives - before, 1, "call {i}: the waiting reply, and no receive after it");
        client.poll();
        assert_eq!(client.stats.reply_receives - before, 1, "call {i}: a poll owed nothing receives nothing");
        let r = client.try_take(&ticket).expect("answered").unwrap();
        assert_eq!(client.output(0, r.out_sequence).unwrap().f32s(0).unwrap().len(), 16);
    }
    // A call that fails is still taken: its failure message is read once no output answered it.
    let e = client.call(0, 99, 0, &[Input::f32(&[1, 4, 8, 9], &[0.0; 288])], T).unwrap_err();
    assert!(matches!(e, CallError::ShapeRejected { .. }), "{e}");
}

#[test]
fn shutdown_leaves_no_worker_and_no_shared_memory_of_the_stack() {
    let stack = TestStack::new("down");
    let mut up = stack.up();
    let pids = {
        let mut client = Client::connect(&stack.load(), ClientSettings::default()).unwrap();
        client.wait_ready(Duration::from_secs(30)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
        client.call(0, 0, 0, &[Input::f32(&[1, 4, 8, 8], &bev(0))], T).unwrap();
        (0..3).map(|i| client.health(i).unwrap().pid).collect::<Vec<_>>()
        // the client's node is dropped here
    };
    let prefix = format!("da/{}/", stack.name);
    assert!(!services_under(&prefix).is_empty(), "the stack's services exist while it runs");
    let status = up.stop();
    assert!(status.success() || status.code().is_some(), "{status}");
    for pid in pids {
        assert!(!alive(pid), "worker {pid} outlived the supervisor");
    }
    let left = services_under(&prefix);
    assert!(left.is_empty(), "services left behind: {left:?}\n{}", up.log());
    let generation = drivingagent_runtime::reports::ReportGeneration::open(&stack.name).unwrap();
    assert!(generation.is_none(), "the supervisor left its report generation behind");
}

#[test]
fn a_corrupt_model_fails_that_workers_start_and_the_supervisor_reports_it() {
    use drivingagent_runtime::supervisor::{Supervisor, ToolState};
    let stack = TestStack::new("corrupt");
    std::fs::write(stack.path("models/scorer.onnx"), b"not an onnx file").unwrap();
    let loaded = stack.load(); // structurally valid; only the model is broken
    let lines = std::rc::Rc::new(std::cell::RefCell::new(Vec::<String>::new()));
    let sink = lines.clone();
    let mut sup = Supervisor::new(
        &loaded,
        &stack.path("stack.ron"),
        drivingagent_tests::drivingagent_bin(),
        Box::new(move |l: &str| sink.borrow_mut().push(l.to_string())),
    )
    .unwrap();
    let e = sup.start(Duration::from_secs(30)).unwrap_err();
    assert!(e.contains("scorer") && e.contains("scorer.onnx"), "{e}");
    let states = sup.states();
    assert!(matches!(states[0].1, ToolState::Ready { .. }), "{states:?}");
    assert!(matches!(&states[2].1, ToolState::FailedStart(m) if m.contains("scorer.onnx")), "{states:?}");
    assert!(
        lines.borrow().iter().any(|l| l.starts_with("error: worker scorer failed to start")),
        "{:?}",
        lines.borrow()
    );
    sup.shutdown();
}

#[test]
fn a_profile_that_does_not_match_the_model_stops_the_worker_naming_both_sides() {
    use drivingagent_runtime::supervisor::Supervisor;
    let stack = TestStack::new("mismatch");
    // The profile (and blueprint) say 32 features; the ONNX file has 16.
    stack.edit(
        "profiles/encoder.ron",
        "outputs: [(name: \"feat\", field: \"bev_feat\", dtype: f32, shape: [\"B\", 16])]",
        "outputs: [(name: \"feat\", field: \"bev_feat\", dtype: f32, shape: [\"B\", 32])]",
    );
    stack.edit("profiles/encoder.ron", "output_shape: [\"B\", 16]", "output_shape: [\"B\", 32]");
    stack.edit(
        "blueprint.ron",
        "(name: \"bev_feat\", dtype: f32, shape: [\"B\", 16]",
        "(name: \"bev_feat\", dtype: f32, shape: [\"B\", 32]",
    );
    stack.edit(
        "profiles/planner.ron",
        "(name: \"feat\", field: \"bev_feat\", dtype: f32, shape: [\"B\", 16])",
        "(name: \"feat\", field: \"bev_feat\", dtype: f32, shape: [\"B\", 32])",
    );
    let loaded = stack.load();
    let mut sup = Supervisor::new(
        &loaded,
        &stack.path("stack.ron"),
        drivingagent_tests::drivingagent_bin(),
        Box::new(|_: &str| {}),
    )
    .unwrap();
    let e = sup.start(Duration::from_secs(30)).unwrap_err();
    assert!(e.contains("output `feat`: profile says shape (B, 32) but the model says (B, 16)"), "{e}");
    sup.shutdown();
}

/// A client may not promise more calls in flight per tool than a tool's input service carries
/// undelivered (a further one would overwrite the oldest input): refused at connect, by name.
#[test]
fn a_client_asking_more_calls_in_flight_than_the_input_service_carries_is_refused() {
    let stack = TestStack::new("in-flight");
    let loaded = stack.load();
    for asked in [0, 3, 8] {
        match Client::connect(&loaded, ClientSettings { max_in_flight: asked, ..ClientSettings::default() }) {
            Err(e @ CallError::InFlightLimit { .. }) => {
                assert_eq!(e, CallError::InFlightLimit { asked, carried: 2 });
                assert!(e.to_string().contains(&format!("max_in_flight {asked}")), "{e}");
            }
            Err(e) => panic!("wrong error for {asked}: {e}"),
            Ok(_) => panic!("max_in_flight {asked} was accepted"),
        }
    }
    // The default is within it, and so is every value up to it.
    for asked in [1, 2] {
        drop(Client::connect(&loaded, ClientSettings { max_in_flight: asked, ..ClientSettings::default() }).unwrap());
    }
    drop(Client::connect(&loaded, ClientSettings::default()).unwrap());
}

/// One scheduler per stack: request ids are per client, so a second client of the same stack
/// would be answered with the first one's replies. It is refused by name (the holder's pid and
/// the lock file), and the lock goes with its holder's process, even one killed with SIGKILL.
#[test]
fn a_second_scheduler_of_one_stack_is_refused_and_the_lock_dies_with_its_holder() {
    let stack = TestStack::new("one-sched");
    let loaded = stack.load();
    let name = loaded.stack.value.name.clone();
    let first = Client::connect(&loaded, ClientSettings::default()).unwrap();
    match Client::connect(&loaded, ClientSettings::default()) {
        Err(CallError::StackInUse { stack: s, pid, lock }) => {
            assert_eq!(s, name);
            assert_eq!(pid, std::process::id());
            assert_eq!(lock, drivingagent_runtime::client::StackLock::path(&name));
        }
        Err(e) => panic!("wrong error: {e}"),
        Ok(_) => panic!("a second client of `{name}` was let in"),
    }
    let text = Client::connect(&loaded, ClientSettings::default()).err().unwrap().to_string();
    assert!(text.contains("already has a scheduler") && text.contains(&name), "{text}");
    drop(first);
    let path = drivingagent_runtime::client::StackLock::path(&name);
    assert!(!path.exists(), "a client that stops removes its lock file");
    let second =
        Client::connect(&loaded, ClientSettings::default()).expect("the lock is free once the first client is gone");
    drop(second);
    assert!(!path.exists());

    // Another process holds the same lock (flock(1) takes the same flock(2) lock on a descriptor
    // the shell then hands to `sleep` by exec: one process), then dies by SIGKILL. Nothing
    // connects while it starts (a client that lets go removes the file, and flock(1) does not
    // check that the file it locked is still the one at the path).
    let lock = drivingagent_runtime::client::StackLock::path(&name);
    let ready = lock.with_extension("ready");
    let _ = std::fs::remove_file(&ready);
    let mut holder = std::process::Command::new("sh")
        .arg("-c")
        .arg(format!("exec 9>>'{}'; flock 9; : > '{}'; exec sleep 60", lock.display(), ready.display()))
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !ready.exists() {
        assert!(t0.elapsed() < T, "flock(1) never took the lock");
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = std::fs::remove_file(&ready);
    match Client::connect(&loaded, ClientSettings::default()) {
        Err(CallError::StackInUse { .. }) => {}
        Err(e) => panic!("{e}"),
        Ok(_) => panic!("the lock another process holds was not seen"),
    }
    holder.kill().unwrap();
    holder.wait().unwrap();
    Client::connect(&loaded, ClientSettings::default()).expect("a SIGKILLed holder leaves no stale lock");
    assert!(!lock.exists(), "the file a killed holder left is removed by the next holder");
}
