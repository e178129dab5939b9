//! The stack as the scheduler sees it: fields (memory-bank slots) and tools (profiles), in
//! dependency order. Built once from a loaded stack; the control path only indexes into it.

use drivingagent_schemas::profile::{ExecutionClass, Validity};
use drivingagent_schemas::{Action, Dim, LatencyTable, LoadedStack, ToolMode};

use crate::error::{GraphError, SchedError};

#[derive(Clone, Debug)]
pub struct FieldInfo {
    pub name: String,
    /// Dimensions with the batch symbol set to 1.
    pub dims: Vec<u64>,
    pub elements: usize,
    /// The tool producing it (None: a stream field).
    pub producer: Option<usize>,
    pub validity: Validity,
}

#[derive(Clone, Debug)]
pub struct InputBind {
    pub field: usize,
    /// The tensor's name in the model.
    pub tensor: String,
    /// A missing optional input is fed zeros; a missing required one stops the tool.
    pub optional: bool,
}

#[derive(Clone, Debug)]
pub struct ToolInfo {
    pub name: String,
    pub inputs: Vec<InputBind>,
    /// Output fields in the model's output order.
    pub outputs: Vec<usize>,
    pub output_tensors: Vec<String>,
    pub class: ExecutionClass,
    pub latest_wins: bool,
    pub default_mode: ToolMode,
    /// The fixed latency table's value (ms): what theoretical mode charges and what the FPS
    /// calculator predicts from.
    pub latency_ms: f64,
    pub parameter_count: u64,
    /// The profile's activation policy when its signal names a field: (field, threshold) —
    /// the tool is refreshed only while the signal's first value reaches the threshold.
    pub gate: Option<(usize, f32)>,
}

#[derive(Clone, Debug)]
pub struct Graph {
    pub stack: String,
    pub fields: Vec<FieldInfo>,
    pub tools: Vec<ToolInfo>,
    /// Tools in dependency order (every producer before its consumers).
    pub order: Vec<usize>,
    pub stream: Vec<usize>,
    /// Fields that can carry the control output, in order of preference.
    pub control: Vec<usize>,
    /// Per control field, the tools it needs (its upstream closure through every input).
    pub families: Vec<Vec<usize>>,
    pub latency_device: String,
    /// Per field: whether an `UntilInputsChange` output depends on it (its changes are watched).
    pub watched: Vec<bool>,
    /// Per field: whether its values are needed in the scheduler's process (control outputs,
    /// activation signals); kernel mode copies those few values out of shared memory.
    pub local: Vec<bool>,
    /// Per tool: outside every control family ([`Graph::externals`]): its outputs reach no
    /// control output, so a scene start does not make it refresh at once (it keeps its
    /// cadence, [`crate::bank::MemoryBank::clear_cache`]).
    pub external: Vec<bool>,
}

fn dims_of(shape: &drivingagent_schemas::Shape) -> Vec<u64> {
    shape.0.iter().map(|d| if let Dim::Fixed(n) = d { *n } else { 1 }).collect()
}

impl Graph {
    /// Build from a loaded (already checked) stack; `latency` overrides the stack's own table.
    pub fn new(stack: &LoadedStack, latency: Option<&LatencyTable>) -> Result<Graph, SchedError> {
        let table = latency.unwrap_or(&stack.latency.value);
        let bp = &stack.blueprint.value;
        let mut fields: Vec<FieldInfo> = Vec::new();
        let field = |fields: &mut Vec<FieldInfo>, name: &str, dims: Vec<u64>| -> usize {
            if let Some(i) = fields.iter().position(|f| f.name == name) {
                return i;
            }
            let elements = dims.iter().product::<u64>() as usize;
            fields.push(FieldInfo {
                name: name.into(),
                dims,
                elements,
                producer: None,
                validity: Validity::CurrentFrame,
            });
            fields.len() - 1
        };
        let mut stream = Vec::new();
        for s in &bp.stream_fields {
            let cf = bp.cache_field(s).ok_or_else(|| GraphError::StreamFieldWithoutCacheField(s.clone()))?;
            stream.push(field(&mut fields, s, dims_of(&cf.shape)));
        }
        let mut tools = Vec::new();
        let mut gates = Vec::new();
        for (ti, p) in stack.profiles.iter().enumerate() {
            let prof = &p.value;
            let model = prof.model.as_ref().ok_or_else(|| GraphError::NoModel(prof.name.clone()))?;
            let inputs = model
                .inputs
                .iter()
                .map(|t| InputBind {
                    field: field(&mut fields, &t.field, dims_of(&t.shape)),
                    tensor: t.name.clone(),
                    optional: prof.inputs.optional_cache_fields.contains(&t.field),
                })
                .collect();
            let mut outputs = Vec::new();
            for t in &model.outputs {
                let f = field(&mut fields, &t.field, dims_of(&t.shape));
                if let Some(other) = fields[f].producer {
                    return Err(GraphError::WrittenTwice {
                        field: t.field.clone(),
                        first: stack.profiles[other].value.name.clone(),
                        second: prof.name.clone(),
                    }
                    .into());
                }
                fields[f].producer = Some(ti);
                fields[f].validity = prof.validity_of(&t.field);
                outputs.push(f);
            }
            let max = drivingagent_schemas::wire::MAX_TENSORS;
            for (side, count) in [("input", model.inputs.len()), ("output", model.outputs.len())] {
                if count > max {
                    return Err(GraphError::TooManyTensors { tool: prof.name.clone(), side, count, max }.into());
                }
            }
            let latency_ms = table
                .latency_ms(&prof.name)
                .ok_or_else(|| GraphError::NoLatency { device: table.device.clone(), tool: prof.name.clone() })?;
            tools.push(ToolInfo {
                name: prof.name.clone(),
                inputs,
                outputs,
                output_tensors: model.outputs.iter().map(|t| t.name.clone()).collect(),
                class: prof.runtime_contract.execution_class,
                latest_wins: prof.runtime_contract.latest_wins,
                default_mode: prof.activation_policy.default_mode,
                latency_ms,
                parameter_count: prof.model_profile.parameter_count,
                gate: None,
            });
            gates.push((prof.activation_policy.signal.clone(), prof.activation_policy.default_threshold));
        }
        for (t, (signal, threshold)) in tools.iter_mut().zip(gates) {
            if let Some(f) = fields.iter().position(|f| f.name == signal) {
                t.gate = Some((f, threshold as f32));
            }
        }
        for (ti, t) in tools.iter().enumerate() {
            for i in &t.inputs {
                if fields[i.field].producer.is_none() && !stream.contains(&i.field) {
                    return Err(GraphError::NoProducer {
                        input: fields[i.field].name.clone(),
                        tool: tools[ti].name.clone(),
                    }
                    .into());
                }
            }
        }
        // Dependency order (Kahn); a cycle is an error naming its tools.
        let mut order = Vec::new();
        let mut placed = vec![false; tools.len()];
        while order.len() < tools.len() {
            let next = (0..tools.len()).find(|&t| {
                !placed[t]
                    && tools[t].inputs.iter().all(|i| fields[i.field].producer.is_none_or(|p| placed[p] || p == t))
            });
            match next {
                Some(t) => {
                    placed[t] = true;
                    order.push(t);
                }
                None => {
                    let left: Vec<String> =
                        (0..tools.len()).filter(|&t| !placed[t]).map(|t| tools[t].name.clone()).collect();
                    return Err(GraphError::Cycle(left).into());
                }
            }
        }
        if stack.stack.value.scheduler.control_outputs.is_empty() {
            return Err(GraphError::NoControlOutputs(stack.stack.value.name.clone()).into());
        }
        let mut control = Vec::new();
        for c in &stack.stack.value.scheduler.control_outputs {
            let f = fields
                .iter()
                .position(|f| &f.name == c)
                .filter(|&f| fields[f].producer.is_some())
                .ok_or_else(|| GraphError::ControlWithoutProducer(c.clone()))?;
            control.push(f);
        }
        let mut g = Graph {
            stack: stack.stack.value.name.clone(),
            fields,
            tools,
            order,
            stream,
            control,
            families: Vec::new(),
            latency_device: table.device.clone(),
            watched: Vec::new(),
            local: Vec::new(),
            external: Vec::new(),
        };
        g.local = (0..g.fields.len())
            .map(|f| g.control.contains(&f) || g.tools.iter().any(|t| t.gate.is_some_and(|(s, _)| s == f)))
            .collect();
        g.watched = vec![false; g.fields.len()];
        for t in &g.tools {
            if t.outputs.iter().any(|&f| g.fields[f].validity == Validity::UntilInputsChange) {
                for i in &t.inputs {
                    g.watched[i.field] = true;
                }
            }
        }
        g.families = g.control.iter().map(|&c| g.closure(c)).collect();
        g.external = (0..g.tools.len()).map(|t| !g.families.iter().any(|f| f.contains(&t))).collect();
        Ok(g)
    }

    /// How many tools read at least one stream field (the frames service's readers; the same
    /// count as `drivingagent_runtime::worker::stream_readers` from the stack).
    pub fn stream_readers(&self) -> usize {
        (0..self.tools.len()).filter(|&t| self.reads_stream(t)).count()
    }

    /// The bytes of one frame's stream fields (all f32).
    pub fn stream_bytes(&self) -> usize {
        self.stream.iter().map(|&f| self.fields[f].elements * 4).sum()
    }

    /// Whether tool `t` reads at least one stream field.
    pub fn reads_stream(&self, t: usize) -> bool {
        self.tools[t].inputs.iter().any(|i| self.stream.contains(&i.field))
    }

    /// The tools producing tool `t`'s required (non-optional) inputs.
    pub fn required_producers(&self, t: usize) -> impl Iterator<Item = usize> + '_ {
        self.tools[t].inputs.iter().filter(|i| !i.optional).filter_map(|i| self.fields[i.field].producer)
    }

    /// Whether every tool producing a required input of tool `t` runs under `actions` (a plan
    /// must not refresh a tool whose required input comes from a skipped one).
    pub fn fed(&self, t: usize, actions: &[Action]) -> bool {
        self.required_producers(t).all(|p| actions[p] != Action::Skip)
    }

    pub fn tool(&self, name: &str) -> Option<usize> {
        self.tools.iter().position(|t| t.name == name)
    }

    pub fn field(&self, name: &str) -> Option<usize> {
        self.fields.iter().position(|f| f.name == name)
    }

    /// The tools a field needs, producers first.
    pub fn closure(&self, field: usize) -> Vec<usize> {
        let mut need = vec![false; self.tools.len()];
        let mut stack = vec![field];
        while let Some(f) = stack.pop() {
            if let Some(p) = self.fields[f].producer
                && !need[p]
            {
                need[p] = true;
                stack.extend(self.tools[p].inputs.iter().map(|i| i.field));
            }
        }
        self.order.iter().copied().filter(|&t| need[t]).collect()
    }

    /// Tools of a family that its control output cannot do without (reached through required
    /// inputs only).
    pub fn essential(&self, control: usize) -> Vec<usize> {
        let mut need = vec![false; self.tools.len()];
        let mut stack = vec![control];
        while let Some(f) = stack.pop() {
            if let Some(p) = self.fields[f].producer
                && !need[p]
            {
                need[p] = true;
                stack.extend(self.tools[p].inputs.iter().filter(|i| !i.optional).map(|i| i.field));
            }
        }
        self.order.iter().copied().filter(|&t| need[t]).collect()
    }

    /// Tools outside every control family (external components: they feed no planner yet).
    pub fn externals(&self) -> Vec<usize> {
        self.order.iter().copied().filter(|&t| self.external[t]).collect()
    }
}
