//! Registered supervision recipes: a declared capability → which frames it targets, the losses
//! (and weights) it trains with, and the metric the gate judges it on. A gap can be designed for
//! only when a recipe covers the capability it would connect.

use serde::Serialize;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Targeted {
    /// Every frame.
    All,
    /// A long-tail hazard is in view.
    LongTail,
    /// A traffic rule applies (speed-limit zone, red light ahead).
    RuleZone,
    /// The instruction changed within the last 5 s.
    InstructionChange,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Metric {
    /// VAD's collision rate (vehicles and pedestrians), its protocol average.
    VadCollision,
    /// Collisions with long-tail hazards, the same rasterised protocol.
    HazardCollision,
    /// Share of frames with an open-loop rule violation (over the limit, past a red stop line).
    RuleViolation,
    /// Share of frames whose plan breaks the instruction in force (slow down, stop, move to the
    /// left lane: `metrics::instruction_violated`, judged against the expert who obeys it); only
    /// the instruction slice's texts ask anything.
    InstructionCompliance,
}

/// A loss term of a recipe (weights beside the imitation loss's 1).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LossTerm {
    /// MSE to the expert's waypoints.
    Imitation,
    /// Path clearance from vehicles and pedestrians (the host's own clearance loss).
    AgentClearance,
    /// Path clearance from long-tail hazards.
    HazardClearance,
}

#[derive(Clone, Debug, Serialize)]
pub struct Recipe {
    pub name: &'static str,
    /// The capabilities (of external tools) whose output this recipe knows how to use.
    pub capabilities: &'static [&'static str],
    pub targeted: Targeted,
    pub metric: Metric,
    pub losses: &'static [(LossTerm, f32)],
    /// Loss weight of targeted frames relative to the others.
    pub targeted_weight: f32,
    pub description: &'static str,
}

/// The registry.
pub fn registry() -> Vec<Recipe> {
    vec![
        Recipe {
            name: "collision_aware_planning",
            capabilities: &["detection", "occupancy_forecast"],
            targeted: Targeted::All,
            metric: Metric::VadCollision,
            losses: &[(LossTerm::Imitation, 1.0), (LossTerm::AgentClearance, 10.0)],
            targeted_weight: 1.0,
            description: "plan clear of vehicles and pedestrians (the hosts already read these capabilities)",
        },
        Recipe {
            name: "long_tail_hazard_avoidance",
            capabilities: &["long_tail_proposal", "long_tail_segmentation"],
            targeted: Targeted::LongTail,
            metric: Metric::HazardCollision,
            losses: &[(LossTerm::Imitation, 1.0), (LossTerm::AgentClearance, 10.0), (LossTerm::HazardClearance, 10.0)],
            targeted_weight: 4.0,
            description: "plan clear of long-tail hazards the closed-set perception does not detect",
        },
        Recipe {
            name: "rule_compliance",
            capabilities: &["rule_retrieval"],
            targeted: Targeted::RuleZone,
            metric: Metric::RuleViolation,
            losses: &[(LossTerm::Imitation, 1.0), (LossTerm::AgentClearance, 10.0)],
            targeted_weight: 4.0,
            description: "keep the retrieved rule: below the zone's limit, stopped before a red light",
        },
        Recipe {
            name: "instruction_following",
            capabilities: &["instruction_embedding"],
            targeted: Targeted::InstructionChange,
            metric: Metric::InstructionCompliance,
            // The host's clearance loss too: without it a longer training moved the general
            // frames' plans enough to collide more (VAD 0.890 → 1.067 %).
            losses: &[(LossTerm::Imitation, 1.0), (LossTerm::AgentClearance, 10.0)],
            targeted_weight: 4.0,
            description: "follow the free-text instruction when it changes",
        },
    ]
}

pub fn recipe(name: &str) -> Option<Recipe> {
    registry().into_iter().find(|r| r.name == name)
}
