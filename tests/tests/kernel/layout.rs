//! The layout shows the layering (README, "Architecture"): every crate lives in the folder its
//! name ends with, and its dependencies on our crates are exactly the ones the README's table
//! lists — so a new upward or sideways edge fails here before it lands.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Command;

/// The README's crate table: crate → its normal (non-dev) dependencies among our crates.
const GRAPH: &[(&str, &[&str])] = &[
    ("drivingagent-schemas", &[]),
    ("drivingagent-world", &[]),
    ("drivingagent-runtime", &["drivingagent-schemas"]),
    ("drivingagent-nn", &["drivingagent-schemas"]),
    ("drivingagent-stack", &["drivingagent-world", "drivingagent-nn", "drivingagent-schemas"]),
    ("drivingagent-scheduler", &["drivingagent-runtime", "drivingagent-schemas"]),
    ("drivingagent-learn", &["drivingagent-scheduler", "drivingagent-nn", "drivingagent-schemas"]),
    ("drivingagent-designer", &["drivingagent-stack", "drivingagent-world", "drivingagent-nn", "drivingagent-schemas"]),
    (
        "drivingagent-runner",
        &[
            "drivingagent-designer",
            "drivingagent-learn",
            "drivingagent-scheduler",
            "drivingagent-stack",
            "drivingagent-world",
            "drivingagent-nn",
            "drivingagent-runtime",
            "drivingagent-schemas",
        ],
    ),
    ("drivingagent-tests", &["drivingagent-nn", "drivingagent-schemas"]),
    ("drivingagent-fuzz", &["drivingagent-world", "drivingagent-schemas"]),
    ("drivingagent-zenoh", &["drivingagent-runtime", "drivingagent-schemas"]),
    ("drivingagent-bridge", &["drivingagent-runtime", "drivingagent-schemas"]),
    (
        "drivingagent-bench",
        &[
            "drivingagent-fuzz",
            "drivingagent-runner",
            "drivingagent-designer",
            "drivingagent-learn",
            "drivingagent-scheduler",
            "drivingagent-stack",
            "drivingagent-world",
            "drivingagent-nn",
            "drivingagent-runtime",
            "drivingagent-schemas",
        ],
    ),
];

fn metadata() -> serde_json::Value {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args(["metadata", "--format-version", "1", "--no-deps", "--offline"])
        .current_dir(&root)
        .output()
        .expect("cargo metadata runs");
    assert!(out.status.success(), "cargo metadata: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("cargo metadata prints JSON")
}

#[test]
fn each_crate_lives_in_the_folder_its_name_ends_with_and_depends_only_downwards() {
    let meta = metadata();
    let expected: BTreeMap<&str, BTreeSet<&str>> =
        GRAPH.iter().map(|(k, v)| (*k, v.iter().copied().collect())).collect();
    let mut seen = BTreeSet::new();
    for p in meta["packages"].as_array().expect("packages") {
        let name = p["name"].as_str().unwrap();
        seen.insert(name.to_string());
        let manifest = Path::new(p["manifest_path"].as_str().unwrap());
        let folder = manifest.parent().and_then(|d| d.file_name()).and_then(|f| f.to_str()).unwrap();
        assert_eq!(
            name.strip_prefix("drivingagent-"),
            Some(folder),
            "crate `{name}` lives in `{}`: its folder must be named after it",
            manifest.parent().unwrap().display()
        );
        let ours: BTreeSet<&str> = p["dependencies"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| d["kind"].is_null() && d["name"].as_str().is_some_and(|n| n.starts_with("drivingagent-")))
            .map(|d| d["name"].as_str().unwrap())
            .collect();
        let Some(want) = expected.get(name) else {
            panic!("crate `{name}` is not in the README's crate table (tests/tests/kernel/layout.rs GRAPH)")
        };
        assert_eq!(&ours, want, "crate `{name}`: its dependencies on our crates differ from the README's table");
    }
    for (name, _) in GRAPH {
        assert!(seen.contains(*name), "the table names `{name}`, which is not in the workspace");
    }
}

#[test]
fn the_table_is_a_layering_no_crate_reaches_one_that_reaches_it() {
    // Depth-first: a cycle in the table (and so in the allowed graph) fails here.
    fn visit<'a>(n: &'a str, path: &mut Vec<&'a str>) {
        assert!(!path.contains(&n), "dependency cycle: {} -> {n}", path.join(" -> "));
        path.push(n);
        for d in GRAPH.iter().find(|(k, _)| *k == n).map_or(&[][..], |(_, v)| *v) {
            visit(d, path);
        }
        path.pop();
    }
    for (n, _) in GRAPH {
        visit(n, &mut Vec::new());
    }
}
