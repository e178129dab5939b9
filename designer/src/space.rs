//! Step 1, architecture comprehension: a stack's blueprint, its profiles and its ONNX models'
//! real I/O read into a finite, typed design space — attachment points, cache fields (dtype,
//! shape, producer, validity, whether they reach a control output) and the tools with their
//! capabilities. Everything later steps may propose is drawn from here; the verifier checks
//! against it.

use std::path::{Path, PathBuf};

use drivingagent_nn::OnnxInspector;
use drivingagent_schemas::{
    DType, ExecutionClass, LoadedStack, ModelSignature, ProfileKind, Shape, Validity, load_stack,
};
use serde::Serialize;

use crate::DesignError;

#[derive(Clone, Debug, Serialize)]
pub struct FieldView {
    pub name: String,
    pub dtype: DType,
    pub shape: Shape,
    /// The tool writing it (None: the sensor stream).
    pub producer: Option<String>,
    /// Written by an external component.
    pub external: bool,
    /// Whether some control output depends on it (through any tool's inputs).
    pub reaches_control: bool,
    #[serde(skip)]
    pub validity: Validity,
}

#[derive(Clone, Debug, Serialize)]
pub struct ToolView {
    pub name: String,
    #[serde(skip)]
    pub kind: ProfileKind,
    pub capabilities: Vec<String>,
    pub hook_point: String,
    #[serde(skip)]
    pub execution: ExecutionClass,
    pub model_path: PathBuf,
    /// (model tensor, cache field), in the model's input order.
    pub inputs: Vec<(String, String)>,
    pub outputs: Vec<(String, String)>,
    pub optional: Vec<String>,
    /// What the ONNX file itself declares (not what the profile says).
    #[serde(skip)]
    pub signature: ModelSignature,
    /// Index into the loaded stack's profiles.
    #[serde(skip)]
    pub index: usize,
}

#[derive(Clone, Debug, Serialize)]
pub struct AttachView {
    pub name: String,
    pub readable: Vec<String>,
    pub writable: Vec<String>,
}

#[derive(Clone, Debug)]
pub struct DesignSpace {
    pub stack_path: PathBuf,
    pub stack: LoadedStack,
    pub fields: Vec<FieldView>,
    pub tools: Vec<ToolView>,
    pub attachment_points: Vec<AttachView>,
    pub control: Vec<String>,
    pub stream: Vec<String>,
}

impl DesignSpace {
    /// Load and check the stack (every profile against its ONNX file), then build the space.
    pub fn read(path: &Path) -> Result<DesignSpace, DesignError> {
        let stack = load_stack(path, Some(&OnnxInspector)).map_err(|d| DesignError::Stack(d.to_string()))?;
        let bp = &stack.blueprint.value;
        let mut tools = Vec::new();
        for (i, p) in stack.profiles.iter().enumerate() {
            let prof = &p.value;
            let model = prof
                .model
                .as_ref()
                .ok_or_else(|| DesignError::Stack(format!("tool `{}` names no model", prof.name)))?;
            let model_path = stack.model_path(i).expect("a model binding");
            let signature =
                drivingagent_nn::inspect_file(&model_path).map_err(|e| DesignError::Stack(e.to_string()))?;
            tools.push(ToolView {
                name: prof.name.clone(),
                kind: prof.kind,
                capabilities: prof.capabilities.clone(),
                hook_point: prof.hook_point.clone(),
                execution: prof.runtime_contract.execution_class,
                model_path,
                inputs: model.inputs.iter().map(|t| (t.name.clone(), t.field.clone())).collect(),
                outputs: model.outputs.iter().map(|t| (t.name.clone(), t.field.clone())).collect(),
                optional: prof.inputs.optional_cache_fields.clone(),
                signature,
                index: i,
            });
        }
        let control = stack.stack.value.scheduler.control_outputs.clone();
        let mut fields: Vec<FieldView> = bp
            .cache_fields
            .iter()
            .map(|c| {
                let producer = tools.iter().find(|t| t.outputs.iter().any(|o| o.1 == c.name));
                FieldView {
                    name: c.name.clone(),
                    dtype: c.dtype,
                    shape: c.shape.clone(),
                    producer: producer.map(|t| t.name.clone()),
                    external: producer.is_some_and(|t| t.kind == ProfileKind::ExternalProfile),
                    reaches_control: false,
                    validity: producer
                        .map(|t| stack.profiles[t.index].value.validity_of(&c.name))
                        .unwrap_or(Validity::CurrentFrame),
                }
            })
            .collect();
        // Upstream closure of the control outputs.
        let mut frontier: Vec<String> = control.clone();
        while let Some(f) = frontier.pop() {
            let Some(fv) = fields.iter_mut().find(|x| x.name == f) else { continue };
            if fv.reaches_control {
                continue;
            }
            fv.reaches_control = true;
            if let Some(t) = tools.iter().find(|t| t.outputs.iter().any(|o| o.1 == f)) {
                frontier.extend(t.inputs.iter().map(|i| i.1.clone()));
            }
        }
        Ok(DesignSpace {
            stack_path: path.to_path_buf(),
            fields,
            attachment_points: bp
                .attachment_points
                .iter()
                .map(|a| AttachView {
                    name: a.name.clone(),
                    readable: a.readable.clone(),
                    writable: a.writable.clone(),
                })
                .collect(),
            control,
            stream: bp.stream_fields.clone(),
            tools,
            stack,
        })
    }

    pub fn field(&self, name: &str) -> Option<&FieldView> {
        self.fields.iter().find(|f| f.name == name)
    }

    pub fn tool(&self, name: &str) -> Option<&ToolView> {
        self.tools.iter().find(|t| t.name == name)
    }

    pub fn attachment(&self, name: &str) -> Option<&AttachView> {
        self.attachment_points.iter().find(|a| a.name == name)
    }

    /// The tool that writes a control output and reads `field` (the host an adapter rewriting
    /// `field` attaches to).
    pub fn host_reading(&self, field: &str) -> Option<&ToolView> {
        self.tools
            .iter()
            .find(|t| t.outputs.iter().any(|o| self.control.contains(&o.1)) && t.inputs.iter().any(|i| i.1 == field))
    }

    /// A one-line summary per attachment point and external field, for the design log.
    pub fn summary(&self) -> serde_json::Value {
        serde_json::json!({
            "stack": self.stack_path.display().to_string(),
            "attachment_points": self.attachment_points,
            "fields": self.fields,
            "tools": self.tools,
            "control_outputs": self.control,
        })
    }
}

/// The per-sample dimensions of a shape (the leading batch symbol dropped).
pub fn sample_dims(shape: &Shape) -> Vec<usize> {
    shape.0.iter().skip(1).map(|d| if let drivingagent_schemas::Dim::Fixed(n) = d { *n as usize } else { 1 }).collect()
}
