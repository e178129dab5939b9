//! The reference stack on disk is a valid stack: every profile matches its ONNX file (names,
//! dtypes, shapes, parameter count), the blueprint covers every field, the control outputs come
//! from inline planners.

use drivingagent_nn::OnnxInspector;
use drivingagent_schemas::{ExecutionClass, load_stack};
use drivingagent_stack::reference::{Size, train_stacks, write_reference};

#[test]
fn the_reference_stack_validates_against_its_models() {
    let dir = tempfile::tempdir().unwrap();
    let stacks = train_stacks(Size::Smoke, &dir.path().join("cache")).unwrap();
    let path = write_reference(&dir.path().join("reference"), &stacks).unwrap();
    let loaded = load_stack(&path, Some(&OnnxInspector)).unwrap_or_else(|d| panic!("{d}"));
    let names: Vec<&str> = loaded.profiles.iter().map(|p| p.value.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "henet-backbone",
            "henet-detection",
            "henet-occupancy",
            "henet-planner",
            "diffdrive-backbone",
            "diffdrive-perception",
            "diffdrive-planner",
            "longtail-proposer",
            "longtail-segmenter",
            "knowledge-retrieval",
            "instruction-encoder"
        ]
    );
    let occ = loaded.profile("henet-occupancy").unwrap();
    assert_eq!(occ.runtime_contract.execution_class, ExecutionClass::Inline);
    assert!(occ.model_profile.parameter_count > 1_000_000, "{}", occ.model_profile.parameter_count);
    let proposer = loaded.profile("longtail-proposer").unwrap();
    assert_eq!(proposer.runtime_contract.execution_class, ExecutionClass::Async);
    assert_eq!(proposer.kind, drivingagent_schemas::ProfileKind::ExternalProfile);
    let seg = loaded.profile("longtail-segmenter").unwrap();
    assert_eq!(
        (seg.activation_policy.signal.as_str(), seg.activation_policy.default_threshold),
        ("longtail_proposal", 0.5)
    );
    assert_eq!(seg.inputs.required_cache_fields, ["open_view", "longtail_proposal"]);
    let enc = loaded.profile("instruction-encoder").unwrap();
    assert_eq!(enc.validity[0].rule, drivingagent_schemas::Validity::UntilInputsChange);
    let planner = loaded.profile("henet-planner").unwrap();
    assert_eq!(planner.inputs.optional_cache_fields, ["henet_det_grid", "henet_occ_grid"]);
    assert_eq!(loaded.stack.value.scheduler.control_outputs, ["henet_trajectory", "diffdrive_trajectory"]);

    // A profile that no longer matches its model is refused, naming both sides.
    let p = path.parent().unwrap().join("profiles/henet-detection.ron");
    let text = std::fs::read_to_string(&p).unwrap();
    std::fs::write(&p, text.replacen("parameter_count: ", "parameter_count: 1", 1)).unwrap();
    let e = load_stack(&path, Some(&OnnxInspector)).unwrap_err().to_string();
    assert!(e.contains("parameter_count"), "{e}");
}
