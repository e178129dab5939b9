//! Schedule plans resolved against the stack (the FPS calculator is [`crate::fps`]).

use drivingagent_schemas::diag::Diagnostics;
use drivingagent_schemas::{Action, SchedulePlan, ToolMode};

use crate::error::{PlanError, PlanProblem};
use crate::graph::Graph;

/// Whether a tool refreshed every `period` frames is due on the scheduler's frame count `step`
/// ([`crate::exec::Now::step`]: frames counted across scenes), given the step it last
/// refreshed on (or now, if it never ran in this scene). Without a phase: `period` frames after
/// its last refresh. With a phase φ: on the first step that is φ modulo `period` and more
/// than half a period after its last refresh — that is `period` frames after it when the last
/// refresh was on the phase, so a tool moved to a new phase gets there within one refresh,
/// at most half a period early or late, instead of refreshing at once — and on every frame
/// after that until it has run (a refresh that could not run then is not dropped).
pub fn refresh_due(period: u32, phase: Option<u32>, last: Option<u64>, step: u64) -> bool {
    let Some(last) = last else { return true };
    let p = u64::from(period.max(1));
    match phase {
        None => step.saturating_sub(last) >= p,
        Some(phase) => {
            let earliest = last + p / 2 + 1;
            let target = earliest + (u64::from(phase) % p + p - earliest % p) % p;
            step >= target
        }
    }
}

/// A plan checked against the stack: one action per tool, by tool index.
#[derive(Clone, Debug, PartialEq)]
pub struct ResolvedPlan {
    pub actions: Vec<Action>,
    pub made_at_ns: u64,
    pub effective_from_ns: u64,
    pub fps_requirement: Option<f64>,
    /// Which policy wrote it.
    pub source: &'static str,
    pub rationale: Option<String>,
}

impl ResolvedPlan {
    /// Every tool in its profile's default mode (the plan before any policy has spoken).
    pub fn defaults(g: &Graph) -> ResolvedPlan {
        ResolvedPlan {
            actions: g
                .tools
                .iter()
                .map(|t| match t.default_mode {
                    ToolMode::Refresh => Action::refresh(1),
                    ToolMode::Reuse => Action::Reuse,
                    ToolMode::Skip => Action::Skip,
                })
                .collect(),
            made_at_ns: 0,
            effective_from_ns: 0,
            fps_requirement: None,
            source: "profile defaults",
            rationale: None,
        }
    }

    /// Check a policy's plan against the stack. Tools it does not name keep their profile's
    /// default mode. Every reason it is invalid is returned, named.
    pub fn resolve(g: &Graph, plan: &SchedulePlan, source: &'static str) -> Result<ResolvedPlan, PlanError> {
        let mut problems = Vec::new();
        let mut found = Diagnostics::default();
        let loaded = drivingagent_schemas::Loaded {
            value: plan.clone(),
            path: std::path::PathBuf::from(format!("<plan from {source}>")),
            map: Default::default(),
        };
        plan.check(&mut loaded.checker(&mut found));
        problems.extend(found.iter().map(|d| PlanProblem::Schema(d.message.clone())));
        let mut out = ResolvedPlan::defaults(g);
        out.made_at_ns = plan.made_at_ns;
        out.effective_from_ns = plan.effective_from_ns;
        out.fps_requirement = plan.fps_requirement;
        out.source = source;
        out.rationale = plan.rationale.clone();
        for tp in &plan.tools {
            match g.tool(&tp.tool) {
                Some(t) => out.actions[t] = tp.action.clone(),
                None => problems.push(PlanProblem::UnknownTool {
                    tool: tp.tool.clone(),
                    known: g.tools.iter().map(|t| t.name.as_str()).collect::<Vec<_>>().join(", "),
                }),
            }
        }
        for &t in &g.order {
            if out.actions[t] == Action::Skip {
                continue;
            }
            for i in g.tools[t].inputs.iter().filter(|i| !i.optional) {
                if let Some(p) = g.fields[i.field].producer
                    && out.actions[p] == Action::Skip
                {
                    problems.push(PlanProblem::SkippedRequiredInput {
                        tool: g.tools[t].name.clone(),
                        input: g.fields[i.field].name.clone(),
                        producer: g.tools[p].name.clone(),
                    });
                }
            }
        }
        let drivable = g.control.iter().any(|&c| g.essential(c).iter().all(|&t| out.actions[t] != Action::Skip));
        if !drivable {
            problems.push(PlanProblem::NoControlOutput {
                fields: g.control.iter().map(|&c| g.fields[c].name.as_str()).collect::<Vec<_>>().join(", "),
            });
        }
        if problems.is_empty() { Ok(out) } else { Err(PlanError(problems)) }
    }

    /// As a schema plan (for logs, prompts and the LLM's examples).
    pub fn to_plan(&self, g: &Graph) -> SchedulePlan {
        SchedulePlan {
            made_at_ns: self.made_at_ns,
            effective_from_ns: self.effective_from_ns,
            fps_requirement: self.fps_requirement,
            tools: g
                .tools
                .iter()
                .zip(&self.actions)
                .map(|(t, a)| drivingagent_schemas::ToolPlan { tool: t.name.clone(), action: a.clone() })
                .collect(),
            rationale: self.rationale.clone(),
        }
    }

    /// A short fixed-format summary, e.g. `R1 R2 U S`.
    pub fn code(&self, out: &mut String) {
        use std::fmt::Write;
        for (i, a) in self.actions.iter().enumerate() {
            if i > 0 {
                out.push(' ');
            }
            let _ = match a {
                Action::Refresh { period_frames, phase_frames: None } => write!(out, "R{period_frames}"),
                Action::Refresh { period_frames, phase_frames: Some(phase) } => write!(out, "R{period_frames}@{phase}"),
                Action::Reuse => write!(out, "U"),
                Action::Skip => write!(out, "S"),
            };
        }
    }
}
