//! Plan policies behind one interface: what writes schedule plans (the paper's scheduler LLM).
//! Each takes the FPS requirement as its instruction and reads only the profiles (through the
//! graph) and the memory bank's short-term context.

use drivingagent_schemas::profile::{ExecutionClass, Validity};
use drivingagent_schemas::{Action, SchedulePlan, ToolPlan};

use crate::bank::{LongTerm, ShortTerm};
use crate::graph::Graph;

/// What a policy reads when asked for a plan.
pub struct PolicyContext<'a> {
    pub g: &'a Graph,
    pub now_ns: u64,
    pub frame: u64,
    /// The instruction: "require N FPS" (theoretical compute FPS).
    pub fps_requirement: f64,
    /// Event time between two stream frames (ns).
    pub frame_interval_ns: u64,
    pub short: &'a ShortTerm,
    pub long: &'a LongTerm,
}

/// A policy's answer to a request.
#[derive(Debug)]
pub enum Reply {
    Plan(SchedulePlan),
    /// The answer comes later (see [`PlanPolicy::poll`]).
    Pending,
}

/// Counters every policy keeps.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PolicyStats {
    pub calls: u64,
    /// Answers that were not a valid plan and were repaired into one.
    pub repaired: u64,
    /// Answers that could not be used (invalid beyond repair, late, or failed): the last valid
    /// plan was kept.
    pub kept_last: u64,
}

pub trait PlanPolicy {
    fn name(&self) -> &'static str;
    /// Ask for a plan; must not block the control path for long (a slow policy answers
    /// `Pending` and delivers through `poll`).
    fn request(&mut self, cx: &PolicyContext) -> Reply;
    /// A pending answer, if it has arrived.
    fn poll(&mut self) -> Option<Result<SchedulePlan, String>> {
        None
    }
    fn stats(&self) -> PolicyStats;
    /// Count an answer the scheduler rejected (the last valid plan was kept).
    fn rejected(&mut self) {}
    /// A copy with the same state, for forked rollouts (None: this policy cannot be forked).
    fn fork(&self) -> Option<Box<dyn PlanPolicy>>;
}

pub const POLICIES: [&str; 6] = ["all-on", "fixed-rate", "zero-shot", "llm", "oracle", "learned"];

/// The plan policies a run can use (the closed set behind `--policy` and the stack file's
/// `scheduler.policy`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum PolicyKind {
    /// Every tool refreshed every frame (the quality ceiling of the stack, the slowest).
    AllOn,
    /// One budget share per slow tool, blind to validity.
    FixedRate,
    /// The zero-shot scheduler: reads the profiles and short-term memory.
    ZeroShot,
    /// An LLM over an OpenAI-compatible endpoint.
    Llm,
    /// Chooses each window's plan with the ground truth (evaluation only).
    Oracle,
    /// The learned policy (`drivingagent train-policy`), served through ONNX Runtime.
    Learned,
}

impl PolicyKind {
    pub const ALL: [PolicyKind; 6] = [
        PolicyKind::AllOn,
        PolicyKind::FixedRate,
        PolicyKind::ZeroShot,
        PolicyKind::Llm,
        PolicyKind::Oracle,
        PolicyKind::Learned,
    ];

    pub fn name(self) -> &'static str {
        POLICIES[self as usize]
    }

    /// From its name (`zero-shot`); the error lists the names.
    pub fn from_name(name: &str) -> Result<PolicyKind, String> {
        PolicyKind::ALL
            .into_iter()
            .find(|k| k.name() == name)
            .ok_or_else(|| format!("unknown plan policy `{name}` (one of: {})", POLICIES.join(", ")))
    }
}

impl std::fmt::Display for PolicyKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A plan for every tool of the graph, made now and effective from the next instant.
pub fn plan_of(g: &Graph, cx: &PolicyContext, actions: &[Action], rationale: String) -> SchedulePlan {
    SchedulePlan {
        made_at_ns: cx.now_ns,
        effective_from_ns: cx.now_ns + 1,
        fps_requirement: Some(cx.fps_requirement),
        tools: g.tools.iter().zip(actions).map(|(t, a)| ToolPlan { tool: t.name.clone(), action: a.clone() }).collect(),
        rationale: Some(rationale),
    }
}

fn cost(g: &Graph, tools: &[usize]) -> f64 {
    tools.iter().map(|&t| g.tools[t].latency_ms).sum()
}

/// The control family to drive with under a per-frame budget: the first (preferred) whose
/// essential tools fit, else the cheapest.
pub fn choose_family(g: &Graph, budget_ms: f64) -> usize {
    let essential: Vec<f64> = g.control.iter().map(|&c| cost(g, &g.essential(c))).collect();
    essential
        .iter()
        .position(|&e| e <= budget_ms)
        .unwrap_or_else(|| (0..essential.len()).min_by(|&a, &b| essential[a].total_cmp(&essential[b])).unwrap_or(0))
}

/// Every tool refreshed every frame (the paper's manual system, the upper cost): the preferred
/// planner's whole family and every external component; tools that only feed the other
/// planners are skipped (they would not change the control output).
pub struct AllOn;

impl PlanPolicy for AllOn {
    fn name(&self) -> &'static str {
        "all-on"
    }
    fn request(&mut self, cx: &PolicyContext) -> Reply {
        let g = cx.g;
        let keep: Vec<usize> =
            g.families.first().cloned().unwrap_or_default().into_iter().chain(g.externals()).collect();
        let actions: Vec<Action> =
            (0..g.tools.len()).map(|t| if keep.contains(&t) { Action::refresh(1) } else { Action::Skip }).collect();
        Reply::Plan(plan_of(g, cx, &actions, "every tool of the preferred planner, every frame".into()))
    }
    fn stats(&self) -> PolicyStats {
        PolicyStats::default()
    }
    fn fork(&self) -> Option<Box<dyn PlanPolicy>> {
        Some(Box::new(AllOn))
    }
}

/// Slow tools at fixed periods derived from the FPS requirement (DriveVLM-Dual / AsyncDriver
/// style): the planner's essential chain every frame; every other tool of its family and every
/// external gets an equal share of the budget left, so its period is `ceil(latency / share)`
/// (skipped beyond `max_period`, or when what it needs is skipped). Blind to context, validity
/// and which tools belong together.
pub struct FixedRate;

/// Periods from a budget: the essentials of `family` at 1, each other tool at its share.
pub fn fixed_rate_actions(g: &Graph, family: usize, budget_ms: f64, max_period: u32) -> Vec<Action> {
    let control = g.control[family];
    let essential = g.essential(control);
    let slow: Vec<usize> =
        g.families[family].iter().copied().filter(|t| !essential.contains(t)).chain(g.externals()).collect();
    let left = budget_ms - cost(g, &essential);
    let share = if slow.is_empty() { 0.0 } else { left / slow.len() as f64 };
    let mut actions = vec![Action::Skip; g.tools.len()];
    for &t in &essential {
        actions[t] = Action::refresh(1);
    }
    for &t in &g.order {
        if !slow.contains(&t) || share <= 0.0 {
            continue;
        }
        let p = (g.tools[t].latency_ms / share).ceil().max(1.0) as u32;
        if g.fed(t, &actions) && p <= max_period {
            actions[t] = Action::refresh(p);
        }
    }
    actions
}

impl PlanPolicy for FixedRate {
    fn name(&self) -> &'static str {
        "fixed-rate"
    }
    fn request(&mut self, cx: &PolicyContext) -> Reply {
        let budget = 1000.0 / cx.fps_requirement;
        let family = choose_family(cx.g, budget);
        let actions = fixed_rate_actions(cx.g, family, budget, 16);
        Reply::Plan(plan_of(cx.g, cx, &actions, format!("fixed periods for {budget:.1} ms per frame")))
    }
    fn stats(&self) -> PolicyStats {
        PolicyStats::default()
    }
    fn fork(&self) -> Option<Box<dyn PlanPolicy>> {
        Some(Box::new(FixedRate))
    }
}

/// Zero-shot, rule-based: reads only the profiles and short-term memory.
///
/// - The budget is `1000 / required FPS` ms, divided by the measured / charged cost ratio the
///   FPS calculator's feedback keeps (so latency-table estimation errors are corrected).
/// - The preferred planner drives if its essential chain fits the budget, else the next one.
/// - The family's other tools (those the planner can do without) share one period — the
///   planners were trained on perception outputs of one frame, so they are refreshed together —
///   the smallest that fits the budget left, never longer than the shortest validity window of
///   their outputs (an expired output could not be reused).
/// - Context: when the ego is (nearly) stopped and the scene changes no faster than usual, the
///   period doubles; when the ego is fast or the scene changes unusually fast, it halves if the
///   budget still allows.
/// - If even the shortest allowed period does not fit, the most expensive of those tools are
///   skipped until it does.
/// - External tools (they feed no planner yet) run only on the budget left over.
#[derive(Clone, Default)]
pub struct ZeroShot {
    stats: PolicyStats,
}

fn window_frames(g: &Graph, t: usize, interval_ms: f64) -> u32 {
    let tool = &g.tools[t];
    let w = tool
        .outputs
        .iter()
        .map(|&f| match g.fields[f].validity {
            Validity::MaxAgeMs(ms) if interval_ms > 0.0 => (ms / interval_ms).floor().max(1.0) as u32,
            Validity::CurrentFrame => 1,
            _ => u32::MAX,
        })
        .min()
        .unwrap_or(u32::MAX);
    // An async output lands a frame late: it must be refreshed a frame earlier.
    if tool.class == ExecutionClass::Async { w.saturating_sub(1).max(1) } else { w }
}

impl ZeroShot {
    pub fn actions(cx: &PolicyContext) -> Vec<Action> {
        let g = cx.g;
        let s = cx.short;
        // A frame's budget for tools: the requirement's, less what this policy's own decisions
        // cost per frame so far (the paper's latency table charges its scheduler LLM too).
        let budget = 1000.0 / cx.fps_requirement / s.cost_ratio.clamp(0.5, 2.0) - cx.long.policy_ms_per_frame;
        let family = choose_family(g, budget);
        let essential = g.essential(g.control[family]);
        let mut optional: Vec<usize> = g.families[family].iter().copied().filter(|t| !essential.contains(t)).collect();
        let left = budget - cost(g, &essential);
        let interval_ms = cx.frame_interval_ns as f64 / 1e6;
        let calm = s.ego_speed < 0.5 && s.scene_novelty < 0.05;
        let busy = s.ego_speed > 12.0 || s.scene_novelty > 0.15;
        let mut actions: Vec<Action> = vec![Action::Skip; g.tools.len()];
        for &t in &essential {
            actions[t] = Action::refresh(1);
        }
        while !optional.is_empty() && left > 0.0 {
            let c = cost(g, &optional);
            let window = optional.iter().map(|&t| window_frames(g, t, interval_ms)).min().unwrap_or(u32::MAX);
            let mut p = (c / left).ceil().max(1.0) as u32;
            if calm {
                p = p.saturating_mul(2);
            } else if busy && p > 1 && c / p.div_ceil(2) as f64 <= left {
                p = p.div_ceil(2);
            }
            let p = p.min(window);
            if c / p as f64 <= left * 1.001 {
                for &t in &optional {
                    actions[t] = Action::refresh(p);
                }
                break;
            }
            // Does not fit even at the longest allowed period: drop the most expensive.
            let (k, _) = optional
                .iter()
                .enumerate()
                .max_by(|a, b| g.tools[*a.1].latency_ms.total_cmp(&g.tools[*b.1].latency_ms))
                .expect("not empty");
            optional.remove(k);
        }
        for &t in &g.externals() {
            // Only if what it needs runs too.
            if !g.fed(t, &actions) {
                continue;
            }
            let spare = budget - crate::fps::predicted_frame_ms_with_evidence(g, &actions, Some(cx.long));
            if spare > 0.0 {
                // A gated tool costs only when its signal lets it through.
                let cost = g.tools[t].latency_ms * crate::fps::open_rate(g, cx.long, t);
                let p = (cost / spare).ceil().max(1.0) as u32;
                actions[t] = Action::refresh(p);
            }
        }
        actions
    }
}

impl PlanPolicy for ZeroShot {
    fn name(&self) -> &'static str {
        "zero-shot"
    }
    fn request(&mut self, cx: &PolicyContext) -> Reply {
        self.stats.calls += 1;
        let actions = ZeroShot::actions(cx);
        let s = cx.short;
        Reply::Plan(plan_of(
            cx.g,
            cx,
            &actions,
            format!(
                "speed {:.1} m/s, scene novelty {:+.2}, cost ratio {:.2}, measured {:.2} vs predicted {:.2} FPS",
                s.ego_speed, s.scene_novelty, s.cost_ratio, s.measured_fps, s.predicted_fps
            ),
        ))
    }
    fn stats(&self) -> PolicyStats {
        self.stats
    }
    fn rejected(&mut self) {
        self.stats.kept_last += 1;
    }
    fn fork(&self) -> Option<Box<dyn PlanPolicy>> {
        Some(Box::new(self.clone()))
    }
}

/// A policy that always answers the same plan (the oracle's candidates, tests).
#[derive(Clone)]
pub struct Fixed {
    pub actions: Vec<Action>,
    pub label: &'static str,
}

impl PlanPolicy for Fixed {
    fn name(&self) -> &'static str {
        self.label
    }
    fn request(&mut self, cx: &PolicyContext) -> Reply {
        Reply::Plan(plan_of(cx.g, cx, &self.actions, "fixed plan".into()))
    }
    fn stats(&self) -> PolicyStats {
        PolicyStats::default()
    }
    fn fork(&self) -> Option<Box<dyn PlanPolicy>> {
        Some(Box::new(self.clone()))
    }
}
