//! The blueprint: the white-box interface of a host stack (paper §3.1) — its modules, the
//! attachment points where a tool may read or write intermediate state, and the cache fields.

use serde::{Deserialize, Serialize};

use crate::diag::Checker;
use crate::profile::list;
use crate::tensor::{DType, Shape};

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Blueprint {
    pub name: String,
    pub host_architecture: String,
    /// Fields the sensor stream provides each frame (they need no producing module).
    pub stream_fields: Vec<String>,
    pub cache_fields: Vec<CacheField>,
    #[serde(default)]
    pub meta_fields: Vec<MetaField>,
    pub attachment_points: Vec<AttachmentPoint>,
    pub modules: Vec<Module>,
}

/// A named tensor in the memory bank.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CacheField {
    pub name: String,
    pub dtype: DType,
    pub shape: Shape,
    #[serde(default)]
    pub description: String,
}

/// A named semantic (non-tensor) value, e.g. raw VLM labels.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MetaField {
    pub name: String,
    #[serde(default)]
    pub description: String,
}

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AttachmentPoint {
    pub name: String,
    /// Fields a tool attached here may read.
    pub readable: Vec<String>,
    /// Fields a tool attached here may (re)write before downstream modules consume them.
    #[serde(default)]
    pub writable: Vec<String>,
    #[serde(default)]
    pub description: String,
}

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Module {
    pub name: String,
    pub consumes: Vec<String>,
    pub produces: Vec<String>,
    #[serde(default)]
    pub description: String,
}

impl Blueprint {
    pub fn cache_field(&self, name: &str) -> Option<&CacheField> {
        self.cache_fields.iter().find(|f| f.name == name)
    }

    pub fn attachment_point(&self, name: &str) -> Option<&AttachmentPoint> {
        self.attachment_points.iter().find(|a| a.name == name)
    }

    /// The module producing a field, if any.
    pub fn producer_of(&self, field: &str) -> Option<&Module> {
        self.modules.iter().find(|m| m.produces.iter().any(|p| p == field))
    }

    fn declares(&self, field: &str) -> bool {
        self.cache_field(field).is_some() || self.meta_fields.iter().any(|m| m.name == field)
    }

    pub fn check(&self, cx: &mut Checker) {
        cx.no_duplicates("cache_fields", "cache field", self.cache_fields.iter().map(|f| f.name.as_str()));
        cx.no_duplicates("modules", "module", self.modules.iter().map(|m| m.name.as_str()));
        cx.no_duplicates(
            "attachment_points",
            "attachment point",
            self.attachment_points.iter().map(|a| a.name.as_str()),
        );
        for (i, f) in self.stream_fields.iter().enumerate() {
            if !self.declares(f) {
                cx.error(
                    format!("stream_fields[{i}]"),
                    format!("stream field `{f}` is not a declared cache or meta field"),
                );
            }
        }
        for (mi, m) in self.modules.iter().enumerate() {
            for (k, f) in m.produces.iter().enumerate() {
                if !self.declares(f) {
                    cx.error(
                        format!("modules[{mi}].produces[{k}]"),
                        format!("module `{}` produces undeclared field `{f}`", m.name),
                    );
                }
                if let Some(first) = self.modules[..mi].iter().find(|o| o.produces.contains(f)) {
                    cx.error(
                        format!("modules[{mi}].produces[{k}]"),
                        format!("field `{f}` is produced by both `{}` and `{}`", first.name, m.name),
                    );
                }
            }
            for (k, f) in m.consumes.iter().enumerate() {
                if !self.declares(f) {
                    cx.error(
                        format!("modules[{mi}].consumes[{k}]"),
                        format!("module `{}` consumes undeclared field `{f}`", m.name),
                    );
                } else if !self.stream_fields.contains(f) && self.producer_of(f).is_none() {
                    cx.error(
                        format!("modules[{mi}].consumes[{k}]"),
                        format!(
                            "input field `{f}` of module `{}` is produced by no module and is not a stream field (stream fields: {})",
                            m.name,
                            list(self.stream_fields.iter().map(String::as_str))
                        ),
                    );
                }
            }
        }
        for (ai, a) in self.attachment_points.iter().enumerate() {
            for (list_name, fields) in [("readable", &a.readable), ("writable", &a.writable)] {
                for (k, f) in fields.iter().enumerate() {
                    if !self.declares(f) {
                        cx.error(
                            format!("attachment_points[{ai}].{list_name}[{k}]"),
                            format!("attachment point `{}` lists undeclared field `{f}`", a.name),
                        );
                    }
                }
            }
        }
    }
}
