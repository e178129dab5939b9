//! Coverage-guided fuzzing of the parsers that need only the contracts and the world: contract
//! files, wire samples, nuScenes tables. Built by `bench/run_all.sh` with SanitizerCoverage (see
//! the crate's doc); writes a markdown table (edges reached) for the report and a CSV.
//!
//!     fuzzcov --execs N --seed S --out fuzzcov.md --csv fuzzcov.csv --data DIR

use std::path::PathBuf;

use drivingagent_fuzz::{
    TargetResult, contract_corpus, contract_dict, cov, fuzz_nuscenes, fuzz_target, parse_contract, parse_sample,
    sample_corpus,
};

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned()
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let execs: u64 = arg(&args, "--execs").and_then(|v| v.parse().ok()).unwrap_or(10_000);
    let seed: u64 = arg(&args, "--seed").and_then(|v| v.parse().ok()).unwrap_or(1);
    let out = PathBuf::from(arg(&args, "--out").unwrap_or_else(|| "fuzzcov.md".into()));
    let csv_path = PathBuf::from(arg(&args, "--csv").unwrap_or_else(|| "fuzzcov.csv".into()));
    let data = PathBuf::from(arg(&args, "--data").unwrap_or_else(|| ".".into()));
    let crashes = data.join("fuzz").join("crashes");
    std::fs::create_dir_all(&crashes).expect("crash folder");
    // Panics are counted, not printed (each one's input is saved).
    std::panic::set_hook(Box::new(|_| {}));
    let guide = Some(cov::reached as fn() -> usize);
    let at_start = cov::reached();
    let mut rows: Vec<(&str, String, TargetResult)> = Vec::new();

    let corpus = contract_corpus();
    if corpus.is_empty() {
        eprintln!("error: no contract files under schemas/examples (run from the repository root)");
        std::process::exit(2);
    }
    let dict = contract_dict();
    let n = corpus.len();
    rows.push((
        "contract files",
        format!("{n} files"),
        fuzz_target("cov-contracts", &corpus, &dict, execs, seed, &crashes, guide, parse_contract),
    ));
    let corpus = sample_corpus();
    rows.push((
        "wire header + tensor views",
        format!("{} samples", corpus.len()),
        fuzz_target("cov-wire", &corpus, &[], execs, seed, &crashes, guide, parse_sample),
    ));
    match fuzz_nuscenes(&data.join("fuzz"), (execs / 100).max(100), seed, &crashes, guide) {
        Ok((line, r)) => rows.push(("nuScenes tables", line, r)),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    }

    let total = cov::total();
    let reached = cov::reached();
    let mut md = format!(
        "#### Coverage-guided\n\n`fuzzcov --execs {execs} --seed {seed}`, built with LLVM's SanitizerCoverage on stable rustc (`-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-trace-pc-guard`, callbacks in `bench/fuzz/src/cov.rs`): an input that reaches an edge no input reached before joins the corpus. **Edges reached: {reached} of {total} instrumented in the binary ({:.1} %)** — the denominator is every crate linked in (serde, ron, serde_json, nalgebra, …), most of it code these parsers never call; {at_start} were reached by start-up before the first input.\n\nA target whose last tenth of executions found (almost) no new edge has reached what this mutator reaches from its corpus.\n\n| target | seed corpus | executions | accepted | rejected with an error | new edges | of them in the last 10 % of executions | inputs added to the corpus | panics | execs/s |\n|---|---|---|---|---|---|---|---|---|---|\n",
        100.0 * reached as f64 / total.max(1) as f64
    );
    let mut csv = String::from("target,execs,ok,errors,new_edges,late_edges,corpus_added,panics,secs\n");
    let mut panics = 0;
    for (name, corpus, r) in &rows {
        panics += r.panics;
        md += &format!(
            "| {name} | {corpus} | {} | {} | {} | {} | {} | {} | {} | {:.0} |\n",
            r.execs,
            r.ok,
            r.errors,
            r.new_edges,
            r.late_edges,
            r.corpus_added,
            if r.panics > 0 { format!("**{}**", r.panics) } else { "0".into() },
            r.execs as f64 / r.secs.max(1e-9)
        );
        csv += &format!(
            "\"{name}\",{},{},{},{},{},{},{},{:.2}\n",
            r.execs, r.ok, r.errors, r.new_edges, r.late_edges, r.corpus_added, r.panics, r.secs
        );
        for c in &r.crash_files {
            md += &format!("\n- crash input: `{}`", c.display());
        }
    }
    md += &format!(
        "\nEdges reached in all: {reached} of {total}. {}\n",
        if panics == 0 { "Zero panics." } else { "**Panics found**: each input above must become a regression test." }
    );
    std::fs::write(&out, md).expect("write the markdown");
    std::fs::write(&csv_path, csv).expect("write the CSV");
    println!("fuzzcov: {reached} of {total} edges reached, {panics} panic(s)");
    if panics > 0 {
        std::process::exit(1);
    }
}
