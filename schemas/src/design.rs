//! The design specification (paper §3.1, "spec first"): what a module the design agent is about
//! to build must do, written before the module exists and checked against it afterwards.
//!
//! A spec names the gap it closes, the attachment point and host tool it attaches to, the cache
//! fields it reads (required and optional) and the planner-facing field it rewrites, its
//! supervision recipe, and its runtime attributes with explicit budgets. File-local checks here;
//! the checks against a stack's design space (does that field exist at that attachment point,
//! with that shape) are the design agent's verifier.

use serde::{Deserialize, Serialize};

use crate::diag::Checker;
use crate::profile::ExecutionClass;
use crate::tensor::{DType, Shape};

/// One tensor the module reads or writes, by cache field.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SpecField {
    pub field: String,
    pub dtype: DType,
    pub shape: Shape,
}

/// The module's runtime attributes: what the scheduler will be told in its profile.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SpecRuntime {
    pub execution_class: ExecutionClass,
    /// Whether its output changes the current frame's control (an inline adapter does).
    pub affects_current_frame: bool,
    pub latest_wins: bool,
    /// The most the module may add to the control path (ms, measured through ONNX Runtime).
    pub latency_budget_ms: f64,
    pub parameter_budget: u64,
}

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DesignSpec {
    /// The module's name (its tool name once admitted).
    pub name: String,
    /// The gap it closes: the capability that exists but does not reach the planner.
    pub gap: String,
    /// The registered supervision recipe that trains and judges it.
    pub recipe: String,
    pub attachment_point: String,
    /// The planner tool it attaches to (its weights stay frozen).
    pub host_tool: String,
    /// The module family and size it is built from (the generator's choice), e.g. `gate(64)`.
    pub family: String,
    pub required_inputs: Vec<SpecField>,
    pub optional_inputs: Vec<SpecField>,
    /// The planner-facing field it rewrites: the module reads it and writes its replacement,
    /// which the host then reads instead.
    pub rewrites: String,
    /// The replacement field it writes (same dtype and shape as `rewrites`).
    pub output: SpecField,
    pub runtime: SpecRuntime,
    /// How much worse than the base stack the metrics it does not target may get (relative,
    /// e.g. 0.05 = 5 %) and still be admitted.
    pub margin: f64,
}

impl DesignSpec {
    pub fn check(&self, cx: &mut Checker) {
        for (field, v) in [
            ("name", &self.name),
            ("gap", &self.gap),
            ("recipe", &self.recipe),
            ("attachment_point", &self.attachment_point),
            ("host_tool", &self.host_tool),
            ("family", &self.family),
            ("rewrites", &self.rewrites),
        ] {
            if v.trim().is_empty() {
                cx.error(field, format!("`{field}` must not be empty"));
            }
        }
        if self.required_inputs.is_empty() {
            cx.error("required_inputs", "a module reads at least one field");
        }
        let all: Vec<&str> =
            self.required_inputs.iter().chain(&self.optional_inputs).map(|f| f.field.as_str()).collect();
        cx.no_duplicates("required_inputs", "input field", all.iter().copied());
        if !self.required_inputs.iter().any(|f| f.field == self.rewrites) {
            cx.error(
                "rewrites",
                format!(
                    "the rewritten field `{}` must be one of the required inputs (the module reads what it rewrites)",
                    self.rewrites
                ),
            );
        }
        if self.output.field == self.rewrites || all.contains(&self.output.field.as_str()) {
            cx.error(
                "output.field",
                format!("the output `{}` must be a new field, not one the module reads", self.output.field),
            );
        }
        let r = &self.runtime;
        if !(r.latency_budget_ms.is_finite() && r.latency_budget_ms > 0.0) {
            cx.error("runtime.latency_budget_ms", format!("must be > 0, got {}", r.latency_budget_ms));
        }
        if r.parameter_budget == 0 {
            cx.error("runtime.parameter_budget", "must be > 0");
        }
        if r.affects_current_frame && r.execution_class != ExecutionClass::Inline {
            cx.error("runtime.affects_current_frame", "only an inline module can affect the current frame");
        }
        if !(self.margin.is_finite() && (0.0..1.0).contains(&self.margin)) {
            cx.error("margin", format!("must be in [0, 1), got {}", self.margin));
        }
    }
}
