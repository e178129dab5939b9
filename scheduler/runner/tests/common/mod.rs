//! What the runner's end-to-end tests share.

use std::path::{Path, PathBuf};

/// A barely trained reference stack (`--size smoke`) written under the test target's temp
/// folder `dir` (one folder per test binary, so binaries running side by side do not write the
/// same files), built once per test binary.
pub fn smoke_stack(dir: &str) -> PathBuf {
    static ONCE: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    ONCE.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(dir);
        let stacks =
            drivingagent_stack::reference::train_stacks(drivingagent_stack::reference::Size::Smoke, &dir.join("cache"))
                .expect("smoke training");
        drivingagent_stack::reference::write_reference(&dir.join("ref"), &stacks).expect("write the reference stack")
    })
    .clone()
}
