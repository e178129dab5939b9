//! A tool on another host, through real processes: `drivingagent up` with one tool remote
//! (its bridge spawned by the supervisor) and `drivingagent worker --remote` as the other host,
//! on the loopback link; then the same across two network namespaces joined by a veth pair.

mod common;

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use common::Remote;
use drivingagent_runtime::{CallError, Client, ClientSettings, Input, OrtModel};
use drivingagent_tests::{TestStack, drivingagent_bin, up_stack};

const T: Duration = Duration::from_secs(5);
/// The scorer: `traj [B, 12] -> score [B, 1]` (the test stack's third tool).
const SCORER: usize = 2;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// The test stack with its scorer on a remote host at `endpoint`.
fn remote_stack(tag: &str, endpoint: &str, timeout_ms: u32) -> TestStack {
    let s = TestStack::new(tag);
    s.edit(
        "stack.ron",
        "(profile: \"profiles/scorer.ron\", worker: (heartbeat_ms: 100)),",
        &format!(
            "(profile: \"profiles/scorer.ron\", worker: (heartbeat_ms: 100, remote: Some((endpoint: \"{endpoint}\", timeout_ms: {timeout_ms}, lease_ms: 500)))),"
        ),
    );
    s
}

fn traj(i: u64) -> Vec<f32> {
    (0..12).map(|k| ((k as u64 * 5 + i * 3) % 11) as f32 / 11.0 - 0.5).collect()
}

/// Calls through the bridge give what the scorer gives in this process, bit for bit.
fn calls_match(client: &mut Client, scorer: &mut OrtModel, n: u64) {
    for i in 0..n {
        let x = traj(i);
        let r = client.call(SCORER, i, i * 1000, &[Input::f32(&[1, 12], &x)], T).unwrap();
        let want = scorer.run_f32(&[("traj", &[1, 12], &x)]).unwrap().remove(0).2;
        let got = client.output(SCORER, r.out_sequence).unwrap();
        assert_eq!(got.f32s(0).unwrap(), &want[..], "call {i}");
        assert_eq!(got.header.frame_id, i);
    }
}

fn connect(stack: &TestStack, up: &drivingagent_tests::Up) -> Client {
    let mut client = Client::connect(&stack.load(), ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(60)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    client
}

#[test]
fn a_remote_tool_answers_through_its_bridge_like_a_local_worker_and_comes_back_after_its_host_does() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let stack = remote_stack("bridge", &endpoint, 250);
    let mut remote = Remote::start(&stack.path("stack.ron"), "scorer", &endpoint, None, 0);
    let up = up_stack(&stack.path("stack.ron"));
    let mut client = connect(&stack, &up);
    let mut scorer = OrtModel::load(&stack.path("models/scorer.onnx"), 1).unwrap();
    calls_match(&mut client, &mut scorer, 200);
    // Batch 3 (a symbol the remote binds too) and a rejected shape, checked by the bridge
    // against this stack's profile before anything crosses the link.
    let x3: Vec<f32> = (0..3).flat_map(traj).collect();
    let r = client.call(SCORER, 500, 0, &[Input::f32(&[3, 12], &x3)], T).unwrap();
    assert_eq!(client.output(SCORER, r.out_sequence).unwrap().f32s(0).unwrap().len(), 3);
    match client.call(SCORER, 501, 0, &[Input::f32(&[1, 11], &x3[..11])], T) {
        Err(CallError::ShapeRejected { message, .. }) => assert!(message.contains("dimension 1 is 11"), "{message}"),
        other => panic!("expected ShapeRejected, got {other:?}"),
    }
    // The chain: the local planner's output read in place by the bridge, sent on.
    let feat = vec![0.25f32; 16];
    let p = client.call(1, 600, 0, &[Input::f32(&[1, 16], &feat), Input::f32(&[1, 3], &[1.0, 0.0, 0.0])], T);
    let p = p.unwrap_or_else(|e| panic!("{e}"));
    let s = client.call(SCORER, 600, 0, &[Input::Output { tool: 1, sequence: p.out_sequence, tensor: 0 }], T).unwrap();
    let planned = client.output(1, p.out_sequence).unwrap().f32s(0).unwrap().to_vec();
    let want = scorer.run_f32(&[("traj", &[1, 12], &planned)]).unwrap().remove(0).2;
    assert_eq!(client.output(SCORER, s.out_sequence).unwrap().f32s(0).unwrap(), &want[..]);
    let bridge_pid = client.health(SCORER).unwrap().pid;

    // The other host goes away: the next call is a WorkerGone (the bridge ended), the tool is
    // not ready while the remote is down, and nothing hangs.
    remote.kill();
    let t0 = Instant::now();
    let mut gone = false;
    while t0.elapsed() < Duration::from_secs(10) && !gone {
        match client.call(SCORER, 700, 0, &[Input::f32(&[1, 12], &traj(0))], T) {
            Ok(_) => std::thread::sleep(Duration::from_millis(20)),
            Err(CallError::WorkerGone { pid, .. }) => {
                assert_eq!(pid, bridge_pid);
                eprintln!("the call after the remote's end: WorkerGone");
                gone = true;
            }
            // The bridge had already ended and its successor is waiting for the remote.
            Err(CallError::NotReady { state, .. }) => {
                eprintln!("the call after the remote's end: NotReady ({state})");
                gone = true;
            }
            Err(e) => panic!("the remote gone must read as the worker gone, got: {e}\n{}", up.log()),
        }
    }
    assert!(gone, "no WorkerGone within 10 s of the remote's end:\n{}", up.log());
    up.wait_for_log("restarting scorer", Duration::from_secs(10));
    std::thread::sleep(Duration::from_millis(300));
    assert!(!client.is_ready(SCORER), "the tool must not be offered while its remote is down");
    assert!(client.is_ready(0) && client.is_ready(1), "the local tools are untouched");

    // The other host comes back: the restarted bridge finds it, the tool is ready again.
    let _remote = Remote::start(&stack.path("stack.ron"), "scorer", &endpoint, None, 0);
    client.wait_ready(Duration::from_secs(30)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    assert_ne!(client.health(SCORER).unwrap().pid, bridge_pid, "a new bridge");
    calls_match(&mut client, &mut scorer, 20);
}

#[test]
fn a_slow_link_times_the_call_out_and_its_late_answer_is_dropped() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let stack = remote_stack("slow", &endpoint, 100);
    let _remote = Remote::start(&stack.path("stack.ron"), "scorer", &endpoint, None, 250);
    let up = up_stack(&stack.path("stack.ron"));
    let mut client = connect(&stack, &up);
    let mut scorer = OrtModel::load(&stack.path("models/scorer.onnx"), 1).unwrap();
    let timed_out = |client: &mut Client, i: u64| -> Duration {
        let t0 = Instant::now();
        match client.call(SCORER, i, 0, &[Input::f32(&[1, 12], &traj(i))], T) {
            Err(CallError::Timeout { .. }) => {
                assert!(t0.elapsed() < Duration::from_secs(2), "answered by the bridge, not the client's deadline");
                t0.elapsed()
            }
            other => panic!("expected a timeout over a 250 ms link with a 100 ms limit, got {other:?}"),
        }
    };
    for round in 0..2 {
        // The bridge waits timeout_ms for the answer, then answers the call with a timeout.
        let waited = timed_out(&mut client, 10 * round);
        assert!(waited >= Duration::from_millis(100), "round {round}: {waited:?}");
        // The remote has not answered yet: the next call is answered at once, not sent.
        let held = timed_out(&mut client, 10 * round + 1);
        assert!(held < Duration::from_millis(90), "round {round}: a held-back call took {held:?}");
        // Its late answer arrives (250 ms after the call) and is dropped; calls go out again.
        std::thread::sleep(Duration::from_millis(300));
    }
    // Still the same bridge, still ready: a slow link is not a dead one.
    assert!(client.is_ready(SCORER), "{}", up.log());
    drop(_remote);
    // A fast remote again (a new one on the same endpoint): the bridge ends with the slow one
    // and its successor serves the fast one.
    up.wait_for_log("restarting scorer", Duration::from_secs(10));
    let _fast = Remote::start(&stack.path("stack.ron"), "scorer", &endpoint, None, 0);
    client.wait_ready(Duration::from_secs(30)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    calls_match(&mut client, &mut scorer, 10);
}

#[test]
fn a_remote_serving_another_profile_fails_the_bridge_start_naming_both_sides() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let stack = remote_stack("mismatch", &endpoint, 250);
    // The other host's copy of the stack: a scorer with two outputs per row.
    let other = tempfile::tempdir().unwrap();
    copy_dir(stack.dir.path(), other.path());
    let wide = drivingagent_nn::ModelDef {
        outputs: vec![(
            "score".into(),
            drivingagent_schemas::DType::F32,
            drivingagent_schemas::Shape(vec![
                drivingagent_schemas::Dim::Symbol("B".into()),
                drivingagent_schemas::Dim::Fixed(2),
            ]),
        )],
        nodes: vec![drivingagent_nn::NodeDef {
            name: "fc".into(),
            op: drivingagent_nn::Op::Linear { in_features: 12, out_features: 2 },
            inputs: vec!["traj".into()],
            output: "score".into(),
        }],
        ..drivingagent_tests::scorer()
    };
    wide.write_onnx(&wide.init_weights(5), &other.path().join("models/scorer.onnx")).unwrap();
    edit(&other.path().join("profiles/scorer.ron"), "shape: [\"B\", 1]", "shape: [\"B\", 2]");
    edit(
        &other.path().join("blueprint.ron"),
        "(name: \"score\", dtype: f32, shape: [\"B\", 1])",
        "(name: \"score\", dtype: f32, shape: [\"B\", 2])",
    );
    let _remote = Remote::start(&other.path().join("stack.ron"), "scorer", &endpoint, None, 0);
    let up = up_stack(&stack.path("stack.ron"));
    up.wait_for_log("failed to start", Duration::from_secs(30));
    let log = up.log();
    assert!(
        log.contains("does not serve what this stack's profile declares")
            && log.contains("score f32 (B, 2)")
            && log.contains("score f32 (B, 1)")
            && log.contains(&endpoint),
        "{log}"
    );
}

fn edit(path: &Path, from: &str, to: &str) {
    let s = std::fs::read_to_string(path).unwrap();
    assert!(s.contains(from), "{} has no {from:?}", path.display());
    std::fs::write(path, s.replace(from, to)).unwrap();
}

fn copy_dir(from: &Path, to: &Path) {
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            std::fs::create_dir_all(&dst).unwrap();
            copy_dir(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), dst).unwrap();
        }
    }
}

/// Two network namespaces joined by one veth pair, removed on drop.
struct Netns {
    names: [String; 2],
}

impl Netns {
    /// `ns0` (10.77.N.1) and `ns1` (10.77.N.2), or why they cannot be made here.
    fn create(tag: &str) -> Result<Netns, String> {
        let n = std::process::id() % 200 + 20;
        let names = [format!("da{tag}{n}a"), format!("da{tag}{n}b")];
        let ip = |args: &[&str]| -> Result<(), String> {
            let out = Command::new("ip").args(args).output().map_err(|e| format!("ip: {e}"))?;
            if out.status.success() {
                Ok(())
            } else {
                Err(format!("`ip {}`: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim()))
            }
        };
        let ns = Netns { names: names.clone() };
        for name in &names {
            ip(&["netns", "add", name])?;
        }
        let (va, vb) = (format!("vda{n}a"), format!("vda{n}b"));
        ip(&["link", "add", &va, "netns", &names[0], "type", "veth", "peer", "name", &vb, "netns", &names[1]])?;
        for (i, (name, v)) in [(&names[0], &va), (&names[1], &vb)].into_iter().enumerate() {
            let addr = format!("10.77.{n}.{}/24", i + 1);
            ip(&["-n", name, "addr", "add", &addr, "dev", v])?;
            ip(&["-n", name, "link", "set", v, "up"])?;
            ip(&["-n", name, "link", "set", "lo", "up"])?;
        }
        Ok(ns)
    }

    fn addr(&self, i: usize) -> String {
        format!("10.77.{}.{}", std::process::id() % 200 + 20, i + 1)
    }

    fn veth(&self, i: usize) -> String {
        format!("vda{}{}", std::process::id() % 200 + 20, ["a", "b"][i])
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        for name in &self.names {
            let _ = Command::new("ip").args(["netns", "del", name]).status();
        }
    }
}

#[test]
fn across_two_network_namespaces_over_a_veth_pair() {
    let ns = match Netns::create("br") {
        Ok(ns) => ns,
        Err(why) => {
            eprintln!("SKIPPED: cannot create network namespaces here ({why}); the loopback tests cover the bridge");
            return;
        }
    };
    let port = 7447 + (std::process::id() % 1000) as u16;
    let endpoint = format!("tcp/{}:{port}", ns.addr(1));
    let stack = remote_stack("netns", &endpoint, 250);
    // Room for the slow-link step's batch of 32768 (1.5 MiB in).
    stack.edit("stack.ron", "(heartbeat_ms: 100, remote:", "(heartbeat_ms: 100, max_sample_mib: 4, remote:");
    // The other host: namespace 1, listening on its veth address only.
    let _remote = Remote::start(&stack.path("stack.ron"), "scorer", &endpoint, Some(&ns.names[1]), 0);
    // This host: the supervisor, the workers and the bridge in namespace 0, which reaches
    // namespace 1 only over the veth pair; the client here shares their shared memory.
    let up = drivingagent_tests::up_stack_via(&["ip", "netns", "exec", &ns.names[0]], &stack.path("stack.ron"));
    let mut client = connect(&stack, &up);
    let mut scorer = OrtModel::load(&stack.path("models/scorer.onnx"), 1).unwrap();
    calls_match(&mut client, &mut scorer, 100);

    // The link slows: namespace 1's end sends at 2 Mbit/s (a token bucket, `tc qdisc … tbf`;
    // this kernel has no netem to add delay, so the slow link is a narrow one). A call whose
    // answer (128 KiB of scores for a batch of 32768) crossed the link in a few milliseconds
    // now needs about half a second for it, past `timeout_ms` (250): the call times out, the
    // bridge stays, the late answer is dropped.
    let batch = 32768u64;
    let big: Vec<f32> = (0..batch * 12).map(|k| (k % 23) as f32 / 23.0 - 0.5).collect();
    let t0 = Instant::now();
    client.call(SCORER, 899, 0, &[Input::f32(&[batch, 12], &big)], T).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    let fast = t0.elapsed();
    assert!(fast < Duration::from_millis(250), "the big call took {fast:?} on the fast link");
    let tc = |args: &[&str]| {
        Command::new("ip").args(["netns", "exec", &ns.names[1], "tc"]).args(args).status().is_ok_and(|s| s.success())
    };
    let veth = ns.veth(1);
    if tc(&["qdisc", "add", "dev", &veth, "root", "tbf", "rate", "2mbit", "burst", "16kb", "latency", "10s"]) {
        let t0 = Instant::now();
        match client.call(SCORER, 900, 0, &[Input::f32(&[batch, 12], &big)], T) {
            Err(CallError::Timeout { .. }) => {}
            other => panic!("expected a timeout over a 2 Mbit/s link, got {other:?}\n{}", up.log()),
        }
        assert!(t0.elapsed() < Duration::from_secs(2), "answered by the bridge's timeout, not the client's deadline");
        assert!(client.is_ready(SCORER), "a slow link is not a dead one:\n{}", up.log());
        assert!(tc(&["qdisc", "del", "dev", &veth, "root"]));
        // The late answer arrives and is dropped; calls match again.
        std::thread::sleep(Duration::from_millis(900));
        calls_match(&mut client, &mut scorer, 10);
    } else {
        eprintln!("SKIPPED the slow-link step: `tc qdisc add … tbf` failed here; the loopback test covers a slow link");
    }

    // The link goes down without a goodbye: within a lease (500 ms) and a heartbeat the
    // bridge ends and the tool is not ready.
    let down = Command::new("ip").args(["-n", &ns.names[1], "link", "set", &veth, "down"]).status().unwrap();
    assert!(down.success());
    let t0 = Instant::now();
    while client.is_ready(SCORER) {
        assert!(t0.elapsed() < Duration::from_secs(10), "still ready 10 s after the link went down:\n{}", up.log());
        std::thread::sleep(Duration::from_millis(20));
    }
    up.wait_for_log("restarting scorer", Duration::from_secs(10));
    // Up again: the bridge reconnects.
    let up_again = Command::new("ip").args(["-n", &ns.names[1], "link", "set", &veth, "up"]).status().unwrap();
    assert!(up_again.success());
    client.wait_ready(Duration::from_secs(30)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    calls_match(&mut client, &mut scorer, 10);
}

/// `drivingagent worker --remote` refuses, naming the problem and the fix, a tool the stack
/// file does not place on another host, a tool it does not have, and an endpoint Zenoh cannot
/// listen on; nothing is left running.
#[test]
fn a_remote_worker_given_a_wrong_tool_or_endpoint_says_what_is_wrong() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let stack = remote_stack("remote-args", &endpoint, 250);
    let run = |tool: &str, listen: &str| {
        let out = Command::new(drivingagent_bin())
            .args(["worker", "--remote", "--tool", tool, "--stack"])
            .arg(stack.path("stack.ron"))
            .args(["--listen", listen])
            .output()
            .unwrap();
        (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
    };
    let (code, err) = run("demo-planner", &endpoint);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("tool `demo-planner` is not remote") && err.contains("remote: Some((endpoint:"), "{err}");
    let (code, err) = run("no-such-tool", &endpoint);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("`no-such-tool` is not in the stack"), "{err}");
    let (code, err) = run("scorer", "nonsense");
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("listen/endpoints") && err.contains("nonsense"), "{err}");
    // A port another process holds.
    let held = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let busy = format!("tcp/127.0.0.1:{}", held.local_addr().unwrap().port());
    let (code, err) = run("scorer", &busy);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains(&format!("cannot listen on {busy}")), "{err}");
}
