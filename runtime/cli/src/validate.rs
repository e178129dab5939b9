//! `drivingagent validate <file|dir>...`: check contract files and report every problem.

use std::path::{Path, PathBuf};

use drivingagent_nn::OnnxInspector;
use drivingagent_schemas::check::check_profile_model;
use drivingagent_schemas::{
    AgentToolProfile, Blueprint, Diagnostic, Diagnostics, FileKind, LatencyTable, SchedulePlan, detect_kind, load,
    load_stack,
};

/// What validation found: the files that passed (with their kind) and every problem.
#[derive(Debug, Default)]
pub struct Report {
    pub ok: Vec<(PathBuf, FileKind)>,
    pub problems: Vec<Diagnostic>,
}

/// Every `.ron` file under `path` (or `path` itself), in a stable order.
fn ron_files(path: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    if path.is_dir() {
        let mut entries: Vec<PathBuf> =
            std::fs::read_dir(path)?.map(|e| e.map(|e| e.path())).collect::<Result<_, _>>()?;
        entries.sort();
        for e in entries {
            if e.is_dir() || e.extension().is_some_and(|x| x == "ron") {
                ron_files(&e, out)?;
            }
        }
    } else {
        out.push(path.to_path_buf());
    }
    Ok(())
}

fn check_file(path: &Path) -> Result<FileKind, Diagnostics> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        Diagnostics(vec![Diagnostic {
            file: path.to_path_buf(),
            pos: Default::default(),
            field: String::new(),
            message: format!("cannot read file: {e}"),
        }])
    })?;
    let kind = detect_kind(path, &text)?;
    match kind {
        FileKind::Stack => load_stack(path, Some(&OnnxInspector)).map(drop)?,
        FileKind::Profile => {
            let p = load::<AgentToolProfile>(path)?;
            let mut found = Diagnostics::default();
            check_profile_model(&p, &OnnxInspector, &mut found);
            found.into_result(())?
        }
        FileKind::Blueprint => load::<Blueprint>(path).map(drop)?,
        FileKind::LatencyTable => load::<LatencyTable>(path).map(drop)?,
        FileKind::Plan => load::<SchedulePlan>(path).map(drop)?,
    }
    Ok(kind)
}

/// Validate files and folders (recursively, `.ron` files). A stack is checked with every file
/// it names, and each profile against its ONNX model. A problem found twice (a profile on its
/// own and through its stack) is reported once.
pub fn validate(paths: &[PathBuf]) -> Report {
    let mut report = Report::default();
    for root in paths {
        let mut files = Vec::new();
        if !root.exists() {
            report.problems.push(Diagnostic {
                file: root.clone(),
                pos: Default::default(),
                field: String::new(),
                message: "no such file or folder".into(),
            });
            continue;
        }
        if let Err(e) = ron_files(root, &mut files) {
            report.problems.push(Diagnostic {
                file: root.clone(),
                pos: Default::default(),
                field: String::new(),
                message: format!("cannot list: {e}"),
            });
        }
        for f in files {
            match check_file(&f) {
                Ok(kind) => report.ok.push((f, kind)),
                Err(d) => {
                    for p in d.0 {
                        if !report.problems.contains(&p) {
                            report.problems.push(p);
                        }
                    }
                }
            }
        }
    }
    report
}
