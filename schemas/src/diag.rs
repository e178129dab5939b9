//! Problems found in contract files, each with the file, line, column and field at fault.

use std::fmt;
use std::path::{Path, PathBuf};

use crate::source::{Pos, SourceMap};

/// One problem in one file.
#[derive(Clone, Debug, PartialEq)]
pub struct Diagnostic {
    pub file: PathBuf,
    pub pos: Pos,
    /// The field path at fault (`runtime_contract.output_key`), empty for whole-file problems.
    pub field: String,
    pub message: String,
}

impl fmt::Display for Diagnostic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}: ", self.file.display(), self.pos)?;
        if !self.field.is_empty() {
            write!(f, "`{}`: ", self.field)?;
        }
        write!(f, "{}", self.message)
    }
}

/// Every problem found while loading or checking; loading stops only when a file cannot be read
/// or parsed, so a user sees all semantic problems at once.
#[derive(Clone, Debug, Default, PartialEq, thiserror::Error)]
pub struct Diagnostics(pub Vec<Diagnostic>);

impl fmt::Display for Diagnostics {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, d) in self.0.iter().enumerate() {
            if i > 0 {
                writeln!(f)?;
            }
            write!(f, "{d}")?;
        }
        Ok(())
    }
}

impl Diagnostics {
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
    pub fn len(&self) -> usize {
        self.0.len()
    }
    pub fn iter(&self) -> impl Iterator<Item = &Diagnostic> {
        self.0.iter()
    }
    pub fn extend(&mut self, other: Diagnostics) {
        self.0.extend(other.0);
    }
    /// `Ok(value)` when nothing was found, else all problems.
    pub fn into_result<T>(self, value: T) -> Result<T, Diagnostics> {
        if self.0.is_empty() { Ok(value) } else { Err(self) }
    }
}

/// Collects problems for one file, turning field paths into positions.
pub struct Checker<'a> {
    pub file: &'a Path,
    pub map: &'a SourceMap,
    pub found: &'a mut Diagnostics,
}

impl Checker<'_> {
    pub fn error(&mut self, field: impl Into<String>, message: impl Into<String>) {
        let field = field.into();
        self.found.0.push(Diagnostic {
            file: self.file.to_path_buf(),
            pos: self.map.pos(&field),
            field,
            message: message.into(),
        });
    }

    /// Report each name that occurs more than once in `names` (at `list[i]`).
    pub fn no_duplicates<'n>(&mut self, list: &str, what: &str, names: impl IntoIterator<Item = &'n str>) {
        let mut seen: Vec<&str> = Vec::new();
        for (i, n) in names.into_iter().enumerate() {
            if seen.contains(&n) {
                self.error(format!("{list}[{i}]"), format!("duplicate {what} `{n}`"));
            } else {
                seen.push(n);
            }
        }
    }

    /// A name that appears in generated service names and file names: `[A-Za-z0-9_-]+`.
    pub fn identifier(&mut self, field: &str, what: &str, value: &str) {
        if value.is_empty() {
            self.error(field, format!("{what} must not be empty"));
        } else if !value.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') {
            self.error(field, format!("{what} `{value}` may hold only letters, digits, `_` and `-`"));
        }
    }

    pub fn finite_non_negative(&mut self, field: &str, what: &str, value: f64) {
        if !value.is_finite() || value < 0.0 {
            self.error(field, format!("{what} must be a finite number ≥ 0, got {value}"));
        }
    }
}
