//! Step 2, gap selection: capabilities that exist in the stack (an external tool computes them)
//! but reach no control output, matched to a supervision recipe and ranked by runtime evidence
//! — how often the base stack fails on the frames the recipe targets — and by the design
//! history (each earlier rejection on a gap halves its score).

use serde::Serialize;

use crate::eval::{Data, FrameCtx, FrameMetrics};
use crate::recipe::{Metric, Recipe, Targeted};
use crate::space::DesignSpace;

#[derive(Clone, Debug, Serialize)]
pub struct Gap {
    /// `<external field> -> <host>`.
    pub name: String,
    /// A short tag for candidate names (the capability's initials).
    pub short: String,
    pub field: String,
    pub producer: String,
    pub capability: String,
    pub recipe: String,
    pub host: String,
    /// The host's planner-facing field an adapter rewrites.
    pub rewrites: String,
    pub targeted_frames: usize,
    pub base_failures: f64,
    pub base_failure_rate: f64,
    pub measurable: bool,
    pub rejections_before: usize,
    pub score: f64,
    pub evidence: String,
}

pub fn targeted(t: Targeted, c: &FrameCtx) -> bool {
    match t {
        Targeted::All => true,
        Targeted::LongTail => c.hazard_visible,
        Targeted::RuleZone => c.rules.applies(),
        Targeted::InstructionChange => c.instruction_changed,
    }
}

/// A frame's value of a recipe's metric (None: the world cannot measure it).
pub fn metric_value(m: Metric, f: &FrameMetrics) -> Option<f64> {
    match m {
        Metric::VadCollision => Some(f.collision),
        Metric::HazardCollision => Some(f.hazard_collision),
        Metric::RuleViolation => Some(f.rule_violation),
        Metric::InstructionCompliance => Some(f.instruction_violation),
    }
}

fn initials(s: &str) -> String {
    s.split('_').filter_map(|w| w.chars().next()).collect()
}

/// The host of the first control output and the feature it reads that an adapter may rewrite
/// (the scene encoder's output, else the first writable input).
fn host_and_feature(space: &DesignSpace) -> Option<(String, String)> {
    let first = space.control.first()?;
    let host = space.tools.iter().find(|t| t.outputs.iter().any(|o| &o.1 == first))?;
    let writable: Vec<&String> =
        space.attachment(&host.hook_point).map(|a| a.writable.iter().collect()).unwrap_or_default();
    let reads: Vec<&str> =
        host.inputs.iter().map(|i| i.1.as_str()).filter(|f| writable.iter().any(|w| w == f)).collect();
    let feature = reads
        .iter()
        .find(|f| {
            space
                .tools
                .iter()
                .any(|t| t.capabilities.iter().any(|c| c == "scene_encoding") && t.outputs.iter().any(|o| o.1 == **f))
        })
        .or(reads.first())?;
    Some((host.name.clone(), feature.to_string()))
}

/// Every gap of the space a registered recipe covers, without evidence yet.
pub fn find(space: &DesignSpace, recipes: &[Recipe]) -> Vec<Gap> {
    let Some((host, rewrites)) = host_and_feature(space) else { return Vec::new() };
    let mut gaps = Vec::new();
    for f in space.fields.iter().filter(|f| f.external && !f.reaches_control) {
        let producer = space.tool(f.producer.as_deref().unwrap_or_default()).expect("an external field has a producer");
        for cap in &producer.capabilities {
            if let Some(r) = recipes.iter().find(|r| r.capabilities.contains(&cap.as_str())) {
                gaps.push(Gap {
                    name: format!("{} -> {host}", f.name),
                    short: initials(cap),
                    field: f.name.clone(),
                    producer: producer.name.clone(),
                    capability: cap.clone(),
                    recipe: r.name.to_string(),
                    host: host.clone(),
                    rewrites: rewrites.clone(),
                    targeted_frames: 0,
                    base_failures: 0.0,
                    base_failure_rate: 0.0,
                    measurable: false,
                    rejections_before: 0,
                    score: 0.0,
                    evidence: String::new(),
                });
            }
        }
    }
    gaps
}

/// Attach evidence from the base stack's per-frame metrics on `val` and the history, and sort
/// best first.
pub fn rank(gaps: &mut [Gap], val: &Data, base: &[FrameMetrics], rejections: &dyn Fn(&str) -> usize) {
    for g in gaps.iter_mut() {
        let r = crate::recipe::recipe(&g.recipe).expect("gaps name registered recipes");
        let idx: Vec<usize> = (0..val.len()).filter(|&i| targeted(r.targeted, &val.ctx[i])).collect();
        g.targeted_frames = idx.len();
        let values: Option<Vec<f64>> = idx.iter().map(|&i| metric_value(r.metric, &base[i])).collect();
        g.rejections_before = rejections(&g.name);
        match values {
            None => {
                g.measurable = false;
                g.evidence = format!("{} targeted frames, but the world cannot measure `{:?}`", idx.len(), r.metric);
            }
            Some(v) => {
                g.base_failures = v.iter().sum();
                g.base_failure_rate = if v.is_empty() { 0.0 } else { g.base_failures / v.len() as f64 };
                g.measurable = !v.is_empty() && g.base_failures > 0.0;
                g.score = g.base_failures * 0.5f64.powi(g.rejections_before as i32);
                g.evidence = format!(
                    "base stack on {} targeted val frames: {:?} {:.2} % ({:.1} failing frame-equivalents); {} earlier rejection(s)",
                    idx.len(),
                    r.metric,
                    g.base_failure_rate * 100.0,
                    g.base_failures,
                    g.rejections_before
                );
            }
        }
    }
    gaps.sort_by(|a, b| b.measurable.cmp(&a.measurable).then(b.score.total_cmp(&a.score)).then(a.name.cmp(&b.name)));
}
