//! Read what an ONNX file declares, without running it.

use std::path::Path;

use drivingagent_schemas::{DType, Dim, ModelInspector, ModelSignature, ModelTensor, Shape};
use onnx_rs::ast::{DataType, Dimension, ValueInfo};

use crate::NnError;

fn dtype_of(d: DataType) -> Option<DType> {
    Some(match d {
        DataType::Float => DType::F32,
        DataType::Double => DType::F64,
        DataType::Float16 => DType::F16,
        DataType::Int64 => DType::I64,
        DataType::Int32 => DType::I32,
        DataType::Int8 => DType::I8,
        DataType::Uint8 => DType::U8,
        DataType::Bool => DType::Bool,
        _ => return None,
    })
}

pub(crate) fn tensor_of(v: &ValueInfo) -> ModelTensor {
    let shape = v
        .tensor_shape()
        .map(|s| {
            Shape(
                s.dim
                    .iter()
                    .map(|d| match d.value {
                        Dimension::Value(n) if n > 0 => Dim::Fixed(n as u64),
                        Dimension::Param(p) if !p.is_empty() => Dim::Symbol(p.to_string()),
                        _ => Dim::Symbol("?".into()),
                    })
                    .collect(),
            )
        })
        .unwrap_or_default();
    ModelTensor { name: v.name.to_string(), dtype: v.tensor_elem_type().and_then(dtype_of), shape }
}

/// Inputs (excluding initializers), outputs and trainable parameter count (elements of
/// floating-point initializers) of an ONNX model held in memory.
pub fn inspect_bytes(bytes: &[u8]) -> Result<ModelSignature, String> {
    let model = onnx_rs::parse(bytes).map_err(|e| format!("not a valid ONNX model: {e}"))?;
    let graph = model.graph.as_ref().ok_or("the ONNX model has no graph")?;
    let parameter_count: u64 = graph
        .initializer
        .iter()
        .filter(|t| {
            matches!(t.data_type(), DataType::Float | DataType::Float16 | DataType::Double | DataType::Bfloat16)
        })
        .map(|t| t.dims().iter().product::<i64>().max(0) as u64)
        .sum();
    Ok(ModelSignature {
        inputs: graph.non_init_inputs().into_iter().map(tensor_of).collect(),
        outputs: graph.output.iter().map(tensor_of).collect(),
        parameter_count: Some(parameter_count),
    })
}

pub fn inspect_file(path: &Path) -> Result<ModelSignature, NnError> {
    let read_err = |message: String| NnError::Read { path: path.display().to_string(), message };
    let bytes = std::fs::read(path).map_err(|e| read_err(e.to_string()))?;
    inspect_bytes(&bytes).map_err(read_err)
}

/// [`ModelInspector`] over ONNX files, for `drivingagent validate`.
pub struct OnnxInspector;

impl ModelInspector for OnnxInspector {
    fn signature(&self, model: &Path) -> Result<ModelSignature, String> {
        let bytes = std::fs::read(model).map_err(|e| format!("cannot read: {e}"))?;
        inspect_bytes(&bytes)
    }
}
