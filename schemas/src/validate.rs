//! `drivingagent validate <file|dir>...`: check contract files and report every problem.
//! Profiles are checked against their models through a [`ModelInspector`] (the binary passes
//! the ONNX one from `drivingagent-nn`), so this crate stays free of any model format.

use std::path::{Path, PathBuf};

use crate::check::{ModelInspector, check_profile_model, load_stack};
use crate::{AgentToolProfile, Diagnostic, Diagnostics, FileKind, check_any, check_str};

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

fn check_file(path: &Path, inspector: &dyn ModelInspector) -> Result<FileKind, Diagnostics> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        Diagnostics(vec![Diagnostic {
            file: path.to_path_buf(),
            pos: Default::default(),
            field: String::new(),
            message: format!("cannot read file: {e}"),
        }])
    })?;
    // The file on its own, then what needs the files it names.
    let kind = check_any(path, &text)?;
    match kind {
        FileKind::Stack => load_stack(path, Some(inspector)).map(drop)?,
        FileKind::Profile => {
            let p = check_str::<AgentToolProfile>(path, &text)?;
            let mut found = Diagnostics::default();
            check_profile_model(&p, inspector, &mut found);
            found.into_result(())?
        }
        FileKind::Blueprint | FileKind::LatencyTable | FileKind::Plan | FileKind::DesignSpec => {}
    }
    Ok(kind)
}

/// Validate files and folders (recursively, `.ron` files). A stack is checked with every file
/// it names, and each profile against its ONNX model. A problem found twice (a profile on its
/// own and through its stack) is reported once.
pub fn validate(paths: &[PathBuf], inspector: &dyn ModelInspector) -> Report {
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
            match check_file(&f, inspector) {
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
