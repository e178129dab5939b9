//! Regenerate the demo stack's ONNX files:
//! `cargo run -p drivingagent-nn --example demo_models -- schemas/examples/demo/models`
fn main() {
    let dir = std::env::args().nth(1).unwrap_or_else(|| "schemas/examples/demo/models".into());
    drivingagent_nn::demo::write_demo_models(std::path::Path::new(&dir)).unwrap_or_else(|e| {
        eprintln!("error: {e}");
        std::process::exit(1)
    });
    println!("wrote demo models to {dir}");
}
