//! The schedule plan: per tool Reuse | Refresh | Skip, valid for upcoming frames (paper §3.2.1).

use serde::{Deserialize, Serialize};

use crate::diag::Checker;

/// The three modes a plan gives a tool.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ToolMode {
    /// Use the cached output while it is valid.
    Reuse,
    /// Recompute (inline: for this frame; async: for future frames).
    Refresh,
    /// Do not run the tool and do not use its output.
    Skip,
}

/// What a plan asks of one tool.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub enum Action {
    Reuse,
    /// Recompute every `period_frames` frames (1 = every frame), reusing in between.
    Refresh {
        period_frames: u32,
        /// Which frames of the period: with a phase φ the tool is due on the frames whose index
        /// is φ modulo `period_frames` (and on the next frames until it has run, if it could
        /// not run then), so the slow refreshes of different tools can be kept off the same
        /// frame. Without one (the default) it is due `period_frames` frames after its last
        /// refresh, and the scheduler may give it a phase (`Settings::stagger_phases`).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        phase_frames: Option<u32>,
    },
    Skip,
}

impl Action {
    /// A refresh every `period_frames` frames, with no phase of its own.
    pub const fn refresh(period_frames: u32) -> Action {
        Action::Refresh { period_frames, phase_frames: None }
    }

    /// The refresh period, if this is a refresh.
    pub fn period(&self) -> Option<u32> {
        match self {
            Action::Refresh { period_frames, .. } => Some(*period_frames),
            _ => None,
        }
    }

    pub fn mode(&self) -> ToolMode {
        match self {
            Action::Reuse => ToolMode::Reuse,
            Action::Refresh { .. } => ToolMode::Refresh,
            Action::Skip => ToolMode::Skip,
        }
    }
}

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ToolPlan {
    pub tool: String,
    pub action: Action,
}

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SchedulePlan {
    /// Event time (ns) of the frame the plan was asked on.
    pub made_at_ns: u64,
    /// First event time (ns) at which the plan may take effect; always after `made_at_ns`, so a
    /// plan never changes the frame it was asked on.
    pub effective_from_ns: u64,
    /// The FPS requirement the plan was written for, if any.
    #[serde(default)]
    pub fps_requirement: Option<f64>,
    pub tools: Vec<ToolPlan>,
    #[serde(default)]
    pub rationale: Option<String>,
}

impl SchedulePlan {
    pub fn action_of(&self, tool: &str) -> Option<&Action> {
        self.tools.iter().find(|t| t.tool == tool).map(|t| &t.action)
    }

    pub fn check(&self, cx: &mut Checker) {
        if self.effective_from_ns <= self.made_at_ns {
            cx.error(
                "effective_from_ns",
                format!(
                    "a plan takes effect only after the frame it was made on: effective_from_ns {} must be > made_at_ns {}",
                    self.effective_from_ns, self.made_at_ns
                ),
            );
        }
        if let Some(fps) = self.fps_requirement
            && !(fps.is_finite() && fps > 0.0)
        {
            cx.error("fps_requirement", format!("fps_requirement must be > 0, got {fps}"));
        }
        cx.no_duplicates("tools", "tool", self.tools.iter().map(|t| t.tool.as_str()));
        for (i, t) in self.tools.iter().enumerate() {
            match t.action {
                Action::Refresh { period_frames: 0, .. } => cx.error(
                    format!("tools[{i}].action.period_frames"),
                    format!("tool `{}`: period_frames must be ≥ 1", t.tool),
                ),
                Action::Refresh { period_frames, phase_frames: Some(phase) } if phase >= period_frames => cx.error(
                    format!("tools[{i}].action.phase_frames"),
                    format!("tool `{}`: phase_frames {phase} must be < period_frames {period_frames}", t.tool),
                ),
                _ => {}
            }
        }
    }
}
