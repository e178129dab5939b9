//! The multi-process integration tests, one binary (they were one each: nine links of iceoryx2,
//! ONNX Runtime and candle instead of one). Alone, each in its own binary: `access.rs` (it
//! lists every iceoryx2 file in `/dev/shm`, so no other test may create or remove one beside
//! it), `shm_full.rs` (it fills a private `/dev/shm`) and `scheduler_kernel_alloc.rs` (a
//! counting global allocator). Every stack here has a unique name (`unique_name`), so the
//! tests run side by side.

#[path = "../common/mod.rs"]
mod common;
mod export;
mod frames_io;
mod hostile_peers;
mod layout;
mod microkernel;
mod python_client;
mod scheduler_causes;
mod scheduler_kernel;
mod transport_edges;
