//! Reading contract files: parse RON with positions, then run each type's own checks.

use std::path::{Path, PathBuf};

use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::diag::{Checker, Diagnostic, Diagnostics};
use crate::source::{Pos, SourceMap};
use crate::{AgentToolProfile, Blueprint, DesignSpec, LatencyTable, SchedulePlan, Stack};

/// The RON dialect of every contract file: `Option` fields may be written without `Some(..)`.
pub fn ron_options() -> ron::Options {
    ron::Options::default().with_default_extension(ron::extensions::Extensions::IMPLICIT_SOME)
}

/// Serialise a contract value in the same dialect, pretty-printed.
pub fn to_ron<T: Serialize>(value: &T) -> Result<String, ron::Error> {
    ron_options().to_string_pretty(value, ron::ser::PrettyConfig::default().struct_names(true))
}

/// A contract type that knows its own file-local checks.
pub trait Contract: DeserializeOwned {
    /// The struct name a file of this kind starts with (`Stack(`).
    const KIND: &'static str;
    fn check(&self, cx: &mut Checker);
}

macro_rules! contract {
    ($t:ty, $name:literal) => {
        impl Contract for $t {
            const KIND: &'static str = $name;
            fn check(&self, cx: &mut Checker) {
                <$t>::check(self, cx)
            }
        }
    };
}
contract!(AgentToolProfile, "AgentToolProfile");
contract!(Blueprint, "Blueprint");
contract!(LatencyTable, "LatencyTable");
contract!(SchedulePlan, "SchedulePlan");
contract!(Stack, "Stack");
contract!(DesignSpec, "DesignSpec");

/// A parsed file with its text positions, for checks that span several files.
#[derive(Clone, Debug)]
pub struct Loaded<T> {
    pub path: PathBuf,
    pub value: T,
    pub map: SourceMap,
}

impl<T> Loaded<T> {
    pub fn checker<'a>(&'a self, found: &'a mut Diagnostics) -> Checker<'a> {
        Checker { file: &self.path, map: &self.map, found }
    }
}

fn whole_file(path: &Path, pos: Pos, message: String) -> Diagnostics {
    Diagnostics(vec![Diagnostic { file: path.to_path_buf(), pos, field: String::new(), message }])
}

/// Parse a text as contract `T` (no semantic checks). Syntax and type errors carry ron's
/// position and, where the scanner knows it, the field being read.
pub fn parse_str<T: Contract>(path: &Path, text: &str) -> Result<Loaded<T>, Diagnostics> {
    let map = SourceMap::scan(text);
    match ron_options().from_str::<T>(text) {
        Ok(value) => Ok(Loaded { path: path.to_path_buf(), value, map }),
        Err(e) => {
            let pos = Pos { line: e.span.start.line, col: e.span.start.col };
            let field = map.field_at(pos).unwrap_or_default().to_string();
            Err(Diagnostics(vec![Diagnostic {
                file: path.to_path_buf(),
                pos,
                field,
                message: format!("cannot read {}: {}", T::KIND, e.code),
            }]))
        }
    }
}

/// Read, parse and check one file of kind `T`. Returns every problem found.
pub fn load<T: Contract>(path: &Path) -> Result<Loaded<T>, Diagnostics> {
    let (loaded, found) = load_lenient::<T>(path);
    match loaded {
        Some(l) => found.into_result(l),
        None => Err(found),
    }
}

/// Read, parse and check one file, keeping the value when it parsed even if its checks found
/// problems, so that checks across files can still run and report theirs too.
pub fn load_lenient<T: Contract>(path: &Path) -> (Option<Loaded<T>>, Diagnostics) {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) => return (None, whole_file(path, Pos { line: 1, col: 1 }, format!("cannot read file: {e}"))),
    };
    check_str_lenient::<T>(path, &text)
}

/// Parse and check a text as contract `T` (its own checks; none across files).
pub fn check_str<T: Contract>(path: &Path, text: &str) -> Result<Loaded<T>, Diagnostics> {
    let (loaded, found) = check_str_lenient::<T>(path, text);
    match loaded {
        Some(l) => found.into_result(l),
        None => Err(found),
    }
}

fn check_str_lenient<T: Contract>(path: &Path, text: &str) -> (Option<Loaded<T>>, Diagnostics) {
    match parse_str::<T>(path, text) {
        Err(d) => (None, d),
        Ok(loaded) => {
            let mut found = Diagnostics::default();
            loaded.value.check(&mut loaded.checker(&mut found));
            (Some(loaded), found)
        }
    }
}

/// A contract file's text as the kind it starts with: kind detection, that kind's typed parse
/// and its own checks (checks across files need the files it names: `validate` adds them).
/// What `validate` does first for every file, and what the fuzzer feeds.
pub fn check_any(path: &Path, text: &str) -> Result<FileKind, Diagnostics> {
    let kind = detect_kind(path, text)?;
    match kind {
        FileKind::Stack => check_str::<Stack>(path, text).map(drop)?,
        FileKind::Profile => check_str::<AgentToolProfile>(path, text).map(drop)?,
        FileKind::Blueprint => check_str::<Blueprint>(path, text).map(drop)?,
        FileKind::LatencyTable => check_str::<LatencyTable>(path, text).map(drop)?,
        FileKind::Plan => check_str::<SchedulePlan>(path, text).map(drop)?,
        FileKind::DesignSpec => check_str::<DesignSpec>(path, text).map(drop)?,
    }
    Ok(kind)
}

/// The kinds of contract file, told apart by the struct name the file starts with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FileKind {
    Profile,
    Blueprint,
    LatencyTable,
    Plan,
    Stack,
    DesignSpec,
}

impl FileKind {
    pub const ALL: [FileKind; 6] = [
        FileKind::Profile,
        FileKind::Blueprint,
        FileKind::LatencyTable,
        FileKind::Plan,
        FileKind::Stack,
        FileKind::DesignSpec,
    ];

    pub fn struct_name(self) -> &'static str {
        match self {
            FileKind::Profile => AgentToolProfile::KIND,
            FileKind::Blueprint => Blueprint::KIND,
            FileKind::LatencyTable => LatencyTable::KIND,
            FileKind::Plan => SchedulePlan::KIND,
            FileKind::Stack => Stack::KIND,
            FileKind::DesignSpec => DesignSpec::KIND,
        }
    }
}

/// Tell a contract file's kind from its first identifier (after comments and attributes).
pub fn detect_kind(path: &Path, text: &str) -> Result<FileKind, Diagnostics> {
    let mut rest = text;
    loop {
        rest = rest.trim_start();
        if let Some(r) = rest.strip_prefix("//") {
            rest = r.split_once('\n').map_or("", |(_, after)| after);
        } else if let Some(r) = rest.strip_prefix("/*") {
            rest = r.split_once("*/").map_or("", |(_, after)| after);
        } else if rest.starts_with("#!") {
            rest = rest.split_once(']').map_or("", |(_, after)| after);
        } else {
            break;
        }
    }
    let ident: String = rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
    FileKind::ALL.into_iter().find(|k| k.struct_name() == ident).ok_or_else(|| {
        let offset = text.len() - rest.len();
        let line = text[..offset].matches('\n').count() + 1;
        let col = offset - text[..offset].rfind('\n').map_or(0, |i| i + 1) + 1;
        let names: Vec<String> = FileKind::ALL.iter().map(|k| format!("`{}(`", k.struct_name())).collect();
        whole_file(
            path,
            Pos { line, col },
            format!(
                "cannot tell what kind of contract this is{}: start it with one of {}",
                if ident.is_empty() { String::new() } else { format!(" (`{ident}`)") },
                names.join(", ")
            ),
        )
    })
}
