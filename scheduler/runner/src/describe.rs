//! `drivingagent describe <stack.ron> [--json]`: the contract an external simulator needs to
//! drive a stack over iceoryx2, generated from the code that implements it (service names and
//! settings, the wire header's fields and offsets, flag and dtype values, every stream field
//! with its full shape, the control output's layout, start order and timeouts) — never copied
//! by hand.

use std::mem::{offset_of, size_of};

use drivingagent_runtime::protocol::{FLAG_END_OF_STREAM, FLAG_FALLBACK, FLAG_FIRST_OF_SCENE, Names};
use drivingagent_runtime::worker::frames_sizing;
use drivingagent_scheduler::Graph;
use drivingagent_scheduler::io::CONTROL_SIZING;
use drivingagent_schemas::wire::{
    HEADER_SIZE, MAX_RANK, MAX_TENSORS, TENSOR_ALIGN, TensorDesc, WIRE_MAGIC, WIRE_VERSION, WireHeader, WireKind,
};
use drivingagent_schemas::{DType, load_stack};
use serde_json::{Value, json};

fn settings_json(s: drivingagent_runtime::ipc::ServiceSettings) -> Value {
    json!({
        "service_type": "ipc",
        "messaging_pattern": "publish_subscribe",
        "payload_element_type": "u64",
        "user_header_type": "()",
        "payload_type": "[u64] (a slice of u64; the sample is the wire header followed by the tensors)",
        "user_header": "none (())",
        "max_publishers": s.max_publishers,
        "max_subscribers": s.max_subscribers,
        "subscriber_max_buffer_size": s.subscriber_max_buffer_size,
        "subscriber_max_borrowed_samples": s.subscriber_max_borrowed_samples,
        "history_size": s.history_size,
        "enable_safe_overflow": s.enable_safe_overflow,
    })
}

/// A struct layout as JSON: (name, offset, size, meaning) per field, with the field's type
/// for a program: every field of the header and of `TensorDesc` is an unsigned little-endian
/// integer of its size, except the two arrays (`shape`: `u64[MAX_RANK]`, `tensors`:
/// `TensorDesc[MAX_TENSORS]`).
fn layout_json(fields: &[(&str, usize, usize, String)]) -> Value {
    fields
        .iter()
        .map(|(n, o, s, m)| {
            let ty = match (*n, s) {
                ("shape", _) => format!("u64[{MAX_RANK}]"),
                ("tensors", _) => format!("TensorDesc[{MAX_TENSORS}]"),
                (_, 2) => "u16".into(),
                (_, 4) => "u32".into(),
                (_, 8) => "u64".into(),
                (_, s) => format!("u8[{s}]"),
            };
            json!({"name": n, "offset": o, "size": s, "type": ty, "meaning": m})
        })
        .collect()
}

/// The contract of a stack, as JSON.
pub fn contract(stack_path: &std::path::Path) -> Result<Value, String> {
    let stack = load_stack(stack_path, None).map_err(|d| d.to_string())?;
    let g = Graph::new(&stack, None).map_err(|e| e.to_string())?;
    let names = Names::new(&g.stack);
    let header_fields = [
        ("magic", offset_of!(WireHeader, magic), 4, format!("u32 = {WIRE_MAGIC:#010x} (\"DAT1\" little endian)")),
        ("version", offset_of!(WireHeader, version), 2, format!("u16 = {WIRE_VERSION}")),
        ("kind", offset_of!(WireHeader, kind), 2, format!("u16: {} = frame (request), {} = control (response)", WireKind::Request as u16, WireKind::Response as u16)),
        ("frame_id", offset_of!(WireHeader, frame_id), 8, "u64: the frame's id, increasing except on a frame flagged first of a scene (else rejected); the control output carries the same".into()),
        ("event_time_ns", offset_of!(WireHeader, event_time_ns), 8, "u64: source timestamp (ns); must increase from frame to frame except on a frame flagged first of a scene (else the frame is rejected)".into()),
        ("sequence", offset_of!(WireHeader, sequence), 8, "u64: required, increasing per publisher (1, 2, 3, …): the workers name the sample they read by it; a frame whose sequence is not after the last one is rejected".into()),
        ("request_id", offset_of!(WireHeader, request_id), 8, "u64: 0 in a frame".into()),
        ("status", offset_of!(WireHeader, status), 4, "u32: 0".into()),
        ("tensor_count", offset_of!(WireHeader, tensor_count), 4, format!("u32: number of tensors (≤ {MAX_TENSORS})")),
        ("compute_ns", offset_of!(WireHeader, compute_ns), 8, "u64: 0 in a frame".into()),
        ("copy_ns", offset_of!(WireHeader, copy_ns), 8, "u64: 0 in a frame".into()),
        ("service_ns", offset_of!(WireHeader, service_ns), 8, "u64: 0 in a frame".into()),
        ("flags", offset_of!(WireHeader, flags), 4, format!("u32 bits: {FLAG_FIRST_OF_SCENE} = first frame of a scene, {FLAG_END_OF_STREAM} = end of stream (no tensors), {FLAG_FALLBACK} = the control output is a held fallback")),
        ("_reserved", offset_of!(WireHeader, _reserved), 4, "u32: 0".into()),
        ("tensors", offset_of!(WireHeader, tensors), size_of::<TensorDesc>() * MAX_TENSORS, format!("{MAX_TENSORS} × TensorDesc ({} bytes each)", size_of::<TensorDesc>())),
    ];
    let desc_fields = [
        ("dtype", offset_of!(TensorDesc, dtype), 4, "u32 dtype code".to_string()),
        ("rank", offset_of!(TensorDesc, rank), 4, format!("u32 (≤ {MAX_RANK})")),
        ("shape", offset_of!(TensorDesc, shape), 8 * MAX_RANK, format!("{MAX_RANK} × u64, the first `rank` used")),
        (
            "byte_offset",
            offset_of!(TensorDesc, byte_offset),
            8,
            format!("u64 from the start of the sample, a multiple of {TENSOR_ALIGN}"),
        ),
        ("byte_len", offset_of!(TensorDesc, byte_len), 8, "u64".into()),
    ];
    let field = |f: usize| {
        let info = &g.fields[f];
        json!({
            "name": info.name,
            "dtype": "f32",
            "dtype_code": DType::F32.code(),
            "shape": info.dims,
            "shape_note": "[B = 1, …] exactly: a tensor whose dims differ is rejected even if its element count matches",
            "elements": info.elements,
        })
    };
    let stream: Vec<Value> = g.stream.iter().map(|&f| field(f)).collect();
    let control: Vec<Value> = g.control.iter().map(|&f| field(f)).collect();
    let frames = frames_sizing(g.stream_readers()).settings();
    Ok(json!({
        "stack": g.stack,
        "services": {
            "frames": {
                "name": names.frames(),
                "direction": "your process publishes, the scheduler and the workers that read a stream field subscribe",
                "settings": settings_json(frames),
            },
            "control": {
                "name": names.control(),
                "direction": "the scheduler publishes one sample per frame, you subscribe",
                "settings": settings_json(CONTROL_SIZING.settings()),
            },
            "diagnostics": {
                "name": names.diagnostics(),
                "direction": "the run publishes a JSON snapshot (one u8 tensor) about 10 times a second; `drivingagent top` reads it; history 1, so a late reader gets the latest at once",
                "settings": settings_json(crate::diag::DIAG_SIZING.settings()),
            },
        },
        "wire_header": {
            "size": HEADER_SIZE,
            "magic": WIRE_MAGIC,
            "version": WIRE_VERSION,
            "max_tensors": MAX_TENSORS,
            "max_rank": MAX_RANK,
            "tensor_align": TENSOR_ALIGN,
            "tensor_desc_size": size_of::<TensorDesc>(),
            "kinds": {"frame": WireKind::Request as u16, "control": WireKind::Response as u16},
            "flags": {
                "first_of_scene": FLAG_FIRST_OF_SCENE,
                "end_of_stream": FLAG_END_OF_STREAM,
                "fallback": FLAG_FALLBACK,
            },
            "byte_order": "little endian, #[repr(C)]",
            "fields": layout_json(&header_fields),
            "tensor_desc": layout_json(&desc_fields),
        },
        "dtype_codes": DType::ALL.iter().map(|d| json!({"dtype": d.name(), "code": d.code()})).collect::<Vec<_>>(),
        "frame": {
            "kind": WireKind::Request as u16,
            "tensors": stream,
            "order": "one tensor per stream field, in this order",
        },
        "control": {
            "kind": WireKind::Response as u16,
            "tensors": control.first().cloned().map_or(Vec::new(), |c| vec![c]),
            "candidates": control,
            "layout": "the control field's values in order; for the reference stacks 6 waypoints (x, y) in metres, 0.5 s apart, in the ego frame at the frame's time (x forward, y left)",
        },
        "protocol": {
            "start_order": "either side may start first: the runtime (`drivingagent run <stack> --source iceoryx`) and a client (e.g. the Python package in python/) both open-or-create both services with exactly these settings. A frame published before the runtime subscribes is lost (history 0), so a client waits until the control service has a publisher: the runtime opens it last, after its frames subscriber and (kernel mode) every worker. A service created first with other settings (e.g. iceoryx2's defaults) makes the later side fail to open it; the runtime's error then names the settings to use",
            "idle_timeout": "the run ends after `--idle-s` seconds (default 10) without a frame, or at a frame with the end-of-stream flag",
            "burst": format!("frames published faster than the scheduler takes them queue up to subscriber_max_buffer_size = {} per subscriber; older ones are overwritten (safe overflow), never answered, and counted as dropped in the run's summary (from gaps in the sequence)", frames.subscriber_max_buffer_size),
            "rejected": "a frame whose tensors do not match (names by position, dtype, full shape) is rejected with a message naming the frame, the tensor and both shapes, and counted; the stream goes on",
        },
    }))
}

/// Markdown rows of a struct layout (`name`, `offset`, `size`, `meaning` per field).
fn layout_rows(fields: &Value) -> String {
    fields
        .as_array()
        .into_iter()
        .flatten()
        .map(|f| {
            format!(
                "| `{}` | {} | {} | {} |\n",
                f["name"].as_str().unwrap_or(""),
                f["offset"],
                f["size"],
                f["meaning"].as_str().unwrap_or("")
            )
        })
        .collect()
}

/// The contract as Markdown tables.
pub fn markdown(c: &Value) -> String {
    let mut md = format!(
        "# Frame and control contract of stack `{}`\n\n## Services\n\n| service | name | direction | settings |\n|---|---|---|---|\n",
        c["stack"].as_str().unwrap_or("?")
    );
    for k in ["frames", "control", "diagnostics"] {
        let s = &c["services"][k];
        md += &format!(
            "| {k} | `{}` | {} | {} |\n",
            s["name"].as_str().unwrap_or(""),
            s["direction"].as_str().unwrap_or(""),
            s["settings"].as_object().map_or(String::new(), |o| o
                .iter()
                .map(|(k, v)| format!("{k} = {v}"))
                .collect::<Vec<_>>()
                .join("; "))
        );
    }
    md += &format!(
        "\n## Wire header ({} bytes, {})\n\n| field | offset | size | meaning |\n|---|---|---|---|\n",
        c["wire_header"]["size"],
        c["wire_header"]["byte_order"].as_str().unwrap_or("")
    );
    md += &layout_rows(&c["wire_header"]["fields"]);
    md += "\nEach `TensorDesc`:\n\n| field | offset | size | meaning |\n|---|---|---|---|\n";
    md += &layout_rows(&c["wire_header"]["tensor_desc"]);
    md += "\n## dtype codes\n\n| dtype | code |\n|---|---|\n";
    for d in c["dtype_codes"].as_array().into_iter().flatten() {
        md += &format!("| {} | {} |\n", d["dtype"].as_str().unwrap_or(""), d["code"]);
    }
    md += &format!(
        "\n## A frame (kind = {}): {}\n\n| # | stream field | dtype (code) | shape | elements |\n|---|---|---|---|---|\n",
        c["frame"]["kind"],
        c["frame"]["order"].as_str().unwrap_or("")
    );
    for (i, t) in c["frame"]["tensors"].as_array().into_iter().flatten().enumerate() {
        md += &format!(
            "| {i} | `{}` | f32 ({}) | {} | {} |\n",
            t["name"].as_str().unwrap_or(""),
            t["dtype_code"],
            t["shape"],
            t["elements"]
        );
    }
    md += &format!("\n## The control output (kind = {})\n\n", c["control"]["kind"]);
    for t in c["control"]["tensors"].as_array().into_iter().flatten() {
        md += &format!(
            "One f32 tensor `{}`, shape {} ({} values): {}.\n",
            t["name"].as_str().unwrap_or(""),
            t["shape"],
            t["elements"],
            c["control"]["layout"].as_str().unwrap_or("")
        );
    }
    md += "\n## Protocol\n\n";
    for k in ["start_order", "idle_timeout", "burst", "rejected"] {
        md += &format!("- **{}**: {}\n", k.replace('_', " "), c["protocol"][k].as_str().unwrap_or(""));
    }
    md
}
