//! One test per kind of bad input: each asserts the message, the file and the field named.

use std::path::{Path, PathBuf};

use drivingagent_schemas::{
    AgentToolProfile, Diagnostics, SchedulePlan, Stack, detect_kind, load, load_stack, parse_str,
};

const DEMO: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/demo");
const APPENDIX_PROFILE: &str =
    concat!(env!("CARGO_MANIFEST_DIR"), "/examples/appendix/field_conditioned_concept_bottleneck_bridge.ron");

/// A copy of the demo stack in a temporary folder, with edits applied to its files.
struct Demo {
    dir: tempfile::TempDir,
}

impl Demo {
    fn new() -> Demo {
        let dir = tempfile::tempdir().unwrap();
        copy_dir(Path::new(DEMO), dir.path());
        Demo { dir }
    }
    fn path(&self, rel: &str) -> PathBuf {
        self.dir.path().join(rel)
    }
    /// Replace `from` by `to` in a file; the text must be there (a test must not pass vacuously).
    fn edit(&self, rel: &str, from: &str, to: &str) -> &Demo {
        let p = self.path(rel);
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(text.contains(from), "{rel} does not contain {from:?}");
        std::fs::write(&p, text.replacen(from, to, 1)).unwrap();
        self
    }
    fn stack_errors(&self) -> Diagnostics {
        load_stack(&self.path("stack.ron"), None).expect_err("the edited stack must be rejected")
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

/// The one diagnostic whose message contains `needle`; shows all of them otherwise.
fn find<'a>(d: &'a Diagnostics, needle: &str) -> &'a drivingagent_schemas::Diagnostic {
    d.iter().find(|x| x.message.contains(needle)).unwrap_or_else(|| panic!("no problem mentions {needle:?}; got:\n{d}"))
}

#[test]
fn the_shipped_files_are_accepted() {
    let s = load_stack(&Path::new(DEMO).join("stack.ron"), None).unwrap();
    assert_eq!(s.profiles.len(), 2);
    load::<AgentToolProfile>(Path::new(APPENDIX_PROFILE)).unwrap();
    load::<SchedulePlan>(&Path::new(DEMO).join("plan.ron")).unwrap();
}

#[test]
fn a_syntax_error_names_file_line_and_column() {
    let text = "Stack(\n  name: \"demo\",\n  blueprint \"b.ron\",\n)";
    let e = parse_str::<Stack>(Path::new("s.ron"), text).unwrap_err();
    let d = &e.0[0];
    assert_eq!(d.file, Path::new("s.ron"));
    assert_eq!((d.pos.line, d.pos.col), (3, 12));
    assert!(d.message.starts_with("cannot read Stack: Expected colon"), "{}", d.message);
    assert!(e.to_string().starts_with("s.ron:3:12: "), "{e}");
}

#[test]
fn a_wrong_type_names_the_field() {
    let text = "Stack(\n  name: \"demo\",\n  blueprint: 3,\n)";
    let e = parse_str::<Stack>(Path::new("s.ron"), text).unwrap_err();
    assert_eq!(e.0[0].field, "blueprint");
    assert_eq!(e.to_string(), "s.ron:3:13: `blueprint`: cannot read Stack: Expected string");
}

#[test]
fn an_unknown_field_is_named_with_the_expected_ones() {
    let demo = Demo::new();
    demo.edit("profiles/planner.ron", "scheduler_note:", "schedulr_note:");
    let e = load::<AgentToolProfile>(&demo.path("profiles/planner.ron")).unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains("profiles/planner.ron:"), "{msg}");
    assert!(msg.contains("Unexpected field named `schedulr_note` in `AgentToolProfile`"), "{msg}");
}

#[test]
fn a_missing_field_is_named() {
    let demo = Demo::new();
    demo.edit("latency.ron", "method: \"hand-set for the demo stack\",", "");
    let e = demo.stack_errors();
    find(&e, "Unexpected missing field named `method` in `LatencyTable`");
}

#[test]
fn an_output_key_that_is_not_an_output() {
    let demo = Demo::new();
    demo.edit("profiles/planner.ron", "output_key: \"trajectory\"", "output_key: \"trajectry\"");
    let e = demo.stack_errors();
    let d = find(&e, "output_key `trajectry` is not among the outputs");
    assert_eq!(d.field, "runtime_contract.output_key");
    assert!(d.file.ends_with("profiles/planner.ron"));
    assert_eq!(d.pos.line, 19);
}

#[test]
fn an_input_field_no_module_produces() {
    // In a blueprint: a module consumes a field no module produces and the stream lacks.
    let demo = Demo::new();
    demo.edit("blueprint.ron", "stream_fields: [\"bev\", \"command\"]", "stream_fields: [\"bev\"]");
    let e = demo.stack_errors();
    let d = find(&e, "input field `command` of module `planner` is produced by no module and is not a stream field");
    assert_eq!(d.field, "modules[1].consumes[1]");

    // In a stack: a tool requires a field nothing in the stack provides.
    let demo = Demo::new();
    demo.edit(
        "profiles/encoder.ron",
        "required_cache_fields: [\"bev\"]",
        "required_cache_fields: [\"bev\", \"lidar\"]",
    );
    let e = demo.stack_errors();
    let d = find(&e, "input field `lidar` is produced by no module or tool of the stack and is not a stream field");
    assert_eq!(d.field, "inputs.required_cache_fields[1]");
}

#[test]
fn a_duplicate_tool_name() {
    let demo = Demo::new();
    demo.edit("profiles/planner.ron", "name: \"demo-planner\"", "name: \"demo-encoder\"");
    let e = demo.stack_errors();
    let d = find(&e, "duplicate tool name `demo-encoder` (tools[0] has the same name)");
    assert!(d.file.ends_with("stack.ron"));
    assert_eq!(d.field, "tools[1].profile");
    assert_eq!(d.pos.line, 10);
}

#[test]
fn a_latency_table_missing_a_tool_of_the_stack() {
    let demo = Demo::new();
    demo.edit("latency.ron", "(tool: \"demo-planner\", latency_ms: 0.02),", "");
    let e = demo.stack_errors();
    let d = find(&e, "has no entry for tool `demo-planner`");
    assert_eq!(d.field, "latency_table");
    assert!(d.file.ends_with("stack.ron"));
}

#[test]
fn shapes_that_disagree_between_producer_and_consumer() {
    let demo = Demo::new();
    // The planner reads bev_feat as (B, 32) while the encoder and blueprint say (B, 16).
    demo.edit(
        "profiles/planner.ron",
        "field: \"bev_feat\", dtype: f32, shape: [\"B\", 16]",
        "field: \"bev_feat\", dtype: f32, shape: [\"B\", 32]",
    );
    let e = demo.stack_errors();
    let d =
        find(&e, "tool `demo-encoder` declares it as f32 (B, 16) but tool `demo-planner` consumes it as f32 (B, 32)");
    assert_eq!(d.field, "model.inputs[0].shape");
    find(&e, "blueprint `demo` declares it as f32 (B, 16) but tool `demo-planner` consumes it as f32 (B, 32)");
}

#[test]
fn a_dtype_that_disagrees_between_producer_and_consumer() {
    let demo = Demo::new();
    demo.edit("profiles/planner.ron", "field: \"command\", dtype: f32", "field: \"command\", dtype: i64");
    let e = demo.stack_errors();
    find(
        &e,
        "field `command`: blueprint `demo` declares it as f32 (B, 3) but tool `demo-planner` consumes it as i64 (B, 3)",
    );
}

#[test]
fn an_unknown_attachment_point() {
    let demo = Demo::new();
    demo.edit("profiles/planner.ron", "hook_point: \"pre_planning\"", "hook_point: \"pre_plan\"");
    let e = demo.stack_errors();
    find(&e, "hook_point `pre_plan` is not an attachment point of blueprint `demo` (`post_backbone`, `pre_planning`)");
}

#[test]
fn an_async_tool_cannot_affect_the_current_frame() {
    let demo = Demo::new();
    demo.edit("profiles/encoder.ron", "execution_class: inline", "execution_class: async");
    let e = load::<AgentToolProfile>(&demo.path("profiles/encoder.ron")).unwrap_err();
    let d = find(&e, "an async tool cannot affect the current frame");
    assert_eq!(d.field, "runtime_contract.affects_current_frame");
}

#[test]
fn a_model_tensor_bound_to_a_field_the_profile_does_not_declare() {
    let demo = Demo::new();
    demo.edit("profiles/planner.ron", "(name: \"cmd\", field: \"command\"", "(name: \"cmd\", field: \"route\"");
    let e = load::<AgentToolProfile>(&demo.path("profiles/planner.ron")).unwrap_err();
    find(&e, "input tensor `cmd` reads field `route`, which is not among the profile's cache-field inputs");
    find(&e, "required input `command` is read by no tensor of the model");
}

#[test]
fn a_stack_tool_without_a_model() {
    let demo = Demo::new();
    let appendix = std::fs::read_to_string(APPENDIX_PROFILE).unwrap();
    std::fs::write(demo.path("profiles/bridge.ron"), appendix).unwrap();
    demo.edit(
        "stack.ron",
        "(profile: \"profiles/planner.ron\"",
        "(profile: \"profiles/bridge.ron\"), (profile: \"profiles/planner.ron\"",
    );
    let e = demo.stack_errors();
    find(&e, "tool `FieldConditionedConceptBottleneckBridge` is in stack `demo` but its profile names no model");
}

#[test]
fn a_plan_that_would_change_the_frame_it_was_asked_on() {
    let text = "SchedulePlan(made_at_ns: 5, effective_from_ns: 5, tools: [(tool: \"a\", action: Refresh(period_frames: 0)), (tool: \"a\", action: Skip), (tool: \"b\", action: Refresh(period_frames: 4, phase_frames: Some(4)))])";
    let loaded = parse_str::<SchedulePlan>(Path::new("p.ron"), text).unwrap();
    let mut found = Diagnostics::default();
    loaded.value.check(&mut loaded.checker(&mut found));
    find(&found, "effective_from_ns 5 must be > made_at_ns 5");
    find(&found, "tool `a`: period_frames must be ≥ 1");
    let d = find(&found, "tool `b`: phase_frames 4 must be < period_frames 4");
    assert_eq!(d.field, "tools[2].action.phase_frames");
    let d = find(&found, "duplicate tool `a`");
    assert_eq!(d.field, "tools[1]");
}

#[test]
fn a_bad_stack_setting() {
    let demo = Demo::new();
    demo.edit("stack.ron", "policy: \"zero-shot\"", "policy: \"zero_shot\"");
    demo.edit("stack.ron", "name: \"demo\"", "name: \"demo stack\"");
    let e = demo.stack_errors();
    find(&e, "unknown plan policy `zero_shot` (one of: all-on, fixed-rate, zero-shot, llm, oracle)");
    find(&e, "stack name `demo stack` may hold only letters, digits, `_` and `-`");
}

#[test]
fn a_call_deadline_that_is_not_a_positive_number() {
    let demo = Demo::new();
    demo.edit(
        "stack.ron",
        "(profile: \"profiles/planner.ron\", worker: (intra_threads: 1))",
        "(profile: \"profiles/planner.ron\", worker: (intra_threads: 1, deadline_ms: Some(0.0)))",
    );
    let e = demo.stack_errors();
    let d = find(&e, "deadline_ms must be a number > 0, got 0");
    assert_eq!(d.field, "tools[1].worker.deadline_ms");
}

#[test]
fn a_sample_limit_that_is_not_a_positive_size() {
    let demo = Demo::new();
    demo.edit(
        "stack.ron",
        "(profile: \"profiles/planner.ron\", worker: (intra_threads: 1))",
        "(profile: \"profiles/planner.ron\", worker: (intra_threads: 1, max_sample_mib: Some(-4.0)))",
    );
    let e = demo.stack_errors();
    let d = find(&e, "max_sample_mib must be a number in (0, 1048576], got -4");
    assert_eq!(d.field, "tools[1].worker.max_sample_mib");
}

#[test]
fn a_control_output_no_inline_tool_produces() {
    let demo = Demo::new();
    demo.edit("stack.ron", "control_outputs: [\"trajectory\"]", "control_outputs: [\"trajectory\", \"traj\"]");
    let e = demo.stack_errors();
    let d = find(&e, "control output `traj` is produced by no tool of the stack");
    assert_eq!(d.field, "scheduler.control_outputs[1]");
    assert_eq!(e.len(), 1, "{e}");
}

#[test]
fn a_missing_referenced_file() {
    let demo = Demo::new();
    std::fs::remove_file(demo.path("blueprint.ron")).unwrap();
    let e = demo.stack_errors();
    let d = find(&e, "cannot read file");
    assert!(d.file.ends_with("blueprint.ron"));
}

#[test]
fn a_file_of_unknown_kind() {
    let e = detect_kind(Path::new("x.ron"), "// hello\n#![enable(implicit_some)]\nProfile(name: \"x\")").unwrap_err();
    assert_eq!(
        e.to_string(),
        "x.ron:3:1: cannot tell what kind of contract this is (`Profile`): start it with one of `AgentToolProfile(`, `Blueprint(`, `LatencyTable(`, `SchedulePlan(`, `Stack(`, `DesignSpec(`"
    );
}

#[test]
fn every_problem_is_reported_not_just_the_first() {
    let demo = Demo::new();
    demo.edit("profiles/planner.ron", "output_key: \"trajectory\"", "output_key: \"nope\"");
    demo.edit("latency.ron", "(tool: \"demo-planner\", latency_ms: 0.02),", "");
    demo.edit("profiles/encoder.ron", "hook_point: \"post_backbone\"", "hook_point: \"nowhere\"");
    let e = demo.stack_errors();
    find(&e, "output_key `nope`");
    find(&e, "no entry for tool `demo-planner`");
    find(&e, "hook_point `nowhere`");
}

const SPEC: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/design/ltp-sgate64.ron");

#[test]
fn a_design_spec_is_checked_with_file_line_and_field() {
    use drivingagent_schemas::{DesignSpec, FileKind};
    let text = std::fs::read_to_string(SPEC).unwrap();
    assert_eq!(detect_kind(Path::new(SPEC), &text).unwrap(), FileKind::DesignSpec);
    let spec = load::<DesignSpec>(Path::new(SPEC)).unwrap().value;
    assert_eq!(spec.rewrites, "henet_bev_feat");
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("spec.ron");
    // The rewritten field must be read; the output must be new; the budget must be > 0.
    let edited = text
        .replace("rewrites: \"henet_bev_feat\"", "rewrites: \"henet_det_grid\"")
        .replace("field: \"henet_bev_feat_ltp_sgate64\"", "field: \"longtail_proposal\"")
        .replace("latency_budget_ms: 1.0", "latency_budget_ms: 0.0");
    std::fs::write(&bad, &edited).unwrap();
    let e = load::<DesignSpec>(&bad).unwrap_err();
    let d = find(&e, "the rewritten field `henet_det_grid` must be one of the required inputs");
    assert_eq!(d.field, "rewrites");
    assert_eq!(d.pos.line, 17);
    find(&e, "the output `longtail_proposal` must be a new field");
    assert_eq!(find(&e, "must be > 0, got 0").field, "runtime.latency_budget_ms");
    // An inline-only attribute on an async module, and a field the spec does not know.
    std::fs::write(&bad, text.replace("execution_class: inline", "execution_class: async")).unwrap();
    find(&load::<DesignSpec>(&bad).unwrap_err(), "only an inline module can affect the current frame");
    std::fs::write(&bad, text.replace("margin: 0.05", "margn: 0.05")).unwrap();
    find(&load::<DesignSpec>(&bad).unwrap_err(), "Unexpected field named `margn`");
}

#[test]
fn a_remote_worker_with_a_bad_endpoint_and_a_timeout_past_three_heartbeats() {
    let demo = Demo::new();
    demo.edit(
        "stack.ron",
        "(profile: \"profiles/planner.ron\", worker: (intra_threads: 1))",
        "(profile: \"profiles/planner.ron\", worker: (intra_threads: 1, heartbeat_ms: 100, remote: Some((endpoint: \"udp/10.0.0.2\", timeout_ms: 301))))",
    );
    let e = demo.stack_errors();
    let d = find(&e, "endpoint `udp/10.0.0.2` is not `tcp/<host>:<port>`");
    assert_eq!(d.field, "tools[1].worker.remote.endpoint");
    let d = find(&e, "timeout_ms must be in 1..=300 (3 heartbeats of 100 ms");
    assert_eq!(d.field, "tools[1].worker.remote.timeout_ms");
    assert!(d.message.contains("got 301"), "{}", d.message);
    assert_eq!(e.len(), 2, "{e}");
}

#[test]
fn a_remote_worker_endpoint_without_a_port() {
    let demo = Demo::new();
    demo.edit(
        "stack.ron",
        "(profile: \"profiles/planner.ron\", worker: (intra_threads: 1))",
        "(profile: \"profiles/planner.ron\", worker: (intra_threads: 1, remote: Some((endpoint: \"tcp/ecu2:http\"))))",
    );
    let e = demo.stack_errors();
    let d = find(&e, "endpoint `tcp/ecu2:http`: `http` is not a port");
    assert_eq!(d.field, "tools[1].worker.remote.endpoint");
    assert_eq!(e.len(), 1, "{e}");
}
