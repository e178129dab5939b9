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
    // The machine-readable forms a client builds its header from (the Python client does).
    use drivingagent_runtime::protocol::{FLAG_END_OF_STREAM, FLAG_FALLBACK, FLAG_FIRST_OF_SCENE};
    use drivingagent_schemas::wire::{MAX_TENSORS, TENSOR_ALIGN, TensorDesc, WIRE_MAGIC, WIRE_VERSION};
    let wh = &c["wire_header"];
    assert_eq!(wh["magic"], WIRE_MAGIC);
    assert_eq!(wh["version"], WIRE_VERSION);
    assert_eq!(wh["tensor_align"], TENSOR_ALIGN);
    assert_eq!(wh["tensor_desc_size"], std::mem::size_of::<TensorDesc>());
    assert_eq!(wh["flags"]["first_of_scene"], FLAG_FIRST_OF_SCENE);
    assert_eq!(wh["flags"]["end_of_stream"], FLAG_END_OF_STREAM);
    assert_eq!(wh["flags"]["fallback"], FLAG_FALLBACK);
    assert_eq!((wh["kinds"]["frame"].as_u64(), wh["kinds"]["control"].as_u64()), (Some(1), Some(2)));
    for (name, ty) in [("magic", "u32"), ("version", "u16"), ("frame_id", "u64"), ("tensors", "TensorDesc[8]")] {
        assert_eq!(field(name)["type"], ty, "{name}");
    }
    assert_eq!(MAX_TENSORS, 8);
    let desc: Vec<(String, String, u64)> = wh["tensor_desc"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            (f["name"].as_str().unwrap().into(), f["type"].as_str().unwrap().into(), f["offset"].as_u64().unwrap())
        })
        .collect();
    assert_eq!(desc[2], ("shape".into(), "u64[6]".into(), offset_of!(TensorDesc, shape) as u64));
    // Every field's type spans exactly its size.
    for f in wh["fields"].as_array().unwrap().iter().chain(wh["tensor_desc"].as_array().unwrap()) {
        let ty = f["type"].as_str().unwrap();
        let (base, n) = match ty.split_once('[') {
            Some((b, n)) => (b, n.trim_end_matches(']').parse::<u64>().unwrap()),
            None => (ty, 1),
        };
        let unit = match base {
            "u16" => 2,
            "u32" => 4,
            "u64" => 8,
            "TensorDesc" => std::mem::size_of::<TensorDesc>() as u64,
            o => panic!("type {o}"),
        };
        assert_eq!(unit * n, f["size"].as_u64().unwrap(), "{f}");
    }
    assert_eq!(c["services"]["frames"]["settings"]["payload_element_type"], "u64");
    assert!(c["protocol"]["start_order"].as_str().unwrap().contains("either side may start first"));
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
