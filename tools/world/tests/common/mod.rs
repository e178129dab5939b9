//! What the tests against Python reference implementations share: the repository root and
//! the reference venv's python (provisioned on first use; a failure fails the test).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The reference venv's python (`tests/reference/provision-venv.sh`, idempotent).
pub fn python() -> PathBuf {
    let out = Command::new(root().join("tests/reference/provision-venv.sh"))
        .stderr(Stdio::inherit())
        .output()
        .expect("run tests/reference/provision-venv.sh");
    assert!(out.status.success(), "the reference venv could not be provisioned (needs python3 and PyPI)");
    PathBuf::from(String::from_utf8(out.stdout).unwrap().lines().last().expect("the venv's python").trim())
}
