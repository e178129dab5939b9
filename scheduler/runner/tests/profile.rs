//! `drivingagent profile` writes a latency table that validates and covers every tool.

use std::path::Path;
use std::process::Command;

use drivingagent_schemas::{LatencyTable, load};

#[test]
fn profile_writes_a_valid_table_with_every_tool() {
    let stack = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../schemas/examples/demo/stack.ron");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("latency.ron");
    let o = Command::new(env!("CARGO_BIN_EXE_drivingagent"))
        .args(["profile", "--runs", "5", "--warmup", "2", "--out"])
        .arg(&out)
        .arg(&stack)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t = load::<LatencyTable>(&out).unwrap().value;
    let tools: Vec<&str> = t.entries.iter().map(|e| e.tool.as_str()).collect();
    assert_eq!(tools, ["demo-encoder", "demo-planner"]);
    assert!(t.entries.iter().all(|e| e.latency_ms > 0.0 && e.samples == Some(5)));
    assert!(t.method.contains("1 intra-op thread") && t.method.contains("median of 5"), "{}", t.method);
}

#[test]
fn profile_of_a_stack_with_a_missing_model_names_it() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../schemas/examples/demo");
    let dir = tempfile::tempdir().unwrap();
    for sub in ["profiles", "models"] {
        std::fs::create_dir_all(dir.path().join(sub)).unwrap();
    }
    for f in [
        "stack.ron",
        "blueprint.ron",
        "latency.ron",
        "profiles/encoder.ron",
        "profiles/planner.ron",
        "models/planner.onnx",
    ] {
        std::fs::copy(src.join(f), dir.path().join(f)).unwrap();
    }
    let o = Command::new(env!("CARGO_BIN_EXE_drivingagent"))
        .arg("profile")
        .arg("--out")
        .arg(dir.path().join("measured.ron"))
        .arg(dir.path().join("stack.ron"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("encoder.onnx") && err.contains("no such file"), "{err}");
    assert!(!dir.path().join("measured.ron").exists());
}

#[test]
fn profile_does_not_replace_another_devices_table_unasked() {
    // The demo stack's table is "example values (not measured)": another device than this one.
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../schemas/examples/demo");
    let dir = tempfile::tempdir().unwrap();
    for sub in ["profiles", "models"] {
        std::fs::create_dir_all(dir.path().join(sub)).unwrap();
    }
    for f in [
        "stack.ron",
        "blueprint.ron",
        "latency.ron",
        "profiles/encoder.ron",
        "profiles/planner.ron",
        "models/encoder.onnx",
        "models/planner.onnx",
    ] {
        std::fs::copy(src.join(f), dir.path().join(f)).unwrap();
    }
    let table = dir.path().join("latency.ron");
    let before = std::fs::read_to_string(&table).unwrap();
    let run = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_drivingagent"))
            .args(["profile", "--runs", "3", "--warmup", "1"])
            .args(extra)
            .arg(dir.path().join("stack.ron"))
            .output()
            .unwrap()
    };
    let o = run(&[]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("example values (not measured)") && err.contains("--out") && err.contains("not replaced"),
        "{err}"
    );
    assert_eq!(std::fs::read_to_string(&table).unwrap(), before, "the table was changed");
    // Asked to: replaced by this machine's measurement, which a second run may then replace.
    let o = run(&["--force"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let measured = load::<LatencyTable>(&table).unwrap().value;
    assert_ne!(measured.device, "example values (not measured)");
    assert!(measured.entries.iter().all(|e| e.samples == Some(3)));
    let o = run(&[]);
    assert!(o.status.success(), "this machine's own table is replaced: {}", String::from_utf8_lossy(&o.stderr));
}
