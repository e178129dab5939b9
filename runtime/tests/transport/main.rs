//! The runtime's integration tests, one binary (each file was its own: four links of
//! iceoryx2 and ONNX Runtime's bindings instead of one). worker_alloc.rs stays alone: it
//! installs a counting global allocator.

mod hold_window;
mod ort_known_values;
mod sample_bytes;
mod sample_limit;
