//! The shipped Python client (`python/`), installed into its venv the way a user installs it
//! (`python/provision-venv.sh`: `pip install ./python`), drives `drivingagent run --source
//! iceoryx` for 1080 frames in both start orders, theoretical and kernel mode, and checks every
//! frame got its reply; bad frames and a service created with other settings are named
//! (`python/tests/test_client.py`).

use std::path::Path;
use std::process::{Command, Stdio};

use drivingagent_tests::drivingagent_bin;

#[test]
fn the_python_client_drives_the_runtime() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let out = Command::new(root.join("python/provision-venv.sh"))
        .stderr(Stdio::inherit())
        .output()
        .expect("run python/provision-venv.sh");
    assert!(out.status.success(), "the Python client's venv could not be provisioned (needs python3 and PyPI)");
    let python = String::from_utf8(out.stdout).unwrap().lines().last().expect("the venv's python").trim().to_string();
    let out = Command::new(&python)
        .args(["-m", "unittest", "discover", "-s", "python/tests", "-v"])
        .current_dir(&root)
        .env("DRIVINGAGENT", drivingagent_bin())
        .env("PYTHONWARNINGS", "ignore::ResourceWarning")
        .output()
        .expect("run the Python client's tests");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{text}");
    // Every test ran (a discovery that finds nothing also exits 0).
    assert!(text.contains("Ran 10 tests") && text.contains("\nOK"), "{text}");
}
