//! `drivingagent design`: the design agent with ONNX Runtime as its latency probe, and a
//! summary of what it did.

use std::path::Path;

use drivingagent_designer::{DesignReport, LatencyProbe};

/// Median of 50 calls after 10 warm-up, 1 intra-op thread, batch 1 — `drivingagent profile`'s
/// method ([`drivingagent_runtime::profile::median_ms`]), on the inputs the ONNX file declares.
pub struct OrtProbe;

impl LatencyProbe for OrtProbe {
    fn median_ms(&self, model: &Path) -> Result<f64, String> {
        let sig = drivingagent_nn::inspect_file(model).map_err(|e| e.to_string())?;
        let inputs = sig
            .inputs
            .iter()
            .map(|t| {
                let dtype =
                    t.dtype.ok_or_else(|| format!("input `{}` has a type the runtime does not feed", t.name))?;
                Ok((t.name.as_str(), dtype, &t.shape))
            })
            .collect::<Result<Vec<_>, String>>()?;
        drivingagent_runtime::profile::median_ms(model, &inputs, 10, 50)
    }
}

/// A few lines for the terminal.
pub fn summary(r: &DesignReport) -> String {
    let mut s = format!(
        "design: {} gaps, {} candidates ({} admitted, {} rejected, {} read back from the log) in {:.0} s; base L2 {:.4} m, VAD collision {:.3} % on {} val frames\n",
        r.gaps.len(),
        r.candidates.len(),
        r.candidates.iter().filter(|c| c.admitted).count(),
        r.candidates.iter().filter(|c| !c.admitted).count(),
        r.candidates.iter().filter(|c| c.resumed).count(),
        r.wall_s,
        r.base_l2,
        r.base_collision * 100.0,
        r.val_frames
    );
    for g in &r.gaps {
        s += &format!("  gap {} [{}] recipe {}: {}\n", g.name, g.short, g.recipe, g.evidence);
    }
    for c in &r.candidates {
        match (&c.stack, c.admitted) {
            (Some(stack), true) => s += &format!("  admitted {} -> {}\n", c.candidate, stack.display()),
            _ => s += &format!("  rejected {} at {}: {}\n", c.candidate, c.stage, c.reasons.join("; ")),
        }
    }
    s
}

/// The design agent's [`drivingagent_designer::llm::Chat`] over an OpenAI-compatible endpoint
/// (`{endpoint}/chat/completions`, the `llm` policy's HTTP client: `http://` only, timeouts, a
/// non-2xx status named), the answer asked for under the generator's JSON schema.
pub struct EndpointChat {
    pub endpoint: String,
    pub model: String,
    pub timeout: std::time::Duration,
}

impl drivingagent_designer::llm::Chat for EndpointChat {
    fn complete(&self, system: &str, user: &str, schema: &serde_json::Value) -> Result<String, String> {
        let body = serde_json::json!({
            "model": self.model,
            "temperature": 0,
            "messages": [{"role": "system", "content": system}, {"role": "user", "content": user}],
            "response_format": {"type": "json_schema", "json_schema": {"name": "design_candidates", "strict": true, "schema": schema}},
        })
        .to_string();
        let url = format!("{}/chat/completions", self.endpoint.trim_end_matches('/'));
        let text = drivingagent_scheduler::llm::post_json(&url, &body, self.timeout)?;
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| format!("the endpoint's reply is not JSON: {e}"))?;
        v.pointer("/choices/0/message/content")
            .and_then(serde_json::Value::as_str)
            .map(str::to_string)
            .ok_or_else(|| "the reply has no choices[0].message.content".to_string())
    }
}
