//! Edges of the transport: reuse of a held output across frames, 64 MiB calls, deadlines with
//! late replies, latency padding, a hung worker.

use std::time::Duration;

use drivingagent_nn::fixtures::{Kind, StackOpts, ToolDef, write_stack};
use drivingagent_runtime::{CallError, Client, ClientSettings, Input};
use drivingagent_schemas::{DType, load_stack};
use drivingagent_tests::{TestStack, Up, alive, drivingagent_bin, unique_name};

const T: Duration = Duration::from_secs(10);

fn up(path: &std::path::Path) -> Up {
    let log = path.with_file_name("up.log");
    let out = std::fs::File::create(&log).unwrap();
    let child = std::process::Command::new(drivingagent_bin())
        .arg("up")
        .arg(path)
        .stdout(out.try_clone().unwrap())
        .stderr(out)
        .spawn()
        .unwrap();
    Up { child: Some(child), log }
}

fn synthetic(tag: &str, tools: &[(&str, Kind)], opts: &StackOpts) -> (tempfile::TempDir, std::path::PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let defs: Vec<ToolDef> = tools
        .iter()
        .enumerate()
        .map(|(i, (name, kind))| ToolDef {
            name: name.to_string(),
            kind: *kind,
            input_field: format!("x{i}"),
            output_field: format!("y{i}"),
        })
        .collect();
    let path = write_stack(dir.path(), &unique_name(tag), &defs, opts).unwrap();
    (dir, path)
}

#[test]
fn one_output_is_read_in_place_by_the_planner_for_three_frames() {
    let stack = TestStack::new("reuse");
    let up = stack.up();
    let mut client = Client::connect(&stack.load(), ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(30)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    let bev: Vec<f32> = (0..256).map(|i| (i % 5) as f32 * 0.1).collect();
    let feat = client.call(0, 0, 0, &[Input::f32(&[1, 4, 8, 8], &bev)], T).unwrap();
    let mut trajectories = Vec::new();
    for frame in 0..3u64 {
        let cmd = [1.0f32, 0.0, 0.0];
        let p = client
            .call(
                1,
                frame,
                frame * 500_000_000,
                &[Input::Output { tool: 0, sequence: feat.out_sequence, tensor: 0 }, Input::f32(&[1, 3], &cmd)],
                T,
            )
            .unwrap();
        trajectories.push(client.output(1, p.out_sequence).unwrap().f32s(0).unwrap().to_vec());
    }
    // The same cached feature and command give the same plan each frame.
    assert_eq!(trajectories[0], trajectories[1]);
    assert_eq!(trajectories[1], trajectories[2]);
    // The cached feature is still held by the client, unchanged.
    assert_eq!(client.output(0, feat.out_sequence).unwrap().f32s(0).unwrap().len(), 16);
}

#[test]
fn a_64_mib_call_goes_through() {
    let (_dir, path) = synthetic("big", &[("sum", Kind::ReduceSum)], &StackOpts::default());
    let _up = up(&path);
    let mut client = Client::connect(&load_stack(&path, None).unwrap(), ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(30)).unwrap();
    let n = 16 << 20; // 16 Mi f32 = 64 MiB
    let x = vec![0.25f32; n];
    let r = client.call(0, 0, 0, &[Input::f32(&[1, n as u64], &x)], Duration::from_secs(30)).unwrap();
    let got = client.output(0, r.out_sequence).unwrap().f32s(0).unwrap()[0];
    assert!((got - 0.25 * n as f32).abs() / (0.25 * n as f32) < 1e-3, "sum {got}");
}

#[test]
fn outputs_that_change_size_between_calls_each_come_back_whole() {
    // The worker loans each reply's sample ahead, sized like the last one: a call whose
    // outputs differ in size must get a sample of its own size, every value right.
    let (_dir, path) = synthetic("resize", &[("relu", Kind::Relu)], &StackOpts::default());
    let _up = up(&path);
    let mut client = Client::connect(&load_stack(&path, None).unwrap(), ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(30)).unwrap();
    for (i, n) in [3usize, 1000, 1000, 3, 70_000, 5, 5].into_iter().enumerate() {
        let x: Vec<f32> = (0..n).map(|k| k as f32 - (n / 2) as f32).collect();
        let r = client.call(0, i as u64, 0, &[Input::f32(&[1, n as u64], &x)], T).unwrap();
        let got = client.output(0, r.out_sequence).unwrap().f32s(0).unwrap();
        let want: Vec<f32> = x.iter().map(|v| v.max(0.0)).collect();
        assert_eq!(got, &want[..], "call {i} with {n} values");
    }
}

#[test]
fn a_late_reply_is_recognised_and_dropped() {
    let opts = StackOpts { latency_ms: 300.0, pad_to_latency_table: true, ..Default::default() };
    let (_dir, path) = synthetic("late", &[("slow", Kind::Relu)], &opts);
    let _up = up(&path);
    let mut client = Client::connect(&load_stack(&path, None).unwrap(), ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(30)).unwrap();
    let x = [1.0f32, -1.0];
    let e = client.call(0, 0, 0, &[Input::f32(&[1, 2], &x)], Duration::from_millis(20)).unwrap_err();
    assert!(matches!(e, CallError::Timeout { .. }), "{e}");
    // The next call waits long enough; the late reply of the first arrives first and is dropped.
    let r = client.call(0, 1, 1, &[Input::f32(&[1, 2], &x)], T).unwrap();
    assert!(r.padded, "a padded call says so");
    assert!(r.service_ns >= 300_000_000, "padded to the latency-table value");
    assert_eq!(client.output(0, r.out_sequence).unwrap().f32s(0).unwrap(), &[1.0, 0.0]);
    assert_eq!(client.stats.dropped_replies, 1);
    assert_eq!(client.stats.timed_out, 1);
}

#[test]
fn a_hung_worker_is_killed_and_restarted() {
    let opts = StackOpts { heartbeat_ms: 50, ..Default::default() };
    let (_dir, path) = synthetic("hung", &[("h", Kind::Relu)], &opts);
    let up = up(&path);
    let mut client = Client::connect(&load_stack(&path, None).unwrap(), ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(30)).unwrap();
    let pid = client.health(0).unwrap().pid;
    // SAFETY: stopping the worker under test; it stays alive but silent.
    unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
    up.wait_for_log("missed its heartbeats", Duration::from_secs(10));
    up.wait_for_log("restarting h", Duration::from_secs(10));
    client.wait_ready(Duration::from_secs(30)).unwrap();
    assert_ne!(client.health(0).unwrap().pid, pid);
    assert!(
        !alive(pid) || std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| s.contains(" Z ")),
        "the hung worker was killed"
    );
    let x = [2.0f32, -2.0];
    let r = client.call(0, 0, 0, &[Input::f32(&[1, 2], &x)], T).unwrap();
    assert_eq!(client.output(0, r.out_sequence).unwrap().f32s(0).unwrap(), &[2.0, 0.0]);
}

#[test]
fn the_wire_header_carries_frame_and_event_time_and_dtype() {
    let (_dir, path) = synthetic("hdr", &[("r", Kind::Relu)], &StackOpts::default());
    let _up = up(&path);
    let mut client = Client::connect(&load_stack(&path, None).unwrap(), ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(30)).unwrap();
    let x = [3.0f32, -3.0, 1.5];
    let r = client.call(0, 42, 21_000_000_000, &[Input::f32(&[1, 3], &x)], T).unwrap();
    let s = client.output(0, r.out_sequence).unwrap();
    assert_eq!((s.header.frame_id, s.header.event_time_ns), (42, 21_000_000_000));
    let (view, _) = s.tensor(0).unwrap();
    assert_eq!((view.dtype, view.dims), (DType::F32, &[1u64, 3][..]));
}

/// ONNX Runtime writes a tool's outputs straight into its output sample when the profile fixes
/// their shapes given the call's symbols (`[1, "N"]` with N bound by the input): the reply says
/// nothing was copied, and the outputs are the model's, at every size. A profile that fixes an
/// output's shape the model does not produce (here `[1, 4]` for Relu's `[1, N]`) fails that
/// in-place run; the worker runs the call again the copying way, so its error names the shape
/// the model really produced, and a call of the shape the profile says still succeeds.
#[test]
fn outputs_are_written_in_place_and_a_shape_the_profile_does_not_say_is_named() {
    let (dir, path) = synthetic("inplace", &[("relu", Kind::Relu)], &StackOpts::default());
    let stack = load_stack(&path, None).unwrap();
    let first = up(&path);
    let mut client = Client::connect(&stack, ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(30)).unwrap_or_else(|e| panic!("{e}\n{}", first.log()));
    for (i, n) in [1u64, 3, 1000, 1 << 20].into_iter().enumerate() {
        let x: Vec<f32> = (0..n).map(|k| (k % 7) as f32 - 3.0).collect();
        let r = client.call(0, i as u64, 0, &[Input::f32(&[1, n], &x)], T).unwrap();
        assert_eq!(r.copy_ns, 0, "N = {n}: the output was copied");
        let want: Vec<f32> = x.iter().map(|v| v.max(0.0)).collect();
        assert_eq!(client.output(0, r.out_sequence).unwrap().f32s(0).unwrap(), &want[..], "N = {n}");
    }
    drop(client);
    drop(first);

    // The same model, its profile now saying the output is [1, 4] whatever N is.
    let profile = dir.path().join("relu.ron");
    let text = std::fs::read_to_string(&profile).unwrap();
    let text = text.replace("output_shape: [1, \"N\"]", "output_shape: [1, 4]").replace(
        "outputs: [(name: \"y\", field: \"y0\", dtype: f32, shape: [1, \"N\"])]",
        "outputs: [(name: \"y\", field: \"y0\", dtype: f32, shape: [1, 4])]",
    );
    std::fs::write(&profile, text).unwrap();
    let bp = dir.path().join("blueprint.ron");
    let text = std::fs::read_to_string(&bp)
        .unwrap()
        .replace("(name: \"y0\", dtype: f32, shape: [1, \"N\"])", "(name: \"y0\", dtype: f32, shape: [1, 4])");
    std::fs::write(&bp, text).unwrap();
    let stack = load_stack(&path, None).unwrap_or_else(|e| panic!("{e}"));
    let up2 = up(&path);
    let mut client = Client::connect(&stack, ClientSettings::default()).unwrap();
    client.wait_ready(Duration::from_secs(30)).unwrap_or_else(|e| panic!("{e}\n{}", up2.log()));
    let e = client.call(0, 0, 0, &[Input::f32(&[1, 3], &[1.0, -1.0, 2.0])], T).unwrap_err();
    match &e {
        CallError::ModelError { message, .. } => {
            assert!(message.contains("output `y` is f32 (1, 3) but the profile says f32 (1, 4)"), "{message}")
        }
        other => panic!("expected a model error naming the output's shape, got {other:?}"),
    }
    let r = client.call(0, 1, 0, &[Input::f32(&[1, 4], &[1.0, -1.0, 2.0, -2.0])], T).unwrap();
    assert_eq!(r.copy_ns, 0);
    assert_eq!(client.output(0, r.out_sequence).unwrap().f32s(0).unwrap(), &[1.0, 0.0, 2.0, 0.0][..]);
}
