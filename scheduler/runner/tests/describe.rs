//! `drivingagent describe`: the contract printed matches the code that implements it.

use std::mem::offset_of;
use std::process::Command;

use drivingagent_schemas::wire::{HEADER_SIZE, WireHeader};

#[test]
fn describe_prints_the_services_the_header_and_every_stream_field() {
    let dir = tempfile::tempdir().unwrap();
    let path = drivingagent_nn::fixtures::write_sched_stack(dir.path(), "describe-fixture").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_drivingagent")).args(["describe", "--json"]).arg(&path).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let c: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(c["services"]["frames"]["name"], "da/describe-fixture/frames");
    assert_eq!(c["services"]["control"]["name"], "da/describe-fixture/control");
    assert!(c["services"]["frames"]["settings"]["max_subscribers"].as_u64().unwrap() >= 2);
    assert_eq!(c["wire_header"]["size"], HEADER_SIZE);
    let field =
        |n: &str| c["wire_header"]["fields"].as_array().unwrap().iter().find(|f| f["name"] == n).unwrap().clone();
    assert_eq!(field("frame_id")["offset"], offset_of!(WireHeader, frame_id));
    assert_eq!(field("flags")["offset"], offset_of!(WireHeader, flags));
    assert!(field("flags")["meaning"].as_str().unwrap().contains("2 = first frame of a scene"));
    let stream = c["frame"]["tensors"].as_array().unwrap();
    let names: Vec<&str> = stream.iter().map(|t| t["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["x", "speed"]);
    assert_eq!(stream[0]["shape"], serde_json::json!([1, 8]));
    assert_eq!(c["control"]["tensors"][0]["elements"], 12);
    // The Markdown form carries the same.
    let o = Command::new(env!("CARGO_BIN_EXE_drivingagent")).arg("describe").arg(&path).output().unwrap();
    let md = String::from_utf8_lossy(&o.stdout);
    assert!(
        md.contains("| `frame_id` | 8 | 8 |")
            && md.contains("`da/describe-fixture/frames`")
            && md.contains("| 0 | `x` | f32 (1) | [1,8] | 8 |"),
        "{md}"
    );
    // A missing stack is an error naming it.
    let o =
        Command::new(env!("CARGO_BIN_EXE_drivingagent")).args(["describe", "/nonexistent/stack.ron"]).output().unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("/nonexistent/stack.ron"));
}
