//! `drivingagent design`: the design agent with ONNX Runtime as its latency probe, and a
//! summary of what it did.

use std::path::Path;

use drivingagent_designer::{DesignReport, LatencyProbe};
use drivingagent_runtime::OrtModel;
use drivingagent_schemas::{DType, Dim};

/// Median of 50 calls after 10 warm-up, 1 intra-op thread, batch 1, zero inputs — the same
/// method as `drivingagent profile`.
pub struct OrtProbe;

impl LatencyProbe for OrtProbe {
    fn median_ms(&self, model: &Path) -> Result<f64, String> {
        let sig = drivingagent_nn::inspect_file(model).map_err(|e| e.to_string())?;
        let mut m = OrtModel::load(model, 1).map_err(|e| e.to_string())?;
        let inputs: Vec<(String, Vec<u64>, Vec<u8>)> = sig
            .inputs
            .iter()
            .map(|t| {
                let dims: Vec<u64> = t.shape.0.iter().map(|d| if let Dim::Fixed(n) = d { *n } else { 1 }).collect();
                let bytes = vec![0u8; dims.iter().product::<u64>() as usize * 4];
                (t.name.clone(), dims, bytes)
            })
            .collect();
        let args: Vec<(&str, DType, &[u64], &[u8])> =
            inputs.iter().map(|(n, d, b)| (n.as_str(), DType::F32, d.as_slice(), b.as_slice())).collect();
        let mut t = Vec::new();
        for i in 0..60 {
            let dt = m.run_timed(&args).map_err(|e| e.to_string())?;
            if i >= 10 {
                t.push(dt.as_secs_f64() * 1e3);
            }
        }
        t.sort_by(f64::total_cmp);
        Ok(t[t.len() / 2])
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
