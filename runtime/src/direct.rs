//! ONNX Runtime's `Run` through its C API, on names and memory info kept from load time.
//!
//! ort's safe `Session::run` wraps every input and output of every call in reference-counted
//! values (an `Arc` per value, an allocator handle per output, their type descriptions): six
//! heap allocations per call of a two-input model, measured. A worker's call path and the
//! scheduler's in-process path must not allocate per call, so they call `Run` directly: input
//! `OrtValue`s are created over the caller's bytes (shared memory, read in place); outputs are
//! either created over the caller's buffers too ([`DirectRun::run_in_place`]: ONNX Runtime
//! writes them there, e.g. into a loaned output sample) or left to ONNX Runtime's allocator and
//! read in place ([`DirectRun::run`]), then released.
//!
//! What ONNX Runtime allocates inside its C++ code (the `OrtValue` wrappers, its arena) is not
//! Rust's allocator and is outside the counting tests; its arena reuses its blocks.

use std::ffi::{CStr, CString, c_char, c_void};
use std::ptr;

use drivingagent_schemas::DType;
use drivingagent_schemas::wire::{MAX_RANK, MAX_TENSORS};
use ort::AsPointer;
use ort::session::Session;
use ort::sys::{self, ONNXTensorElementDataType as Ty};

fn api() -> &'static sys::OrtApi {
    ort::api()
}

/// A C API status as a result; the message is copied out and the status released.
fn check(status: sys::OrtStatusPtr) -> Result<(), String> {
    if status.0.is_null() {
        return Ok(());
    }
    // SAFETY: a non-null status from the C API; its message is a NUL-terminated string owned
    // by the status, copied before the status is released (once).
    unsafe {
        let message = CStr::from_ptr((api().GetErrorMessage)(status.0)).to_string_lossy().into_owned();
        (api().ReleaseStatus)(status.0);
        Err(message)
    }
}

fn element_type(d: DType) -> Ty {
    match d {
        DType::F32 => Ty::ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT,
        DType::F64 => Ty::ONNX_TENSOR_ELEMENT_DATA_TYPE_DOUBLE,
        DType::F16 => Ty::ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT16,
        DType::I64 => Ty::ONNX_TENSOR_ELEMENT_DATA_TYPE_INT64,
        DType::I32 => Ty::ONNX_TENSOR_ELEMENT_DATA_TYPE_INT32,
        DType::I8 => Ty::ONNX_TENSOR_ELEMENT_DATA_TYPE_INT8,
        DType::U8 => Ty::ONNX_TENSOR_ELEMENT_DATA_TYPE_UINT8,
        DType::Bool => Ty::ONNX_TENSOR_ELEMENT_DATA_TYPE_BOOL,
    }
}

fn dtype_of(t: Ty) -> Option<DType> {
    DType::ALL.into_iter().find(|&d| element_type(d) == t)
}

/// A tensor value of `dtype` and `dims` over the `len` bytes at `data`, after checking the rank
/// and that `len` is what the dims take.
///
/// # Safety
/// `data` must be valid for `len` bytes (for writes, if ONNX Runtime is to write the value) for
/// as long as the value lives; the caller releases it.
unsafe fn tensor_value(
    memory: *const sys::OrtMemoryInfo,
    dtype: DType,
    dims: &[u64],
    data: *mut c_void,
    len: usize,
) -> Result<*mut sys::OrtValue, String> {
    if dims.len() > MAX_RANK {
        return Err(format!("rank {} > {MAX_RANK}", dims.len()));
    }
    let want = dims.iter().product::<u64>() as usize * dtype.size();
    if want != len {
        return Err(format!("{len} bytes for {dtype} {dims:?} ({want} expected)"));
    }
    let mut shape = [0i64; MAX_RANK];
    for (s, &d) in shape.iter_mut().zip(dims) {
        *s = d as i64;
    }
    let mut value = ptr::null_mut();
    // SAFETY: the caller's contract covers `data`; the shape array outlives the call, which
    // copies it.
    check(unsafe {
        (api().CreateTensorWithDataAsOrtValue)(
            memory,
            data,
            len,
            shape.as_ptr(),
            dims.len(),
            element_type(dtype),
            &mut value,
        )
    })?;
    Ok(value)
}

/// What [`DirectRun::run`] is given per input, in the model's input order.
pub type DirectInput<'a> = (DType, &'a [u64], &'a [u8]);

/// The prepared call of one session.
pub struct DirectRun {
    _input_names: Vec<CString>,
    input_name_ptrs: Vec<*const c_char>,
    output_names: Vec<String>,
    _output_cnames: Vec<CString>,
    output_name_ptrs: Vec<*const c_char>,
    memory: *mut sys::OrtMemoryInfo,
    /// Scratch, reused every call: the call's input values and ONNX Runtime's outputs.
    inputs: Vec<*mut sys::OrtValue>,
    outputs: Vec<*mut sys::OrtValue>,
}

impl DirectRun {
    pub fn new(session: &Session) -> Result<DirectRun, String> {
        let cstrings = |names: Vec<&str>| -> Result<Vec<CString>, String> {
            names.into_iter().map(|n| CString::new(n).map_err(|_| format!("tensor name `{n}` holds a NUL"))).collect()
        };
        let input_names = cstrings(session.inputs().iter().map(|i| i.name()).collect())?;
        let output_names: Vec<String> = session.outputs().iter().map(|o| o.name().to_string()).collect();
        let output_cnames = cstrings(output_names.iter().map(String::as_str).collect())?;
        let mut memory = ptr::null_mut();
        // SAFETY: writes one memory-info pointer, released in Drop.
        check(unsafe {
            (api().CreateCpuMemoryInfo)(
                sys::OrtAllocatorType::OrtArenaAllocator,
                sys::OrtMemType::OrtMemTypeDefault,
                &mut memory,
            )
        })?;
        Ok(DirectRun {
            input_name_ptrs: input_names.iter().map(|c| c.as_ptr()).collect(),
            inputs: Vec::with_capacity(input_names.len()),
            _input_names: input_names,
            output_name_ptrs: output_cnames.iter().map(|c| c.as_ptr()).collect(),
            outputs: vec![ptr::null_mut(); output_names.len()],
            _output_cnames: output_cnames,
            output_names,
            memory,
        })
    }

    /// The model's inputs, in the order [`DirectRun::run`] takes them.
    pub fn input_count(&self) -> usize {
        self.input_name_ptrs.len()
    }

    /// The model's output names, in the order [`DirectOutputs::tensor`] indexes them.
    pub fn output_names(&self) -> &[String] {
        &self.output_names
    }

    /// Run the session on `inputs` (the model's input order; their bytes are read in place,
    /// never copied). The outputs stay in ONNX Runtime's memory until the returned value drops.
    pub fn run<'r>(
        &'r mut self,
        session: &mut Session,
        inputs: &[DirectInput<'_>],
    ) -> Result<DirectOutputs<'r>, String> {
        if inputs.len() != self.input_name_ptrs.len() {
            return Err(format!("{} inputs given, the model takes {}", inputs.len(), self.input_name_ptrs.len()));
        }
        self.bind_inputs(inputs)?;
        for o in &mut self.outputs {
            *o = ptr::null_mut();
        }
        // The output slots are null, so ONNX Runtime allocates each.
        let r = self.run_bound(session);
        self.release_inputs();
        r?;
        Ok(DirectOutputs { values: &mut self.outputs })
    }

    /// `Run` on the bound input values and the output slots as they are (null: ONNX Runtime
    /// allocates that output; a value: it writes into it).
    fn run_bound(&mut self, session: &mut Session) -> Result<(), String> {
        // SAFETY: names and values are valid for the call (counts match the model's, checked
        // by the callers and at construction); the session is borrowed mutably, so no other
        // call runs on it (ONNX Runtime's `Run` is not to be called concurrently on one
        // session).
        check(unsafe {
            (api().Run)(
                session.ptr().cast_mut(),
                ptr::null(),
                self.input_name_ptrs.as_ptr(),
                self.inputs.as_ptr() as *const *const sys::OrtValue,
                self.inputs.len(),
                self.output_name_ptrs.as_ptr(),
                self.output_name_ptrs.len(),
                self.outputs.as_mut_ptr(),
            )
        })
    }

    /// Input values over `inputs`' bytes (read in place), replacing the last call's.
    fn bind_inputs(&mut self, inputs: &[DirectInput<'_>]) -> Result<(), String> {
        self.release_inputs();
        for (k, &(dtype, dims, bytes)) in inputs.iter().enumerate() {
            // SAFETY: the value views `bytes` and is released before this call returns or on
            // the next call, while `bytes` is still borrowed by the caller; ONNX Runtime does
            // not write to inputs.
            let r = unsafe { tensor_value(self.memory, dtype, dims, bytes.as_ptr() as *mut c_void, bytes.len()) };
            let value = match r {
                Ok(v) => v,
                Err(e) => {
                    self.release_inputs();
                    return Err(format!("input {k}: {e}"));
                }
            };
            self.inputs.push(value);
        }
        Ok(())
    }

    /// Run the session on `inputs` with its outputs written by ONNX Runtime straight into
    /// `outputs` (the model's output order: dtype, dims, bytes — the exact size), e.g. a loaned
    /// shared-memory sample: no output is allocated or copied. ONNX Runtime refuses (an `Err`
    /// naming the output) when an output's real shape is not the one given, and then nothing
    /// in `outputs` is to be trusted.
    pub fn run_in_place(
        &mut self,
        session: &mut Session,
        inputs: &[DirectInput<'_>],
        outputs: &mut [(DType, &[u64], &mut [u8])],
    ) -> Result<(), String> {
        if inputs.len() != self.input_name_ptrs.len() {
            return Err(format!("{} inputs given, the model takes {}", inputs.len(), self.input_name_ptrs.len()));
        }
        if outputs.len() != self.output_name_ptrs.len() {
            return Err(format!("{} outputs given, the model has {}", outputs.len(), self.output_name_ptrs.len()));
        }
        self.bind_inputs(inputs)?;
        // Every output slot holds a value over a caller's buffer of the value's exact size,
        // which ONNX Runtime writes and does not replace.
        let r = self.bind_outputs(outputs).and_then(|_| self.run_bound(session));
        self.release_inputs();
        self.release_outputs();
        r
    }

    /// Output values over the caller's buffers (sizes checked against the dims).
    fn bind_outputs(&mut self, outputs: &mut [(DType, &[u64], &mut [u8])]) -> Result<(), String> {
        for (k, (dtype, dims, bytes)) in outputs.iter_mut().enumerate() {
            // SAFETY: the value views `bytes`, borrowed mutably by the caller for the whole
            // call; it is released before `run_in_place` returns, and ONNX Runtime writes
            // within it.
            let value =
                unsafe { tensor_value(self.memory, *dtype, dims, bytes.as_mut_ptr() as *mut c_void, bytes.len()) }
                    .map_err(|e| format!("output {k}: {e}"))?;
            self.outputs[k] = value;
        }
        Ok(())
    }

    fn release_outputs(&mut self) {
        for v in &mut self.outputs {
            if !v.is_null() {
                // SAFETY: created by `bind_outputs` (over a caller's buffer, which it does not
                // own) and released once.
                unsafe { (api().ReleaseValue)(*v) };
                *v = ptr::null_mut();
            }
        }
    }

    fn release_inputs(&mut self) {
        for v in self.inputs.drain(..) {
            // SAFETY: created by CreateTensorWithDataAsOrtValue above and released once.
            unsafe { (api().ReleaseValue)(v) };
        }
    }
}

impl Drop for DirectRun {
    fn drop(&mut self) {
        self.release_inputs();
        // SAFETY: created in `new`, released once.
        unsafe { (api().ReleaseMemoryInfo)(self.memory) };
    }
}

/// The outputs of one call, in ONNX Runtime's memory; released on drop.
pub struct DirectOutputs<'r> {
    values: &'r mut [*mut sys::OrtValue],
}

/// One output read in place: dtype, dims (the first `rank` of them) and bytes.
pub type DirectOutput<'a> = (DType, [u64; MAX_RANK], usize, &'a [u8]);

impl DirectOutputs<'_> {
    pub fn len(&self) -> usize {
        self.values.len()
    }

    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// Output `k` (the model's output order).
    pub fn tensor(&self, k: usize) -> Result<DirectOutput<'_>, String> {
        let v = *self.values.get(k).ok_or_else(|| format!("no output {k}"))?;
        if v.is_null() {
            return Err(format!("output {k} was not produced"));
        }
        let mut info = ptr::null_mut();
        // SAFETY: `v` is a live output value of this call; the type info is released below.
        check(unsafe { (api().GetTensorTypeAndShape)(v, &mut info) })?;
        let mut ty = Ty::ONNX_TENSOR_ELEMENT_DATA_TYPE_UNDEFINED;
        let mut rank = 0usize;
        let mut dims = [0i64; MAX_RANK];
        let mut count = 0usize;
        // SAFETY: `info` is valid until released; GetDimensions writes at most `rank` values,
        // checked against the array's length first.
        let r = unsafe {
            check((api().GetTensorElementType)(info, &mut ty))
                .and_then(|_| check((api().GetDimensionsCount)(info, &mut rank)))
                .and_then(|_| {
                    if rank > MAX_RANK {
                        Err(format!("output {k}: rank {rank} > {MAX_RANK}"))
                    } else {
                        check((api().GetDimensions)(info, dims.as_mut_ptr(), rank))
                    }
                })
                .and_then(|_| check((api().GetTensorShapeElementCount)(info, &mut count)))
        };
        // SAFETY: released once.
        unsafe { (api().ReleaseTensorTypeAndShapeInfo)(info) };
        r?;
        let dtype = dtype_of(ty).ok_or_else(|| format!("output {k}: element type {ty:?} is not carried"))?;
        let mut data = ptr::null_mut();
        // SAFETY: a tensor value's data pointer, valid while the value lives (as long as self).
        check(unsafe { (api().GetTensorMutableData)(v, &mut data) })?;
        let len = count * dtype.size();
        let bytes: &[u8] = if len == 0 {
            &[]
        } else {
            // SAFETY: ONNX Runtime's buffer of `count` elements of `dtype`, alive with `self`.
            unsafe { std::slice::from_raw_parts(data as *const u8, len) }
        };
        let mut out = [0u64; MAX_RANK];
        for (o, &d) in out.iter_mut().zip(&dims[..rank]) {
            *o = d.max(0) as u64;
        }
        Ok((dtype, out, rank, bytes))
    }
}

impl Drop for DirectOutputs<'_> {
    fn drop(&mut self) {
        for v in self.values.iter_mut() {
            if !v.is_null() {
                // SAFETY: allocated by ONNX Runtime for this call, released once.
                unsafe { (api().ReleaseValue)(*v) };
                *v = ptr::null_mut();
            }
        }
    }
}

const _: () = assert!(MAX_TENSORS >= 1);
