//! Where each field of a RON file sits in its text.
//!
//! `ron` reports positions for syntax and type errors, but once a file has parsed, the values
//! carry no spans. Semantic checks (an `output_key` that is not among the outputs, a duplicate
//! tool) still have to say *where* the problem is, so a [`SourceMap`] scans the text once and
//! records the line and column of every field, keyed by its path (`runtime_contract.output_key`,
//! `tools[2].profile`). The scanner only tracks nesting, keys and sequence indices; it never
//! interprets values, so it cannot disagree with the parser about what a value means.

use std::collections::HashMap;

/// A 1-based line and column in a text file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Pos {
    pub line: usize,
    pub col: usize,
}

/// The start of a file.
impl Default for Pos {
    fn default() -> Pos {
        Pos { line: 1, col: 1 }
    }
}

impl std::fmt::Display for Pos {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}", self.line, self.col)
    }
}

/// Field path → position of the field's key (or of a sequence element's first character).
#[derive(Clone, Debug, Default)]
pub struct SourceMap {
    positions: HashMap<String, Pos>,
}

enum Frame {
    /// `( ... )` or `{ ... }`: named fields or map entries.
    Fields { base: String, key: Option<String> },
    /// `[ ... ]`: elements by index.
    Seq { base: String, index: usize, started: bool },
}

fn join_key(base: &str, key: &str) -> String {
    if base.is_empty() { key.to_string() } else { format!("{base}.{key}") }
}

impl SourceMap {
    /// Scan a RON text. Never fails: a text the scanner cannot follow simply yields fewer paths
    /// (the parser reports its syntax errors with their own positions).
    pub fn scan(text: &str) -> SourceMap {
        let chars: Vec<char> = text.chars().collect();
        let mut map = SourceMap::default();
        let mut stack: Vec<Frame> = Vec::new();
        let (mut i, mut line, mut col) = (0usize, 1usize, 1usize);

        // Advance one character, keeping line/col.
        macro_rules! bump {
            () => {{
                if chars[i] == '\n' {
                    line += 1;
                    col = 1;
                } else {
                    col += 1;
                }
                i += 1;
            }};
        }

        while i < chars.len() {
            let c = chars[i];
            let here = Pos { line, col };
            // Comments.
            if c == '/' && chars.get(i + 1) == Some(&'/') {
                while i < chars.len() && chars[i] != '\n' {
                    bump!();
                }
                continue;
            }
            if c == '/' && chars.get(i + 1) == Some(&'*') {
                let mut depth = 0usize;
                while i < chars.len() {
                    if chars[i] == '/' && chars.get(i + 1) == Some(&'*') {
                        depth += 1;
                        bump!();
                        bump!();
                    } else if chars[i] == '*' && chars.get(i + 1) == Some(&'/') {
                        depth -= 1;
                        bump!();
                        bump!();
                        if depth == 0 {
                            break;
                        }
                    } else {
                        bump!();
                    }
                }
                continue;
            }
            if c.is_whitespace() {
                bump!();
                continue;
            }
            // Inner attributes such as `#![enable(implicit_some)]`.
            if c == '#' {
                while i < chars.len() && chars[i] != ']' {
                    bump!();
                }
                if i < chars.len() {
                    bump!();
                }
                continue;
            }
            // A value starts here: note a sequence element's position.
            if let Some(Frame::Seq { base, index, started }) = stack.last_mut()
                && !matches!(c, ']' | ',')
                && !*started
            {
                *started = true;
                let path = format!("{base}[{index}]");
                map.positions.entry(path).or_insert(here);
            }
            match c {
                '"' => {
                    // A string; in a map it may be the key.
                    let start = i;
                    bump!();
                    while i < chars.len() && chars[i] != '"' {
                        if chars[i] == '\\' {
                            bump!();
                        }
                        if i < chars.len() {
                            bump!();
                        }
                    }
                    let s: String = chars[start + 1..i.min(chars.len())].iter().collect();
                    if i < chars.len() {
                        bump!();
                    }
                    map.maybe_key(&mut stack, &chars, i, &s, here);
                }
                'r' if matches!(chars.get(i + 1), Some('#') | Some('"')) => {
                    // Raw string r#"..."#.
                    let mut hashes = 0;
                    bump!();
                    while i < chars.len() && chars[i] == '#' {
                        hashes += 1;
                        bump!();
                    }
                    if i < chars.len() {
                        bump!();
                    }
                    'raw: while i < chars.len() {
                        if chars[i] == '"' {
                            let closes = (1..=hashes).all(|k| chars.get(i + k) == Some(&'#'));
                            if closes {
                                for _ in 0..=hashes {
                                    bump!();
                                }
                                break 'raw;
                            }
                        }
                        bump!();
                    }
                }
                '\'' => {
                    bump!();
                    while i < chars.len() && chars[i] != '\'' {
                        if chars[i] == '\\' {
                            bump!();
                        }
                        if i < chars.len() {
                            bump!();
                        }
                    }
                    if i < chars.len() {
                        bump!();
                    }
                }
                '(' | '{' => {
                    let base = current_path(&stack);
                    stack.push(Frame::Fields { base, key: None });
                    bump!();
                }
                '[' => {
                    let base = current_path(&stack);
                    stack.push(Frame::Seq { base, index: 0, started: false });
                    bump!();
                }
                ')' | '}' | ']' => {
                    stack.pop();
                    bump!();
                }
                ',' => {
                    match stack.last_mut() {
                        Some(Frame::Seq { index, started, .. }) => {
                            *index += 1;
                            *started = false;
                        }
                        Some(Frame::Fields { key, .. }) => *key = None,
                        None => {}
                    }
                    bump!();
                }
                c if c.is_alphabetic() || c == '_' => {
                    let start = i;
                    while i < chars.len() && (chars[i].is_alphanumeric() || chars[i] == '_') {
                        bump!();
                    }
                    let ident: String = chars[start..i].iter().collect();
                    map.maybe_key(&mut stack, &chars, i, &ident, here);
                }
                _ => bump!(),
            }
        }
        map
    }

    /// If the token just read is followed by a single `:`, it is the key of a field.
    fn maybe_key(&mut self, stack: &mut [Frame], chars: &[char], mut j: usize, key: &str, at: Pos) {
        while j < chars.len() && chars[j].is_whitespace() {
            j += 1;
        }
        let is_key = chars.get(j) == Some(&':') && chars.get(j + 1) != Some(&':');
        if !is_key {
            return;
        }
        if let Some(Frame::Fields { base, key: k }) = stack.last_mut() {
            let path = join_key(base, key);
            self.positions.entry(path).or_insert(at);
            *k = Some(key.to_string());
        }
    }

    /// The position of a field path, or of its closest recorded ancestor, or 1:1.
    pub fn pos(&self, path: &str) -> Pos {
        let mut p = path;
        loop {
            if let Some(pos) = self.positions.get(p) {
                return *pos;
            }
            match p.rfind(['.', '[']) {
                Some(cut) => p = &p[..cut],
                None => return Pos { line: 1, col: 1 },
            }
        }
    }

    /// The field whose key (or element) comes last at or before `pos`: the field a parser was
    /// reading when it stopped there.
    pub fn field_at(&self, pos: Pos) -> Option<&str> {
        self.positions
            .iter()
            .filter(|(_, p)| (p.line, p.col) <= (pos.line, pos.col))
            .max_by_key(|(path, p)| (p.line, p.col, path.len()))
            .map(|(path, _)| path.as_str())
    }

    /// Whether the exact path was seen in the text.
    pub fn has(&self, path: &str) -> bool {
        self.positions.contains_key(path)
    }
}

fn current_path(stack: &[Frame]) -> String {
    match stack.last() {
        None => String::new(),
        Some(Frame::Fields { base, key: Some(k) }) => join_key(base, k),
        Some(Frame::Fields { base, key: None }) => base.clone(),
        Some(Frame::Seq { base, index, .. }) => format!("{base}[{index}]"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_nested_fields_and_sequence_elements() {
        let text = "// a comment\nStack(\n  name: \"a\",\n  tools: [\n    (profile: \"x.ron\"),\n    (profile: \"y.ron\", worker: (intra_threads: 2)),\n  ],\n  m: {\"k\": (v: 1)},\n)\n";
        let map = SourceMap::scan(text);
        assert_eq!(map.pos("name"), Pos { line: 3, col: 3 });
        assert_eq!(map.pos("tools"), Pos { line: 4, col: 3 });
        assert_eq!(map.pos("tools[0]"), Pos { line: 5, col: 5 });
        assert_eq!(map.pos("tools[0].profile"), Pos { line: 5, col: 6 });
        assert_eq!(map.pos("tools[1].worker.intra_threads"), Pos { line: 6, col: 33 });
        assert_eq!(map.pos("m.k.v"), Pos { line: 8, col: 13 });
        // Unknown deeper paths fall back to the closest ancestor.
        assert_eq!(map.pos("tools[1].worker.cpu_pin"), map.pos("tools[1].worker"));
        assert_eq!(map.field_at(Pos { line: 6, col: 48 }), Some("tools[1].worker.intra_threads"));
        assert_eq!(map.field_at(Pos { line: 3, col: 10 }), Some("name"));
    }

    #[test]
    fn strings_and_comments_do_not_confuse_the_scanner() {
        let text = "(\n  a: \"x: [ ( , \\\" \",\n  /* b: 1 */ c: r#\"d: \"(\"#,\n  e: 'x',\n  f: Some(3),\n)";
        let map = SourceMap::scan(text);
        assert!(map.has("a") && map.has("c") && map.has("e") && map.has("f"));
        assert!(!map.has("b") && !map.has("d"));
        assert_eq!(map.pos("f"), Pos { line: 5, col: 3 });
    }
}
