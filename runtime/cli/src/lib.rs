//! The `drivingagent` command line, as a library so that tests call the same code the binary
//! runs. Each subcommand is a module; `main.rs` only parses arguments and sets the exit code.

pub mod profile;
pub mod run;
pub mod up;
pub mod validate;
