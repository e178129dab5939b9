//! Step 4 with a model: the LLM generator. It asks a chat model (any OpenAI-compatible
//! endpoint; the transport is a [`Chat`] the caller passes in, so this crate makes no network
//! call of its own) for candidates for one gap, with the gap's fields and shapes, the budgets
//! and the repair signals of earlier rounds in its prompt. The model may choose families and
//! sizes of the built-in typed grammar (`candidates`), and may write modules of its own in the
//! toolchain's model-definition format (`modules`: nodes of `tools/nn` ops, serialised as JSON,
//! reading the two fields by name and writing `out`). Either way the candidate is then
//! verified, trained and gated exactly as the built-in ones are: a module of its own that does
//! not fit is a repair signal, which goes back into the next round's prompt. The answer is
//! asked for under a JSON schema and parsed leniently ([`parse_answer`]: prose or a code fence
//! around the JSON; unknown families, out-of-range sizes and unreadable modules dropped and said
//! so); an answer with nothing usable is a typed error, not a candidate.

use serde_json::{Value, json};

use crate::gap::Gap;
use crate::generate::{
    Candidate, FAMILIES, Family, GenerateError, Generator, LATENCY_BUDGET_MS, PARAMETER_BUDGET, build, build_module,
};
use crate::space::DesignSpace;
use crate::verify::RepairSignal;
use drivingagent_nn::NodeDef;

/// One chat completion: the model's message for a system and a user message, the answer asked
/// for under `schema` (a JSON schema).
pub trait Chat {
    fn complete(&self, system: &str, user: &str, schema: &Value) -> Result<String, String>;
}

pub const SYSTEM: &str = "You are the design agent of an autonomous-driving stack. An external component's output does not \
reach the planner. Propose adapter modules that connect it: each a residual on the planner's feature that starts as the \
identity. Choose families and sizes from the grammar given, within the latency and parameter budgets; when earlier \
candidates failed, use their repair signals. Answer with JSON only.";

/// The most candidates one answer may give (more are dropped, and said so).
pub const MAX_CANDIDATES: usize = 6;
/// The most nodes a module of the model's own may have.
pub const MAX_NODES: usize = 32;

/// The schema the answer is asked for under.
pub fn answer_schema() -> Value {
    json!({
        "type": "object",
        "additionalProperties": false,
        "required": ["candidates", "modules"],
        "properties": {
            "modules": {
                "type": "array",
                "maxItems": MAX_CANDIDATES,
                "items": {
                    "type": "object",
                    "additionalProperties": false,
                    "required": ["name", "nodes", "rationale"],
                    "properties": {
                        "name": {"type": "string"},
                        "nodes": {"type": "array", "maxItems": MAX_NODES, "items": {"type": "object"}},
                        "rationale": {"type": "string"}
                    }
                }
            },
            "candidates": {
                "type": "array",
                "maxItems": MAX_CANDIDATES,
                "items": {
                    "type": "object",
                    "additionalProperties": false,
                    "required": ["family", "size", "rationale"],
                    "properties": {
                        "family": {"type": "string", "enum": FAMILIES.iter().map(|f| f.name).collect::<Vec<_>>()},
                        "size": {"type": "integer", "minimum": 2, "maximum": 256},
                        "rationale": {"type": "string"}
                    }
                }
            }
        }
    })
}

/// The user message: the gap, its fields as the design space has them, the grammar, the
/// budgets and the repair signals so far.
pub fn prompt(space: &DesignSpace, gap: &Gap, round: usize, repairs: &[RepairSignal]) -> Value {
    let field = |n: &str| {
        space.field(n).map_or(
            json!({"field": n}),
            |v| json!({"field": n, "dtype": v.dtype.to_string(), "shape": v.shape.to_string()}),
        )
    };
    json!({
        "round": round,
        "gap": {
            "name": gap.name,
            "capability": gap.capability,
            "recipe": gap.recipe,
            "external": field(&gap.field),
            "external_producer": gap.producer,
            "host": gap.host,
            "rewrites": field(&gap.rewrites),
            "evidence": gap.evidence,
        },
        "grammar": FAMILIES.iter().map(|f| json!({"family": f.name, "what": f.what, "size": f.size_means, "min": f.sizes.0, "max": f.sizes.1})).collect::<Vec<_>>(),
        "budgets": {"latency_ms": LATENCY_BUDGET_MS, "parameters": PARAMETER_BUDGET},
        "modules": {
            "reads": [gap.rewrites, gap.field],
            "writes": {"name": "out", "shape": space.field(&gap.rewrites).map(|v| v.shape.to_string())},
            "node": {"name": "unique node name", "op": "one of ops", "inputs": ["tensor names"], "output": "tensor name"},
            "ops": ["Relu", "Tanh", "Sigmoid", "Add", "Mul", "Max", "MatMul", "Identity", {"Linear": {"in_features": 64, "out_features": 64}}, {"Concat": {"axis": 1}}, {"Flatten": {"axis": 1}}, {"Reshape": {"shape": [0, 4, -1]}}, {"Transpose": {"perm": [0, 2, 1]}}, {"Softmax": {"axis": -1}}, {"LayerNorm": {"features": 64, "epsilon": 1e-5}}, {"Gather": {"axis": 1, "indices": [0]}}],
            "note": "a residual on the feature whose last layer starts near zero keeps the host as it was until trained",
        },
        "repair_signals": repairs.iter().map(|r| json!({"candidate": r.candidate, "what": r.what, "at": r.at, "expected": r.expected, "found": r.found})).collect::<Vec<_>>(),
        "ask": format!("Propose 1 to {MAX_CANDIDATES} candidates as {{\"candidates\": [{{\"family\", \"size\", \"rationale\"}}], \"modules\": [{{\"name\", \"nodes\", \"rationale\"}}]}} (either list may be empty)."),
    })
}

/// An answer read: the families to build, and what was dropped from it (and why).
#[derive(Clone, Debug, PartialEq)]
pub struct ParsedAnswer {
    pub families: Vec<Family>,
    /// Modules of the model's own: (name, nodes).
    pub modules: Vec<(String, Vec<NodeDef>)>,
    pub dropped: Vec<String>,
}

/// Read the model's message. Lenient where the intent is clear (the JSON inside prose or a
/// code fence; a family name in any case); strict on what would build a wrong module (an
/// unknown family, a size outside the grammar's range, a duplicate: dropped and said so). No
/// usable candidate at all is an error naming why.
pub fn parse_answer(content: &str) -> Result<ParsedAnswer, String> {
    let v: Value = match serde_json::from_str(content) {
        Ok(v) => v,
        Err(e) => match (content.find('{'), content.rfind('}')) {
            (Some(a), Some(b)) if a < b => {
                serde_json::from_str(&content[a..=b]).map_err(|_| format!("the answer is not JSON: {e}"))?
            }
            _ => return Err(format!("the answer is not JSON: {e}")),
        },
    };
    let list = v.get("candidates").and_then(Value::as_array);
    let modules = v.get("modules").and_then(Value::as_array);
    if list.is_none() && modules.is_none() {
        return Err("the answer has no `candidates` or `modules` array".into());
    }
    let list = list.map_or(&[][..], Vec::as_slice);
    let mut out = ParsedAnswer { families: Vec::new(), modules: Vec::new(), dropped: Vec::new() };
    for (i, item) in list.iter().enumerate() {
        if out.families.len() == MAX_CANDIDATES {
            out.dropped.push(format!("candidates[{i}..]: more than {MAX_CANDIDATES}"));
            break;
        }
        let name = item.get("family").and_then(Value::as_str).map(str::to_ascii_lowercase);
        let Some(fam) = name.as_deref().and_then(|n| FAMILIES.iter().find(|f| f.name == n)) else {
            out.dropped.push(format!("candidates[{i}]: family {:?} is not in the grammar", item.get("family")));
            continue;
        };
        let size = item.get("size").and_then(Value::as_u64);
        let (lo, hi) = fam.sizes;
        let Some(size) = size.filter(|s| (lo as u64..=hi as u64).contains(s)) else {
            out.dropped.push(format!(
                "candidates[{i}]: {} size {:?} is outside {lo}..={hi}",
                fam.name,
                item.get("size")
            ));
            continue;
        };
        let f = (fam.make)(size as usize);
        if out.families.contains(&f) {
            out.dropped.push(format!("candidates[{i}]: {} again", f.label()));
            continue;
        }
        out.families.push(f);
    }
    for (i, item) in modules.map_or(&[][..], Vec::as_slice).iter().enumerate() {
        if out.modules.len() == MAX_CANDIDATES {
            out.dropped.push(format!("modules[{i}..]: more than {MAX_CANDIDATES}"));
            break;
        }
        // A name fit for files and services: letters, digits and '-', at most 24.
        let raw = item.get("name").and_then(Value::as_str).unwrap_or("");
        let name: String = raw
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() { c.to_ascii_lowercase() } else { '-' })
            .take(24)
            .collect::<String>()
            .trim_matches('-')
            .to_string();
        if name.is_empty() {
            out.dropped.push(format!("modules[{i}]: no usable name ({raw:?})"));
            continue;
        }
        let nodes = match item.get("nodes").map(|n| serde_json::from_value::<Vec<NodeDef>>(n.clone())) {
            Some(Ok(n)) if !n.is_empty() && n.len() <= MAX_NODES => n,
            Some(Ok(n)) => {
                out.dropped.push(format!("modules[{i}] `{name}`: {} nodes (1..={MAX_NODES})", n.len()));
                continue;
            }
            Some(Err(e)) => {
                out.dropped.push(format!("modules[{i}] `{name}`: its nodes are not the model-definition format: {e}"));
                continue;
            }
            None => {
                out.dropped.push(format!("modules[{i}] `{name}`: no `nodes`"));
                continue;
            }
        };
        if out.modules.iter().any(|(n, _)| *n == name) {
            out.dropped.push(format!("modules[{i}]: `{name}` again"));
            continue;
        }
        out.modules.push((name, nodes));
    }
    if out.families.is_empty() && out.modules.is_empty() {
        return Err(format!(
            "the answer has no usable candidate{}",
            if out.dropped.is_empty() { String::new() } else { format!(": {}", out.dropped.join("; ")) }
        ));
    }
    Ok(out)
}

/// The LLM generator (see the module doc).
pub struct LlmGenerator<'c> {
    chat: &'c dyn Chat,
    seed: u64,
    /// The last prompt and answer, for the design log.
    last: Option<(String, String)>,
    /// An answer to use for the next round instead of asking (a resumed run's log).
    replay: Option<String>,
}

impl<'c> LlmGenerator<'c> {
    pub fn new(chat: &'c dyn Chat, seed: u64) -> Self {
        LlmGenerator { chat, seed, last: None, replay: None }
    }
}

impl Generator for LlmGenerator<'_> {
    fn propose(
        &mut self,
        space: &DesignSpace,
        gap: &Gap,
        round: usize,
        repairs: &[RepairSignal],
    ) -> Result<Vec<Candidate>, GenerateError> {
        let user = prompt(space, gap, round, repairs).to_string();
        let answer = match self.replay.take() {
            Some(a) => Ok(a),
            None => self.chat.complete(SYSTEM, &user, &answer_schema()),
        };
        let answer = match answer {
            Ok(a) => a,
            Err(e) => {
                self.last = Some((user, String::new()));
                return Err(GenerateError::Model(e));
            }
        };
        self.last = Some((user, answer.clone()));
        let parsed = parse_answer(&answer).map_err(GenerateError::BadAnswer)?;
        let mut out: Vec<Candidate> = parsed.families.iter().map(|f| build(space, gap, *f, self.seed)).collect();
        for (name, nodes) in parsed.modules {
            out.push(build_module(space, gap, &format!("{}-llm-{name}", gap.short), nodes, self.seed));
        }
        Ok(out)
    }

    fn last_exchange(&self) -> Option<(String, String)> {
        self.last.clone()
    }

    fn replay(&mut self, answer: String) {
        self.replay = Some(answer);
    }
}
