//! The design log: JSON Lines, one record per event (the space read, the gap ranking, every
//! candidate with its spec, every verdict with its repair signals or figures). Appended and
//! flushed record by record, so a killed run leaves every finished verdict behind; a rerun reads
//! them back and does not redo admitted or rejected work. A torn last line (a kill mid-write) is
//! ignored.

use std::io::Write;
use std::path::{Path, PathBuf};

use serde_json::{Value, json};

use crate::DesignError;

pub struct DesignLog {
    pub path: PathBuf,
    file: std::fs::File,
    pub past: Vec<Value>,
}

impl DesignLog {
    pub fn open(path: &Path) -> Result<DesignLog, DesignError> {
        let e = |e: std::io::Error| DesignError::Io(format!("design log `{}`: {e}", path.display()));
        if let Some(d) = path.parent() {
            std::fs::create_dir_all(d).map_err(e)?;
        }
        let past: Vec<Value> = match std::fs::read_to_string(path) {
            Ok(text) => text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect(),
            Err(err) if err.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(err) => return Err(e(err)),
        };
        // Drop a torn last line so the next record starts on a line of its own.
        if let Ok(text) = std::fs::read_to_string(path)
            && !text.is_empty()
            && !text.ends_with('\n')
        {
            let keep = text.rfind('\n').map_or(0, |i| i + 1);
            std::fs::write(path, &text[..keep]).map_err(e)?;
        }
        let file = std::fs::OpenOptions::new().create(true).append(true).open(path).map_err(e)?;
        Ok(DesignLog { path: path.to_path_buf(), file, past })
    }

    pub fn record(&mut self, event: &str, mut value: Value) -> Result<(), DesignError> {
        if let Value::Object(m) = &mut value {
            m.insert("event".into(), json!(event));
        } else {
            value = json!({ "event": event, "value": value });
        }
        let line = serde_json::to_string(&value).map_err(|e| DesignError::Io(e.to_string()))?;
        writeln!(self.file, "{line}")
            .and_then(|_| self.file.flush())
            .map_err(|e| DesignError::Io(format!("design log `{}`: {e}", self.path.display())))
    }

    /// The verdict recorded for a candidate by an earlier run.
    pub fn verdict_of(&self, candidate: &str) -> Option<&Value> {
        self.past.iter().find(|v| v["event"] == "verdict" && v["candidate"] == candidate)
    }

    /// The design model's answer for a gap's round, recorded by an earlier run (a resumed run
    /// replays it instead of asking again, so it decides exactly as the first one would have).
    pub fn model_answer(&self, gap: &str, round: usize) -> Option<String> {
        self.past
            .iter()
            .rev()
            .find(|v| v["event"] == "model" && v["gap"] == gap && v["round"] == round && v["answer"] != "")
            .and_then(|v| v["answer"].as_str())
            .map(str::to_string)
    }

    /// Rejections recorded for a gap by earlier runs (the design history).
    pub fn rejections(&self, gap: &str) -> usize {
        self.past.iter().filter(|v| v["event"] == "verdict" && v["gap"] == gap && v["admitted"] == false).count()
    }
}
