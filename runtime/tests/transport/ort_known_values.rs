//! ONNX Runtime is found, loads a model written by the toolchain, and computes what a hand
//! calculation says it must.

use std::path::PathBuf;

use drivingagent_nn::{ModelDef, NodeDef, Op, Weights};
use drivingagent_runtime::onnx::{OrtError, OrtModel, find_library_in, loaded_version};
use drivingagent_schemas::{DType, Dim, Shape};

fn linear_relu() -> (ModelDef, Weights) {
    let b = || Dim::Symbol("B".into());
    let def = ModelDef {
        name: "linear_relu".into(),
        inputs: vec![("x".into(), DType::F32, Shape(vec![b(), Dim::Fixed(2)]))],
        nodes: vec![
            NodeDef {
                name: "fc".into(),
                op: Op::Linear { in_features: 2, out_features: 3 },
                inputs: vec!["x".into()],
                output: "h".into(),
            },
            NodeDef { name: "relu".into(), op: Op::Relu, inputs: vec!["h".into()], output: "y".into() },
            NodeDef {
                name: "sum".into(),
                op: Op::ReduceSum { axes: vec![1], keepdims: false },
                inputs: vec!["y".into()],
                output: "s".into(),
            },
        ],
        outputs: vec![
            ("y".into(), DType::F32, Shape(vec![b(), Dim::Fixed(3)])),
            ("s".into(), DType::F32, Shape(vec![b()])),
        ],
    };
    // W is [in, out] = [[1, -1, 0.5], [2, 1, -3]], b = [0.5, 0, 1].
    let mut w = Weights::new();
    w.insert("fc.weight".into(), vec![1.0, -1.0, 0.5, 2.0, 1.0, -3.0]);
    w.insert("fc.bias".into(), vec![0.5, 0.0, 1.0]);
    (def, w)
}

#[test]
fn a_small_model_gives_the_hand_computed_values() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("linear_relu.onnx");
    let (def, w) = linear_relu();
    def.write_onnx(&w, &path).unwrap();
    let mut model = OrtModel::load(&path, 1).expect("ONNX Runtime loads (run runtime/provision-ort.sh first)");

    let sig = model.signature();
    assert_eq!(sig.inputs.len(), 1);
    assert_eq!(sig.inputs[0].name, "x");
    assert_eq!(sig.inputs[0].shape.to_string(), "(B, 2)");
    assert_eq!(sig.outputs.iter().map(|o| o.name.as_str()).collect::<Vec<_>>(), ["y", "s"]);

    // x = [[1, 2], [-1, 0]]
    // row 0: h = [1+4+0.5, -1+2+0, 0.5-6+1] = [5.5, 1, -4.5] -> relu [5.5, 1, 0], sum 6.5
    // row 1: h = [-1+0.5, 1+0, -0.5+1] = [-0.5, 1, 0.5] -> relu [0, 1, 0.5], sum 1.5
    let out = model.run_f32(&[("x", &[2, 2], &[1.0, 2.0, -1.0, 0.0])]).unwrap();
    assert_eq!(out[0].0, "y");
    assert_eq!(out[0].1, vec![2, 3]);
    assert_eq!(out[0].2, vec![5.5, 1.0, 0.0, 0.0, 1.0, 0.5]);
    assert_eq!(out[1].0, "s");
    assert_eq!(out[1].1, vec![2]);
    assert_eq!(out[1].2, vec![6.5, 1.5]);

    let version = loaded_version().unwrap();
    assert!(version.starts_with("1."), "ORT reports a version, got {version}");
}

#[test]
fn a_wrong_input_shape_is_an_error_not_a_crash() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.onnx");
    let (def, w) = linear_relu();
    def.write_onnx(&w, &path).unwrap();
    let mut model = OrtModel::load(&path, 1).unwrap();
    let e = model.run_f32(&[("x", &[1, 3], &[1.0, 2.0, 3.0])]).unwrap_err();
    assert!(matches!(e, OrtError::Run { .. }), "{e}");
}

#[test]
fn a_missing_or_corrupt_model_file_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("absent.onnx");
    let e = OrtModel::load(&missing, 1).err().unwrap();
    assert!(e.to_string().contains("absent.onnx") && e.to_string().contains("no such file"), "{e}");
    let corrupt = dir.path().join("corrupt.onnx");
    std::fs::write(&corrupt, b"this is not protobuf").unwrap();
    let e = OrtModel::load(&corrupt, 1).err().unwrap();
    assert!(e.to_string().starts_with(&format!("model `{}`", corrupt.display())), "{e}");
}

#[test]
fn a_missing_library_says_which_command_fixes_it() {
    let empty = tempfile::tempdir().unwrap();
    let e = find_library_in(None, &[empty.path().to_path_buf()]).unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains("run `runtime/provision-ort.sh`"), "{msg}");
    assert!(msg.contains(&empty.path().display().to_string()), "{msg}");

    let e = find_library_in(Some(PathBuf::from("/nonexistent/libonnxruntime.so")), &[]).unwrap_err();
    assert!(e.to_string().contains("ORT_DYLIB_PATH is set to `/nonexistent/libonnxruntime.so`"), "{e}");
}

#[test]
fn the_provisioning_script_pins_the_version_the_runtime_looks_for() {
    let script = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/provision-ort.sh")).unwrap();
    let pinned = format!("ORT_VERSION=\"${{ORT_VERSION:-{}}}\"", drivingagent_runtime::onnx::ORT_VERSION);
    assert!(script.contains(&pinned), "script must pin {pinned}");
}
