//! The committed demo ONNX files are exactly what the definitions produce, so they cannot rot.

#[test]
fn committed_demo_models_match_their_definitions() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../schemas/examples/demo/models");
    for (name, bytes) in drivingagent_nn::demo::demo_models().unwrap() {
        let committed = std::fs::read(dir.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(
            committed == bytes,
            "{name} differs from its definition; regenerate with `cargo run -p drivingagent-nn --example demo_models`"
        );
    }
}
