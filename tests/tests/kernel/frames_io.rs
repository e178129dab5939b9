//! An external process drives the scheduler over iceoryx2: it publishes frames on
//! `da/<stack>/frames`, reads one control output per frame on `da/<stack>/control`; a malformed
//! frame is rejected with a message naming the tensor and both shapes, and the stream goes on.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use drivingagent_nn::OnnxInspector;
use drivingagent_scheduler::io::{ControlReader, FramePublisher};
use drivingagent_scheduler::{Graph, StreamFrame};
use drivingagent_schemas::load_stack;
use drivingagent_tests::{drivingagent_bin, unique_name};

#[test]
fn frames_in_controls_out_and_a_malformed_frame_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let name = unique_name("frames");
    let path = drivingagent_nn::fixtures::write_sched_stack(dir.path(), &name).unwrap();
    let stack = load_stack(&path, Some(&OnnxInspector)).unwrap();
    let g = Graph::new(&stack, None).unwrap();
    let mut child = Command::new(drivingagent_bin())
        .args(["run", path.to_str().unwrap(), "--source", "iceoryx", "--idle-s", "20", "--policy", "zero-shot"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = BufReader::new(child.stderr.take().unwrap());
    let mut line = String::new();
    let t0 = Instant::now();
    while !line.contains("waiting for frames") {
        line.clear();
        assert!(err.read_line(&mut line).unwrap() > 0, "drivingagent run ended early");
        assert!(t0.elapsed() < Duration::from_secs(60));
    }
    let mut controls = ControlReader::open(&name).unwrap();
    let mut publisher = FramePublisher::open(&g, 1024).unwrap();
    let mut got = Vec::new();
    for i in 0..12u64 {
        let bad = i == 5;
        let x: Vec<f32> = (0..if bad { 4 } else { 8 }).map(|j| (i + j) as f32 * 0.1).collect();
        let frame = StreamFrame::new(i, i * 500_000_000, i == 0, vec![x, vec![3.0]]);
        let xd: &[u64] = if bad { &[1, 4] } else { &[1, 8] };
        publisher.publish(&frame, &[xd, &[1, 1]]).unwrap();
        // Wait for this frame's control output (or, for the bad one, for a moment).
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_millis(if bad { 300 } else { 10_000 }) {
            let queue = &mut got;
            controls.sub.drain_with(|h| queue.push((h.frame_id, h.flags, h.tensor_count))).unwrap();
            if got.last().is_some_and(|c| c.0 == i) {
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    // Event time going backwards within a scene: rejected by name, the stream goes on.
    let back = StreamFrame::new(12, 1_000_000_000, false, vec![vec![0.5; 8], vec![3.0]]);
    publisher.publish(&back, &[&[1, 8], &[1, 1]]).unwrap();
    // A frame id lower than the last, event time fine: rejected by name too.
    let lower = StreamFrame::new(3, 9_000_000_000, false, vec![vec![0.5; 8], vec![3.0]]);
    publisher.publish(&lower, &[&[1, 8], &[1, 1]]).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    publisher.end().unwrap();
    let mut out = String::new();
    std::io::Read::read_to_string(&mut child.stdout.take().unwrap(), &mut out).unwrap();
    let status = child.wait().unwrap();
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut err, &mut rest).unwrap();
    assert!(status.success(), "{rest}");
    // A live source has no ground truth: the summary says n/a instead of printing zeros.
    assert!(out.contains("Open loop: n/a") && !out.contains("L2 0.000"), "{out}");
    assert!(out.contains("Input: 3 frame(s) rejected (each named on stderr), 0 dropped"), "{out}");
    let ids: Vec<u64> = got.iter().map(|c| c.0).collect();
    assert_eq!(ids, [0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 11], "{rest}");
    assert!(got.iter().all(|c| c.2 == 1 && c.1 == 0), "{got:?}");
    assert!(rest.contains("rejected input: frame 5"), "{rest}");
    assert!(rest.contains("tensor 0 (`x`) is f32 [1, 4], expected f32 [1, 8]"), "{rest}");
    assert!(
        rest.contains(
            "frame 12 (event time 1000000000 ns): event time 1000000000 ns is not after the last frame's 5500000000 ns"
        ),
        "{rest}"
    );
    let latest = controls.sub.latest().unwrap();
    assert_eq!(latest.f32s(0).unwrap().len(), g.fields[g.control[0]].elements);
}
