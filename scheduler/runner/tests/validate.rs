//! `drivingagent validate` as a user runs it.

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn validate(args: &[&Path]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_drivingagent")).arg("validate").args(args).output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn copy_demo() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let src = root().join("schemas/examples/demo");
    for sub in ["", "profiles", "models"] {
        std::fs::create_dir_all(dir.path().join(sub)).unwrap();
        for e in std::fs::read_dir(src.join(sub)).unwrap() {
            let e = e.unwrap();
            if e.file_type().unwrap().is_file() {
                std::fs::copy(e.path(), dir.path().join(sub).join(e.file_name())).unwrap();
            }
        }
    }
    dir
}

fn edit(path: &Path, from: &str, to: &str) {
    let text = std::fs::read_to_string(path).unwrap();
    assert!(text.contains(from), "{} lacks {from:?}", path.display());
    std::fs::write(path, text.replacen(from, to, 1)).unwrap();
}

#[test]
fn the_shipped_files_validate() {
    let (code, out, err) = validate(&[&root().join("schemas/examples")]);
    assert_eq!(code, 0, "stdout:\n{out}\nstderr:\n{err}");
    assert!(out.contains("9 file(s) ok, 0 problem(s)"), "{out}");
    assert!(out.contains("design/ltp-sgate64.ron (DesignSpec)"), "{out}");
    assert!(out.contains("demo/stack.ron (Stack)"), "{out}");
}

#[test]
fn a_profile_that_does_not_match_its_onnx_model_names_both_sides() {
    let demo = copy_demo();
    let profile = demo.path().join("profiles/encoder.ron");
    edit(
        &profile,
        "(name: \"feat\", field: \"bev_feat\", dtype: f32, shape: [\"B\", 16])",
        "(name: \"features\", field: \"bev_feat\", dtype: f32, shape: [\"B\", 16])",
    );
    edit(
        &profile,
        "(name: \"bev\", field: \"bev\", dtype: f32, shape: [\"B\", 4, 8, 8])",
        "(name: \"bev\", field: \"bev\", dtype: i64, shape: [\"B\", 4, 8, 8])",
    );
    let (code, _out, err) = validate(&[&profile]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("profile declares output `features` but the model has no such output (model outputs: `feat`)"),
        "{err}"
    );
    assert!(err.contains("the model has output `feat` (B, 16) that the profile does not declare"), "{err}");
    assert!(err.contains("input `bev`: profile says i64 but the model says f32"), "{err}");
    assert!(err.contains("encoder.onnx"), "{err}");
}

#[test]
fn a_wrong_parameter_count_is_caught_from_the_onnx_file() {
    let demo = copy_demo();
    let profile = demo.path().join("profiles/planner.ron");
    edit(&profile, "parameter_count: 1036", "parameter_count: 1000");
    let (code, _out, err) = validate(&[&profile]);
    assert_eq!(code, 1);
    assert!(err.contains("parameter_count 1000 disagrees with the 1036 parameters in"), "{err}");
}

#[test]
fn a_missing_or_corrupt_model_file_is_named() {
    let demo = copy_demo();
    std::fs::write(demo.path().join("models/planner.onnx"), b"garbage").unwrap();
    std::fs::remove_file(demo.path().join("models/encoder.onnx")).unwrap();
    let (code, _out, err) = validate(&[&demo.path().join("stack.ron")]);
    assert_eq!(code, 1);
    assert!(err.contains("encoder.onnx`: cannot read"), "{err}");
    assert!(err.contains("planner.onnx`: not a valid ONNX model"), "{err}");
}

#[test]
fn problems_go_to_stderr_with_position_and_exit_code_1() {
    let demo = copy_demo();
    edit(&demo.path().join("latency.ron"), "(tool: \"demo-encoder\", latency_ms: 0.05),", "");
    let (code, out, err) = validate(&[demo.path()]);
    assert_eq!(code, 1);
    let line = err.lines().find(|l| l.contains("no entry for tool `demo-encoder`")).expect(&err);
    assert!(line.starts_with("error ") && line.contains("stack.ron:7:5: `latency_table`:"), "{line}");
    assert!(out.contains("1 problem(s)"), "{out}");
}

#[test]
fn a_path_that_does_not_exist() {
    let (code, _out, err) = validate(&[Path::new("/no/such/stack.ron")]);
    assert_eq!(code, 1);
    assert!(err.contains("/no/such/stack.ron:1:1: no such file or folder"), "{err}");
}
