//! The scheduler's integration tests, one binary (three links instead of one). `alloc.rs` stays
//! alone: it installs a counting global allocator.

mod charging;
#[path = "../../../tests/support/chat_server.rs"]
mod chat_server;
#[path = "../common/mod.rs"]
mod common;
mod llm;
mod nonfinite;
mod scheduler;
