//! Every contract type serialises to RON and parses back equal (property test), and the wire
//! header round-trips through its bytes.

use std::path::Path;

use drivingagent_schemas::wire::{TensorDesc, WireHeader, WireKind, layout};
use drivingagent_schemas::*;
use proptest::collection::vec;
use proptest::option;
use proptest::prelude::*;

/// Text with the characters RON must escape (quotes, backslashes, newlines, unicode).
fn text() -> impl Strategy<Value = String> {
    "[a-zA-Z0-9 _.\\-\"\\\\\n√é]{0,12}"
}

fn ident() -> impl Strategy<Value = String> {
    "[a-z][a-z0-9_-]{0,8}"
}

fn num() -> impl Strategy<Value = f64> {
    prop_oneof![Just(0.0), 0.0f64..1e6, proptest::num::f64::NORMAL.prop_map(f64::abs)]
}

fn dtype() -> impl Strategy<Value = DType> {
    proptest::sample::select(DType::ALL.to_vec())
}

fn shape() -> impl Strategy<Value = Shape> {
    vec(prop_oneof![(1u64..100_000).prop_map(Dim::Fixed), "[A-Z][a-z0-9_]{0,3}".prop_map(Dim::Symbol)], 0..5)
        .prop_map(Shape)
}

fn tensor() -> impl Strategy<Value = TensorSpec> {
    (ident(), ident(), dtype(), shape()).prop_map(|(name, field, dtype, shape)| TensorSpec {
        name,
        field,
        dtype,
        shape,
    })
}

fn mode() -> impl Strategy<Value = ToolMode> {
    prop_oneof![Just(ToolMode::Reuse), Just(ToolMode::Refresh), Just(ToolMode::Skip)]
}

fn validity() -> impl Strategy<Value = Validity> {
    prop_oneof![Just(Validity::CurrentFrame), num().prop_map(Validity::MaxAgeMs), Just(Validity::UntilInputsChange)]
}

fn names() -> impl Strategy<Value = Vec<String>> {
    vec(ident(), 0..4)
}

fn profile() -> impl Strategy<Value = AgentToolProfile> {
    let kind = prop_oneof![
        Just(ProfileKind::AdapterProfile),
        Just(ProfileKind::ModuleProfile),
        Just(ProfileKind::ExternalProfile)
    ];
    let status = proptest::sample::select(vec![
        ProfileStatus::AppendixExample,
        ProfileStatus::Reference,
        ProfileStatus::Candidate,
        ProfileStatus::Admitted,
        ProfileStatus::Rejected,
    ]);
    let inputs = (names(), names(), names(), names(), names(), names()).prop_map(|(a, b, c, d, e, f)| ProfileInputs {
        required_cache_fields: a,
        optional_cache_fields: b,
        required_meta_fields: c,
        optional_meta_fields: d,
        required_capability_fields: e,
        hook_capability_fields: f,
    });
    let outputs = (names(), names(), names()).prop_map(|(a, b, c)| ProfileOutputs {
        main_planner_outputs: a,
        semantic_diagnostics: b,
        training_outputs: c,
    });
    let contract = (
        prop_oneof![Just(ExecutionClass::Inline), Just(ExecutionClass::Async)],
        any::<bool>(),
        any::<bool>(),
        ident(),
        shape(),
    )
        .prop_map(|(execution_class, affects_current_frame, latest_wins, output_key, output_shape)| {
            RuntimeContract { execution_class, affects_current_frame, latest_wins, output_key, output_shape }
        });
    let model = option::of(
        (text(), vec(tensor(), 0..3), vec(tensor(), 0..3)).prop_map(|(path, inputs, outputs)| ModelBinding {
            path,
            inputs,
            outputs,
        }),
    );
    let descriptive = (ident(), kind, status, text(), ident(), names(), text(), text(), text(), option::of(text()));
    let policy = (text(), mode(), num()).prop_map(|(signal, default_mode, default_threshold)| ActivationPolicy {
        signal,
        default_mode,
        default_threshold,
    });
    let rest = (
        policy,
        names(),
        inputs,
        outputs,
        contract,
        (any::<u64>(), option::of(num()), option::of(text())),
        text(),
        (option::of(text()), option::of(text()), option::of(text())),
        vec(text(), 0..3),
        model,
        vec((ident(), validity()).prop_map(|(field, rule)| OutputValidity { field, rule }), 0..3),
    );
    (descriptive, rest).prop_map(
        |(
            (
                name,
                kind,
                status,
                host_architecture,
                hook_point,
                capabilities,
                role,
                purpose,
                attachment_rationale,
                activation_narrative,
            ),
            (
                activation_policy,
                planning_phases,
                inputs,
                outputs,
                runtime_contract,
                (pc, lat, note),
                scheduler_note,
                (claim_alignment, training_evidence, acceptance_record),
                limitations,
                model,
                validity,
            ),
        )| AgentToolProfile {
            name,
            kind,
            status,
            host_architecture,
            hook_point,
            capabilities,
            role,
            purpose,
            attachment_rationale,
            activation_narrative,
            activation_policy,
            planning_phases,
            inputs,
            outputs,
            runtime_contract,
            model_profile: ModelProfile { parameter_count: pc, latency_ms: lat, latency_note: note },
            scheduler_note,
            claim_alignment,
            training_evidence,
            acceptance_record,
            limitations,
            model,
            validity,
        },
    )
}

fn blueprint() -> impl Strategy<Value = Blueprint> {
    let cache = vec(
        (ident(), dtype(), shape(), text()).prop_map(|(name, dtype, shape, description)| CacheField {
            name,
            dtype,
            shape,
            description,
        }),
        0..4,
    );
    let meta = vec((ident(), text()).prop_map(|(name, description)| MetaField { name, description }), 0..3);
    let points = vec(
        (ident(), names(), names(), text()).prop_map(|(name, readable, writable, description)| AttachmentPoint {
            name,
            readable,
            writable,
            description,
        }),
        0..3,
    );
    let modules = vec(
        (ident(), names(), names(), text()).prop_map(|(name, consumes, produces, description)| Module {
            name,
            consumes,
            produces,
            description,
        }),
        0..3,
    );
    (ident(), text(), names(), cache, meta, points, modules).prop_map(
        |(name, host_architecture, stream_fields, cache_fields, meta_fields, attachment_points, modules)| Blueprint {
            name,
            host_architecture,
            stream_fields,
            cache_fields,
            meta_fields,
            attachment_points,
            modules,
        },
    )
}

fn latency() -> impl Strategy<Value = LatencyTable> {
    let entries = vec(
        (text(), num(), option::of(any::<u32>())).prop_map(|(tool, latency_ms, samples)| LatencyEntry {
            tool,
            latency_ms,
            samples,
        }),
        0..5,
    );
    (text(), text(), text(), entries).prop_map(|(device, date, method, entries)| LatencyTable {
        device,
        date,
        method,
        entries,
    })
}

fn plan() -> impl Strategy<Value = SchedulePlan> {
    let action = prop_oneof![
        Just(Action::Reuse),
        (any::<u32>(), option::of(any::<u32>()))
            .prop_map(|(period_frames, phase_frames)| Action::Refresh { period_frames, phase_frames }),
        Just(Action::Skip)
    ];
    let tools = vec((ident(), action).prop_map(|(tool, action)| ToolPlan { tool, action }), 0..5);
    (any::<u64>(), any::<u64>(), option::of(num()), tools, option::of(text())).prop_map(
        |(made_at_ns, effective_from_ns, fps_requirement, tools, rationale)| SchedulePlan {
            made_at_ns,
            effective_from_ns,
            fps_requirement,
            tools,
            rationale,
        },
    )
}

fn stack() -> impl Strategy<Value = Stack> {
    let worker = (
        any::<u16>(),
        vec(0usize..64, 0..3),
        any::<bool>(),
        any::<u32>(),
        any::<u32>(),
        proptest::option::of(num()),
        proptest::option::of(num()),
        proptest::option::of((text(), any::<u32>(), any::<u32>())),
    )
        .prop_map(
            |(
                intra_threads,
                cpu_pin,
                pad_to_latency_table,
                spin_us,
                heartbeat_ms,
                deadline_ms,
                max_sample_mib,
                remote,
            )| {
                WorkerSettings {
                    intra_threads,
                    cpu_pin,
                    pad_to_latency_table,
                    spin_us,
                    heartbeat_ms,
                    deadline_ms,
                    max_sample_mib,
                    remote: remote.map(|(endpoint, timeout_ms, lease_ms)| RemoteWorker {
                        endpoint,
                        timeout_ms,
                        lease_ms,
                    }),
                }
            },
        );
    let tools = vec((text(), worker).prop_map(|(profile, worker)| StackTool { profile, worker }), 0..4);
    let sched = (num(), num(), ident(), vec(0usize..64, 0..3), num(), any::<u32>(), vec(ident(), 0..3)).prop_map(
        |(input_hz, fps_requirement, policy, cpu_pin, min_plan_interval_ms, max_background, control_outputs)| {
            SchedulerSettings {
                input_hz,
                fps_requirement,
                policy,
                cpu_pin,
                min_plan_interval_ms,
                max_background,
                control_outputs,
            }
        },
    );
    (ident(), text(), text(), tools, sched).prop_map(|(name, blueprint, latency_table, tools, scheduler)| Stack {
        name,
        blueprint,
        latency_table,
        tools,
        scheduler,
    })
}

fn round_trip<T: Contract + serde::Serialize + PartialEq + std::fmt::Debug>(value: &T) -> Result<(), TestCaseError> {
    let text = to_ron(value).map_err(|e| TestCaseError::fail(e.to_string()))?;
    let back =
        parse_str::<T>(Path::new("roundtrip.ron"), &text).map_err(|e| TestCaseError::fail(format!("{e}\n{text}")))?;
    prop_assert_eq!(&back.value, value, "{}", text);
    // The written file says what kind it is.
    prop_assert_eq!(
        detect_kind(Path::new("x"), &text).map_err(|e| TestCaseError::fail(e.to_string()))?.struct_name(),
        T::KIND
    );
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn profiles_round_trip(p in profile()) { round_trip(&p)?; }

    #[test]
    fn blueprints_round_trip(b in blueprint()) { round_trip(&b)?; }

    #[test]
    fn latency_tables_round_trip(l in latency()) { round_trip(&l)?; }

    #[test]
    fn plans_round_trip(p in plan()) { round_trip(&p)?; }

    #[test]
    fn stacks_round_trip(s in stack()) { round_trip(&s)?; }

    #[test]
    fn wire_headers_round_trip(
        dims in vec(vec(1u64..64, 0..4), 0..8),
        kind in prop_oneof![Just(WireKind::Request), Just(WireKind::Response)],
        ids in (any::<u64>(), any::<u64>(), any::<u64>()),
    ) {
        let spec: Vec<(DType, &[u64])> = dims.iter().map(|d| (DType::F32, d.as_slice())).collect();
        let (descs, total): (Vec<TensorDesc>, usize) = layout(&spec);
        let mut h = WireHeader::new(kind, ids.0, ids.1, ids.2);
        h.set_tensors(&descs);
        let mut buf = vec![0u8; total];
        buf[..std::mem::size_of::<WireHeader>()].copy_from_slice(bytemuck::bytes_of(&h));
        let back = WireHeader::read(&buf).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(back, h);
        for (i, d) in dims.iter().enumerate() {
            prop_assert_eq!(back.tensor(i, total).unwrap().dims, d.as_slice());
        }
    }
}

#[test]
fn the_shipped_files_round_trip() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples");
    let p = load::<AgentToolProfile>(&dir.join("appendix/field_conditioned_concept_bottleneck_bridge.ron")).unwrap();
    round_trip(&p.value).unwrap();
    let l = load::<LatencyTable>(&dir.join("appendix/latency_table_a100.ron")).unwrap();
    assert_eq!(l.value.entries.len(), 17);
    round_trip(&l.value).unwrap();
    let s = load_stack(&dir.join("demo/stack.ron"), None).unwrap();
    round_trip(&s.stack.value).unwrap();
    round_trip(&s.blueprint.value).unwrap();
}
