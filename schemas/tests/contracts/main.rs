//! The contracts' integration tests, one binary (two links instead of one).

mod errors;
mod roundtrip;
