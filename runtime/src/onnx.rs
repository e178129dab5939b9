//! Finding and loading ONNX Runtime, and running a model in-process.
//!
//! ONNX Runtime is loaded at run time (`ort`'s `load-dynamic`) from the shared library that
//! `runtime/provision-ort.sh` unpacks from the pinned PyPI wheel. Without the library, `ort`
//! would panic on first use; here the lookup comes first and fails with the command that fixes it.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use drivingagent_schemas::wire::MAX_TENSORS;
use drivingagent_schemas::{DType, Dim, ModelInspector, ModelSignature, ModelTensor, Shape};
use ort::environment::Environment;

use crate::direct::{DirectInput, DirectOutputs, DirectRun};
use ort::session::Session;
use ort::session::SessionInputValue;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::{TensorElementType, TensorRef, ValueType};

/// The ONNX Runtime version the provisioning script installs by default.
pub const ORT_VERSION: &str = "1.32.0";
/// The command that provisions it.
pub const PROVISION_COMMAND: &str = "runtime/provision-ort.sh";

#[derive(Debug, Clone, thiserror::Error)]
pub enum OrtError {
    #[error(
        "ONNX Runtime shared library not found (looked at: {looked}); run `{PROVISION_COMMAND}` from the repository root, or set ORT_DYLIB_PATH to a libonnxruntime.so"
    )]
    NotProvisioned { looked: String },
    #[error(
        "ORT_DYLIB_PATH is set to `{0}`, but no file is there; unset it or point it at a libonnxruntime.so (or run `{PROVISION_COMMAND}`)"
    )]
    BadEnvPath(String),
    #[error("cannot load ONNX Runtime from `{path}`: {message}")]
    Load { path: String, message: String },
    #[error("model `{path}`: {message}")]
    Model { path: String, message: String },
    #[error("running model `{model}`: {message}")]
    Run { model: String, message: String },
}

fn relative_library() -> PathBuf {
    Path::new(".cache/onnxruntime").join(ORT_VERSION).join("libonnxruntime.so")
}

/// Where the library is looked for, in order: `ORT_DYLIB_PATH`; `.cache/onnxruntime/<version>/`
/// under `DRIVINGAGENT_ROOT`, under each ancestor of the running executable (a `target/`
/// build inside a checkout) and of the current directory; then the checkout this crate was
/// built from.
pub fn find_library() -> Result<PathBuf, OrtError> {
    let mut roots: Vec<PathBuf> = Vec::new();
    if let Some(r) = std::env::var_os("DRIVINGAGENT_ROOT") {
        roots.push(r.into());
    }
    for start in [std::env::current_exe().ok(), std::env::current_dir().ok()].into_iter().flatten() {
        roots.extend(start.ancestors().map(Path::to_path_buf));
    }
    roots.push(Path::new(env!("CARGO_MANIFEST_DIR")).join(".."));
    find_library_in(std::env::var_os("ORT_DYLIB_PATH").map(PathBuf::from), &roots)
}

/// The lookup itself: an explicit path wins (and must exist), else the first root holding
/// `.cache/onnxruntime/<version>/libonnxruntime.so`.
pub fn find_library_in(explicit: Option<PathBuf>, roots: &[PathBuf]) -> Result<PathBuf, OrtError> {
    if let Some(p) = explicit {
        return if p.is_file() { Ok(p) } else { Err(OrtError::BadEnvPath(p.display().to_string())) };
    }
    let mut looked = Vec::new();
    for root in roots {
        let candidate = root.join(relative_library());
        if candidate.is_file() {
            return Ok(candidate);
        }
        if looked.len() < 3 {
            looked.push(candidate.display().to_string());
        }
    }
    if roots.len() > looked.len() {
        looked.push("…".into());
    }
    Err(OrtError::NotProvisioned { looked: looked.join(", ") })
}

static ENVIRONMENT: OnceLock<Result<Environment, OrtError>> = OnceLock::new();

/// ONNX Runtime's own switch for its telemetry, read once when the library starts.
///
/// The PyPI wheel (1.29 on; 1.32 here) ships 1DS telemetry on Linux, on by default: every
/// process that loads the library starts an uploader thread that resolves and posts to
/// `mobile.events.data.microsoft.com` every few tens of seconds (each try a burst of three
/// threads and two sockets, seen in the soak as a worker's thread count jumping by 3 for one
/// sample), queues its events in an SQLite file under `~/.cache/Microsoft/DeveloperTools/
/// .onnxruntime/` that every process of a stack writes, and keeps a device id there. The C
/// API's `DisableTelemetryEvents` (`ort`'s `with_telemetry(false)`) only drops events; the
/// uploader, the file and the id stay. Only this variable, set before the library is loaded,
/// turns all of it off.
pub const TELEMETRY_SWITCH: &str = "ORT_DISABLE_TELEMETRY";

/// Keep ONNX Runtime's telemetry off in this process and the processes it starts: sets
/// [`TELEMETRY_SWITCH`] to `1` unless the user set it (any value stands: `0` lets telemetry
/// run). Returns whether telemetry stays off. [`environment`] calls it before it loads the
/// library; the binaries call it first thing in `main`, while they are one thread.
pub fn keep_telemetry_off() -> bool {
    match std::env::var_os(TELEMETRY_SWITCH) {
        // SAFETY: `set_var` is unsound only against a concurrent read of the environment
        // outside Rust's own lock. The binaries call this before they start a thread;
        // [`environment`] calls it once (under its `OnceLock`) before ONNX Runtime, the only
        // C library here that reads the environment on its own threads, is loaded.
        None => unsafe {
            std::env::set_var(TELEMETRY_SWITCH, "1");
            true
        },
        Some(v) => v == "1",
    }
}

/// The process-wide ONNX Runtime environment, loading the library on first use (with its
/// telemetry off: [`keep_telemetry_off`]).
pub fn environment() -> Result<&'static Environment, OrtError> {
    ENVIRONMENT
        .get_or_init(|| {
            let quiet = keep_telemetry_off();
            let path = find_library()?;
            let load = |message: String| OrtError::Load { path: path.display().to_string(), message };
            ort::init_from(&path)
                .map_err(|e| load(e.to_string()))?
                .with_name("drivingagent")
                .with_telemetry(!quiet)
                .build()
                .map_err(|e| load(e.to_string()))
        })
        .as_ref()
        .map_err(Clone::clone)
}

/// The version of the loaded library, from its file name (`libonnxruntime.so.1.32.0`, after
/// following links), or its build-info string where the name carries no version.
pub fn loaded_version() -> Result<String, OrtError> {
    environment()?;
    let path = find_library()?;
    let real = std::fs::canonicalize(&path).unwrap_or(path);
    let name = real.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    Ok(match name.strip_prefix("libonnxruntime.so.") {
        Some(v) if v.starts_with(char::is_numeric) => v.to_string(),
        _ => ort::info().to_string(),
    })
}

fn dtype_of(t: TensorElementType) -> Option<DType> {
    Some(match t {
        TensorElementType::Float32 => DType::F32,
        TensorElementType::Float64 => DType::F64,
        TensorElementType::Float16 => DType::F16,
        TensorElementType::Int64 => DType::I64,
        TensorElementType::Int32 => DType::I32,
        TensorElementType::Int8 => DType::I8,
        TensorElementType::Uint8 => DType::U8,
        TensorElementType::Bool => DType::Bool,
        _ => return None,
    })
}

fn model_tensor(name: &str, t: &ValueType) -> ModelTensor {
    match t {
        ValueType::Tensor { ty, shape, dimension_symbols } => ModelTensor {
            name: name.to_string(),
            dtype: dtype_of(*ty),
            shape: Shape(
                shape
                    .iter()
                    .zip(dimension_symbols.iter())
                    .map(|(&d, sym)| {
                        if d > 0 {
                            Dim::Fixed(d as u64)
                        } else if sym.is_empty() {
                            Dim::Symbol("?".into())
                        } else {
                            Dim::Symbol(sym.clone())
                        }
                    })
                    .collect(),
            ),
        },
        _ => ModelTensor { name: name.to_string(), dtype: None, shape: Shape::default() },
    }
}

/// An output tensor copied out of ONNX Runtime: (name, dims, data).
pub type NamedTensor = (String, Vec<u64>, Vec<f32>);

/// A loaded ONNX model with its session.
pub struct OrtModel {
    pub path: PathBuf,
    pub session: Session,
    /// The session's allocation-free call (see [`crate::direct`]).
    direct: DirectRun,
}

impl OrtModel {
    /// Load a model with `intra_threads` intra-op threads and full graph optimisation.
    pub fn load(path: &Path, intra_threads: usize) -> Result<OrtModel, OrtError> {
        let env = environment()?;
        let merr = |message: String| OrtError::Model { path: path.display().to_string(), message };
        if !path.is_file() {
            return Err(merr("no such file".into()));
        }
        let session = Session::builder(env)
            .map_err(|e| merr(e.to_string()))?
            .with_optimization_level(GraphOptimizationLevel::All)
            .map_err(|e| merr(e.to_string()))?
            .with_intra_threads(intra_threads.max(1))
            .map_err(|e| merr(e.to_string()))?
            .commit_from_file(path)
            .map_err(|e| merr(e.to_string()))?;
        let direct = DirectRun::new(&session).map_err(merr)?;
        Ok(OrtModel { path: path.to_path_buf(), session, direct })
    }

    /// The model's output names, in the order [`OrtModel::run_direct`]'s outputs come.
    pub fn output_names(&self) -> &[String] {
        self.direct.output_names()
    }

    /// Run on inputs in the model's input order, read in place; outputs stay in ONNX
    /// Runtime's memory while the result lives. Allocates nothing on the Rust side.
    pub fn run_direct(&mut self, inputs: &[DirectInput<'_>]) -> Result<DirectOutputs<'_>, OrtError> {
        let OrtModel { path, session, direct } = self;
        direct.run(session, inputs).map_err(|message| OrtError::Run { model: path.display().to_string(), message })
    }

    /// [`DirectRun::run_in_place`]: the outputs written by ONNX Runtime into the caller's
    /// buffers (the model's output order, exact sizes).
    pub fn run_in_place(
        &mut self,
        inputs: &[DirectInput<'_>],
        outputs: &mut [(DType, &[u64], &mut [u8])],
    ) -> Result<(), OrtError> {
        let OrtModel { path, session, direct } = self;
        direct
            .run_in_place(session, inputs, outputs)
            .map_err(|message| OrtError::Run { model: path.display().to_string(), message })
    }

    /// What the loaded session says the model's inputs and outputs are.
    pub fn signature(&self) -> ModelSignature {
        ModelSignature {
            inputs: self.session.inputs().iter().map(|o| model_tensor(o.name(), o.dtype())).collect(),
            outputs: self.session.outputs().iter().map(|o| model_tensor(o.name(), o.dtype())).collect(),
            parameter_count: None,
        }
    }

    /// Run on f32 inputs given as (name, dims, data); returns every output as (name, dims,
    /// data). Inputs are passed to ONNX Runtime as views (no copy); outputs are copied out.
    /// For tests and in-process baselines; workers use the shared-memory path.
    pub fn run_f32(&mut self, inputs: &[(&str, &[u64], &[f32])]) -> Result<Vec<NamedTensor>, OrtError> {
        let model = self.path.display().to_string();
        let rerr = |message: String| OrtError::Run { model: model.clone(), message };
        let values = f32_views(inputs, &rerr)?;
        let outputs = self.session.run(values).map_err(|e| rerr(e.to_string()))?;
        let mut result = Vec::new();
        for (name, value) in outputs.iter() {
            let (shape, data) = value.try_extract_tensor::<f32>().map_err(|e| rerr(format!("output `{name}`: {e}")))?;
            result.push((name.to_string(), shape.iter().map(|&d| d as u64).collect(), data.to_vec()));
        }
        Ok(result)
    }
}

impl OrtModel {
    /// Run on f32 inputs and copy output `k` into `outputs[k]` (which must have its exact
    /// length). The in-process path of the scheduler's theoretical mode; inputs are read in
    /// place and nothing is allocated on the Rust side (an error allocates its message).
    pub fn run_into(&mut self, inputs: &[(&str, &[u64], &[f32])], outputs: &mut [&mut [f32]]) -> Result<(), OrtError> {
        let rerr = |path: &Path, message: String| OrtError::Run { model: path.display().to_string(), message };
        let n = self.direct.input_count();
        if inputs.len() != n || n > MAX_TENSORS {
            return Err(rerr(&self.path, format!("{} inputs given, the model takes {n}", inputs.len())));
        }
        let empty: DirectInput<'_> = (DType::F32, &[], &[]);
        let mut ordered = [empty; MAX_TENSORS];
        for (k, m) in self.session.inputs().iter().enumerate() {
            let Some((_, dims, data)) = inputs.iter().find(|(name, _, _)| *name == m.name()) else {
                return Err(rerr(&self.path, format!("no input `{}` given", m.name())));
            };
            ordered[k] = (DType::F32, dims, bytemuck::cast_slice(data));
        }
        let OrtModel { path, session, direct } = self;
        let result = direct.run(session, &ordered[..n]).map_err(|e| rerr(path, e))?;
        if result.len() != outputs.len() {
            return Err(rerr(path, format!("{} outputs, {} expected", result.len(), outputs.len())));
        }
        for (k, out) in outputs.iter_mut().enumerate() {
            let (dtype, _, _, bytes) = result.tensor(k).map_err(|e| rerr(path, e))?;
            if dtype != DType::F32 || bytes.len() != out.len() * 4 {
                return Err(rerr(
                    path,
                    format!("output {k} is {} bytes of {dtype}, {} f32 values expected", bytes.len(), out.len()),
                ));
            }
            bytemuck::cast_slice_mut::<f32, u8>(out).copy_from_slice(bytes);
        }
        Ok(())
    }

    /// Run on inputs of any carried dtype, (name, dtype, dims, bytes), discarding the outputs;
    /// returns how long ONNX Runtime took. For profiling.
    pub fn run_timed(&mut self, inputs: &[(&str, DType, &[u64], &[u8])]) -> Result<std::time::Duration, OrtError> {
        let model = self.path.display().to_string();
        let rerr = |message: String| OrtError::Run { model: model.clone(), message };
        let mut values = Vec::with_capacity(inputs.len());
        for (name, dtype, dims, bytes) in inputs {
            values.push((
                name.to_string(),
                input_view(*dtype, dims, bytes).map_err(|e| rerr(format!("input `{name}`: {e}")))?,
            ));
        }
        let t0 = std::time::Instant::now();
        let out = self.session.run(values).map_err(|e| rerr(e.to_string()))?;
        let dt = t0.elapsed();
        drop(out);
        Ok(dt)
    }
}

/// Zero-copy ONNX Runtime inputs over f32 slices given as (name, dims, data).
fn f32_views<'a>(
    inputs: &[(&str, &[u64], &'a [f32])],
    rerr: &impl Fn(String) -> OrtError,
) -> Result<Vec<(String, TensorRef<'a, f32>)>, OrtError> {
    inputs
        .iter()
        .map(|(name, dims, data)| {
            let shape: Vec<i64> = dims.iter().map(|&d| d as i64).collect();
            let t = TensorRef::from_array_view((shape, *data)).map_err(|e| rerr(format!("input `{name}`: {e}")))?;
            Ok((name.to_string(), t))
        })
        .collect()
}

/// A zero-copy ONNX Runtime input over `bytes` (which must be aligned for `dtype`).
pub fn input_view<'a>(dtype: DType, dims: &[u64], bytes: &'a [u8]) -> Result<SessionInputValue<'a>, String> {
    // ort's own shape type keeps up to 4 dimensions inline: no allocation for the usual ranks.
    let shape = ort::value::Shape::new(dims.iter().map(|&d| d as i64));
    fn view<'a, T: ort::value::PrimitiveTensorElementType + bytemuck::Pod + std::fmt::Debug>(
        shape: ort::value::Shape,
        bytes: &'a [u8],
    ) -> Result<SessionInputValue<'a>, String> {
        let data: &[T] = bytemuck::try_cast_slice(bytes).map_err(|e| format!("{e:?}"))?;
        TensorRef::from_array_view((shape, data)).map(Into::into).map_err(|e| e.to_string())
    }
    match dtype {
        DType::F32 => view::<f32>(shape, bytes),
        DType::F64 => view::<f64>(shape, bytes),
        DType::I64 => view::<i64>(shape, bytes),
        DType::I32 => view::<i32>(shape, bytes),
        DType::I8 => view::<i8>(shape, bytes),
        DType::U8 => view::<u8>(shape, bytes),
        DType::F16 | DType::Bool => Err(format!("the worker does not carry {dtype} tensors yet")),
    }
}

/// [`ModelInspector`] backed by a real ONNX Runtime session: what the worker checks a profile
/// against before it serves.
pub struct OrtInspector;

impl ModelInspector for OrtInspector {
    fn signature(&self, model: &Path) -> Result<ModelSignature, String> {
        OrtModel::load(model, 1).map(|m| m.signature()).map_err(|e| e.to_string())
    }
}
