//! What the bridge's test files share: `drivingagent worker --remote` as the other host.
#![allow(dead_code)] // each test file uses what it needs

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use drivingagent_tests::drivingagent_bin;

/// `drivingagent worker --remote --tool TOOL` (optionally inside a network namespace), once it
/// serves; killed on drop. Its stdout and stderr are read to the end, so a later line never
/// meets a closed pipe.
pub struct Remote {
    child: Child,
    out: std::sync::mpsc::Receiver<String>,
}

impl Remote {
    /// Answers held back `delay_ms` each: a slow link.
    pub fn start(stack: &Path, tool: &str, listen: &str, netns: Option<&str>, delay_ms: u64) -> Remote {
        let mut cmd = match netns {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", ns]).arg(drivingagent_bin());
                c
            }
            None => Command::new(drivingagent_bin()),
        };
        cmd.args(["worker", "--remote", "--tool", tool, "--stack"]).arg(stack).args(["--listen", listen]);
        if delay_ms > 0 {
            // `drivingagent worker --remote` runs the bridge binary's `remote`; the test's slow
            // link is its --delay-ms, given through the environment it inherits.
            cmd.env("DRIVINGAGENT_REMOTE_DELAY_MS", delay_ms.to_string());
        }
        let mut child = cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
        let (tx, out) = std::sync::mpsc::channel();
        for pipe in [
            Box::new(child.stdout.take().unwrap()) as Box<dyn std::io::Read + Send>,
            Box::new(child.stderr.take().unwrap()),
        ] {
            let tx = tx.clone();
            std::thread::spawn(move || {
                for line in BufReader::new(pipe).lines().map_while(Result::ok) {
                    let _ = tx.send(line);
                }
            });
        }
        let r = Remote { child, out };
        r.wait_for("serving on", Duration::from_secs(30));
        r
    }

    pub fn wait_for(&self, needle: &str, timeout: Duration) {
        let t0 = Instant::now();
        let mut seen = Vec::new();
        while t0.elapsed() < timeout {
            if let Ok(line) = self.out.recv_timeout(Duration::from_millis(50)) {
                if line.contains(needle) {
                    return;
                }
                seen.push(line);
            }
        }
        panic!("the remote worker printed no {needle:?} within {timeout:?}:\n{}", seen.join("\n"));
    }

    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Remote {
    fn drop(&mut self) {
        self.kill();
    }
}
