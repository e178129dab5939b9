//! Helpers for the multi-process integration tests in `tests/tests/`: build a stack in a
//! temporary folder, start `drivingagent up` on it, and stop it.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use drivingagent_nn::{ModelDef, NodeDef, Op};
use drivingagent_schemas::{DType, Dim, Shape};

/// The `drivingagent` binary of this build. `cargo test --workspace` builds it (the CLI crate
/// has integration tests); when it is missing (`cargo test -p drivingagent-tests` alone) it is
/// built here. An existing binary is used as it is: building it again from inside a test
/// resolves features for the CLI crate alone and can recompile half the workspace.
pub fn drivingagent_bin() -> PathBuf {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        let exe = std::env::current_exe().unwrap();
        // target/<profile>/deps/<test> -> target/<profile>/drivingagent
        let profile_dir = exe.parent().and_then(Path::parent).unwrap().to_path_buf();
        let bin = profile_dir.join("drivingagent");
        if bin.is_file() {
            return bin;
        }
        let release = profile_dir.file_name().is_some_and(|n| n == "release");
        let mut cmd = Command::new(env!("CARGO"));
        cmd.args(["build", "-q", "-p", "drivingagent-runner", "--bin", "drivingagent"]);
        if release {
            cmd.arg("--release");
        }
        let status = cmd.status().expect("cargo build of drivingagent");
        assert!(status.success(), "building drivingagent failed");
        profile_dir.join("drivingagent")
    })
    .clone()
}

/// A unique stack name per test, so parallel tests never share services.
pub fn unique_name(tag: &str) -> String {
    static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    format!("t{}-{tag}-{}", std::process::id(), N.fetch_add(1, std::sync::atomic::Ordering::Relaxed))
}

fn b() -> Dim {
    Dim::Symbol("B".into())
}

/// A third model for the chain: `trajectory [B,12] -> linear(12,1) -> score [B,1]`.
pub fn scorer() -> ModelDef {
    ModelDef {
        name: "scorer".into(),
        inputs: vec![("traj".into(), DType::F32, Shape(vec![b(), Dim::Fixed(12)]))],
        nodes: vec![NodeDef {
            name: "fc".into(),
            op: Op::Linear { in_features: 12, out_features: 1 },
            inputs: vec!["traj".into()],
            output: "score".into(),
        }],
        outputs: vec![("score".into(), DType::F32, Shape(vec![b(), Dim::Fixed(1)]))],
    }
}

const SCORER_PROFILE: &str = r#"AgentToolProfile(
    name: "scorer",
    type: adapter_profile,
    status: reference,
    host_architecture: "demo-mlp",
    hook_point: "pre_planning",
    role: "Scores the planned trajectory.",
    purpose: "A third link in the test chain.",
    attachment_rationale: "Reads the planner's output.",
    activation_policy: (signal: "always", default_mode: Refresh, default_threshold: 0.0),
    inputs: (required_cache_fields: ["trajectory"]),
    outputs: (main_planner_outputs: ["score"]),
    runtime_contract: (execution_class: inline, affects_current_frame: true, latest_wins: true, output_key: "score", output_shape: ["B", 1]),
    model_profile: (parameter_count: 13),
    scheduler_note: "test tool",
    model: (
        path: "../models/scorer.onnx",
        inputs: [(name: "traj", field: "trajectory", dtype: f32, shape: ["B", 12])],
        outputs: [(name: "score", field: "score", dtype: f32, shape: ["B", 1])],
    ),
)"#;

/// The demo stack (encoder -> planner) plus a scorer, renamed `name`, in a temporary folder.
pub struct TestStack {
    pub dir: tempfile::TempDir,
    pub name: String,
}

impl TestStack {
    pub fn new(tag: &str) -> TestStack {
        let name = unique_name(tag);
        let dir = tempfile::tempdir().unwrap();
        let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../schemas/examples/demo");
        for sub in ["profiles", "models"] {
            std::fs::create_dir_all(dir.path().join(sub)).unwrap();
        }
        for f in [
            "blueprint.ron",
            "latency.ron",
            "profiles/encoder.ron",
            "profiles/planner.ron",
            "models/encoder.onnx",
            "models/planner.onnx",
        ] {
            std::fs::copy(demo.join(f), dir.path().join(f)).unwrap();
        }
        let s = scorer();
        s.write_onnx(&s.init_weights(5), &dir.path().join("models/scorer.onnx")).unwrap();
        std::fs::write(dir.path().join("profiles/scorer.ron"), SCORER_PROFILE).unwrap();
        let t = TestStack { dir, name };
        t.edit("blueprint.ron", "(name: \"trajectory\", dtype: f32, shape: [\"B\", 12], description: \"6 future ego waypoints (x, y) at 0.5 s\"),", "(name: \"trajectory\", dtype: f32, shape: [\"B\", 12]), (name: \"score\", dtype: f32, shape: [\"B\", 1]),");
        t.edit(
            "latency.ron",
            "(tool: \"demo-planner\", latency_ms: 0.02),",
            "(tool: \"demo-planner\", latency_ms: 0.02), (tool: \"scorer\", latency_ms: 0.01),",
        );
        let stack = format!(
            "Stack(\n    name: \"{}\",\n    blueprint: \"blueprint.ron\",\n    latency_table: \"latency.ron\",\n    tools: [\n        (profile: \"profiles/encoder.ron\", worker: (heartbeat_ms: 100)),\n        (profile: \"profiles/planner.ron\", worker: (heartbeat_ms: 100)),\n        (profile: \"profiles/scorer.ron\", worker: (heartbeat_ms: 100)),\n    ],\n)\n",
            t.name
        );
        std::fs::write(t.path("stack.ron"), stack).unwrap();
        t
    }

    pub fn path(&self, rel: &str) -> PathBuf {
        self.dir.path().join(rel)
    }

    pub fn edit(&self, rel: &str, from: &str, to: &str) {
        let p = self.path(rel);
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(text.contains(from), "{rel} lacks {from:?}");
        std::fs::write(&p, text.replacen(from, to, 1)).unwrap();
    }

    pub fn load(&self) -> drivingagent_schemas::LoadedStack {
        drivingagent_schemas::load_stack(&self.path("stack.ron"), None).unwrap()
    }

    /// `drivingagent up` on this stack, output captured to a log file.
    pub fn up(&self) -> Up {
        up_stack(&self.path("stack.ron"))
    }
}

/// `drivingagent up <stack>`, output captured to `up.log` beside the stack file.
pub fn up_stack(stack: &Path) -> Up {
    up_stack_via(&[], stack)
}

/// [`up_stack`] run through `wrapper` (e.g. `ip netns exec NS`: the supervisor in a network
/// namespace); empty: run directly.
pub fn up_stack_via(wrapper: &[&str], stack: &Path) -> Up {
    let log = stack.with_file_name("up.log");
    let out = std::fs::File::create(&log).unwrap();
    let mut cmd = match wrapper.split_first() {
        Some((program, args)) => {
            let mut c = Command::new(program);
            c.args(args).arg(drivingagent_bin());
            c
        }
        None => Command::new(drivingagent_bin()),
    };
    let child = cmd
        .arg("up")
        .arg(stack)
        .stdout(Stdio::from(out.try_clone().unwrap()))
        .stderr(Stdio::from(out))
        .spawn()
        .unwrap();
    Up { child: Some(child), log }
}

/// A running supervisor; stopped (SIGTERM) on drop.
pub struct Up {
    pub child: Option<Child>,
    pub log: PathBuf,
}

impl Up {
    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Wait until the log contains `needle`, or panic with the log after `timeout`.
    pub fn wait_for_log(&self, needle: &str, timeout: Duration) {
        let t0 = Instant::now();
        while !self.log().contains(needle) {
            assert!(t0.elapsed() < timeout, "no {needle:?} in the supervisor log after {timeout:?}:\n{}", self.log());
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// SIGTERM the supervisor and wait for it (at most 10 s).
    pub fn stop(&mut self) -> std::process::ExitStatus {
        let mut child = self.child.take().expect("running");
        // SAFETY: signalling our own child.
        unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
        let t0 = Instant::now();
        loop {
            if let Some(status) = child.try_wait().unwrap() {
                return status;
            }
            if t0.elapsed() > Duration::from_secs(10) {
                let _ = child.kill();
                panic!("the supervisor did not stop within 10 s:\n{}", self.log());
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for Up {
    fn drop(&mut self) {
        if self.child.is_some() {
            let _ = self.stop();
        }
    }
}

/// Whether a process exists.
pub fn alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks existence.
    unsafe { libc::kill(pid as i32, 0) == 0 }
}
