//! The runtime's integration tests, one binary (each file was its own: four links of
//! iceoryx2 and ONNX Runtime's bindings instead of one). Alone, each in its own binary:
//! `worker_alloc.rs` (a counting global allocator) and `shm_commit.rs` (it watches the
//! process's address space, which other tests' threads change).

mod expired_connections;
mod hold_window;
mod ort_known_values;
mod prefault;
mod sample_bytes;
mod sample_limit;
