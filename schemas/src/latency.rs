//! The fixed latency table: the theoretical latency of one forward call per tool (paper §3.2.1,
//! Appendix C). The FPS calculator predicts throughput from it; the runtime measures the real one.

use serde::{Deserialize, Serialize};

use crate::diag::Checker;

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LatencyTable {
    /// Where the numbers were measured (e.g. "Nvidia A100 (paper)", "Intel Xeon 2 cores, ORT 1.32").
    pub device: String,
    /// When (ISO date).
    pub date: String,
    /// How (e.g. "median of 200 calls after 20 warm-up, 1 intra-op thread").
    pub method: String,
    pub entries: Vec<LatencyEntry>,
}

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LatencyEntry {
    pub tool: String,
    pub latency_ms: f64,
    /// Number of timed calls behind the figure, if measured here.
    #[serde(default)]
    pub samples: Option<u32>,
}

impl LatencyTable {
    pub fn latency_ms(&self, tool: &str) -> Option<f64> {
        self.entries.iter().find(|e| e.tool == tool).map(|e| e.latency_ms)
    }

    pub fn check(&self, cx: &mut Checker) {
        for (field, v) in [("device", &self.device), ("date", &self.date), ("method", &self.method)] {
            if v.trim().is_empty() {
                cx.error(field, format!("{field} must say where/when/how the table was measured"));
            }
        }
        cx.no_duplicates("entries", "tool", self.entries.iter().map(|e| e.tool.as_str()));
        for (i, e) in self.entries.iter().enumerate() {
            cx.finite_non_negative(&format!("entries[{i}].latency_ms"), "latency_ms", e.latency_ms);
        }
    }
}
