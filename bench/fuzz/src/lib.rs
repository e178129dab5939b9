//! The fuzzing engine of the reliability benchmark, and the targets that need only the
//! contracts and the world: a seeded, structure-aware mutation loop over a corpus of real inputs
//! (bit flips, interesting bytes, runs deleted / duplicated / inserted, splices, extreme 8-byte
//! words, tokens of the format's own dictionary), optionally **guided by coverage**: built with
//! the `sancov` feature and LLVM's SanitizerCoverage (`-Cpasses=sancov-module
//! -Cllvm-args=-sanitizer-coverage-trace-pc-guard`, stable rustc; see `bin/fuzzcov.rs` and
//! `bench/run_all.sh`), an input that reaches code no input reached before joins the corpus, and
//! the edges reached are counted. A panic is a failure: caught, counted, its input saved.
//!
//! `drivingagent-bench fuzz` runs these targets unguided beside the heavier ones (the `llm`
//! policy, ONNX, completions, a live worker); `fuzzcov` runs these guided and reports coverage.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[cfg(feature = "sancov")]
pub mod cov;

/// xorshift64*: small, seeded, reproducible.
pub struct Rng(pub u64);

impl Rng {
    pub fn next_u64(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 { 0 } else { (self.next_u64() % n as u64) as usize }
    }
}

const INTERESTING: &[u8] = b"\x00\xff\x7f\x80\x01-09.eE\"'()[]{},:;\\\n ";

pub fn mutate(rng: &mut Rng, input: &[u8], corpus: &[Vec<u8>], dict: &[&[u8]], out: &mut Vec<u8>) {
    out.clear();
    out.extend_from_slice(input);
    let rounds = 1 + rng.below(4);
    for _ in 0..rounds {
        let len = out.len();
        match rng.below(if dict.is_empty() { 7 } else { 9 }) {
            0 if len > 0 => {
                let i = rng.below(len);
                out[i] ^= 1 << rng.below(8);
            }
            1 if len > 0 => {
                let i = rng.below(len);
                out[i] = INTERESTING[rng.below(INTERESTING.len())];
            }
            2 if len > 1 => {
                let a = rng.below(len);
                let b = (a + 1 + rng.below(16.min(len - a))).min(len);
                out.drain(a..b);
            }
            3 if len > 0 => {
                let a = rng.below(len);
                let b = (a + 1 + rng.below(32.min(len - a))).min(len);
                let run: Vec<u8> = out[a..b].to_vec();
                let at = rng.below(len + 1);
                out.splice(at..at, run);
            }
            4 => {
                let at = rng.below(len + 1);
                let n = 1 + rng.below(8);
                let bytes: Vec<u8> = (0..n).map(|_| rng.next_u64() as u8).collect();
                out.splice(at..at, bytes);
            }
            5 if !corpus.is_empty() => {
                // Splice: our head, another input's tail.
                let other = &corpus[rng.below(corpus.len())];
                let cut = rng.below(len + 1);
                let from = rng.below(other.len() + 1);
                out.truncate(cut);
                out.extend_from_slice(&other[from..]);
            }
            6 if len >= 8 => {
                // An aligned 8-byte word set to an extreme (binary formats: lengths, offsets).
                let i = rng.below(len / 8) * 8;
                let v: u64 = [0, 1, u64::MAX, u32::MAX as u64, 1 << 63, rng.next_u64()][rng.below(6)];
                out[i..i + 8].copy_from_slice(&v.to_le_bytes());
            }
            7 | 8 => {
                let tok = dict[rng.below(dict.len())];
                let at = rng.below(len + 1);
                if rng.below(2) == 0 && len > 0 {
                    // Replace a token-sized run.
                    let end = (at + tok.len()).min(len);
                    out.splice(at..end, tok.iter().copied());
                } else {
                    out.splice(at..at, tok.iter().copied());
                }
            }
            _ => {}
        }
    }
    if out.len() > 1 << 20 {
        out.truncate(1 << 20);
    }
}

#[derive(Default)]
pub struct TargetResult {
    pub execs: u64,
    pub ok: u64,
    pub errors: u64,
    pub panics: u64,
    pub distinct_errors: usize,
    pub secs: f64,
    pub crash_files: Vec<PathBuf>,
    /// Guided runs: inputs added to the corpus because they reached new code, and the edges
    /// first reached during this target.
    pub corpus_added: usize,
    pub new_edges: usize,
    /// Of those, the edges first reached in the last tenth of the executions: near zero means
    /// the target has reached what this mutator reaches from its corpus (a plateau).
    pub late_edges: usize,
}

/// Coverage guidance: how many edges have been reached so far (monotonic).
pub type Guide = fn() -> usize;

/// Run `f` on mutations of the corpus `execs` times; `f` returns Ok / Err(message). With a
/// `guide`, an input after which more edges are reached than before joins the corpus (at most
/// 10 000 added).
#[allow(clippy::too_many_arguments)]
pub fn fuzz_target(
    name: &str,
    corpus: &[Vec<u8>],
    dict: &[&[u8]],
    execs: u64,
    seed: u64,
    crashes: &Path,
    guide: Option<Guide>,
    mut f: impl FnMut(&[u8]) -> Result<(), String>,
) -> TargetResult {
    let mut rng = Rng(seed ^ 0x9e37_79b9_7f4a_7c15 ^ name.len() as u64);
    let mut r = TargetResult::default();
    let mut corpus: Vec<Vec<u8>> = corpus.to_vec();
    let mut buf = Vec::new();
    let mut errors = std::collections::HashSet::new();
    let edges0 = guide.map_or(0, |g| g());
    let mut edges = edges0;
    let mut edges_at_90 = None;
    let t0 = Instant::now();
    for i in 0..execs {
        if i == execs - execs / 10 {
            edges_at_90 = Some(edges);
        }
        let input = &corpus[rng.below(corpus.len())];
        // Every 64th input is a corpus input as it is (the parser must still take it).
        if i % 64 == 0 {
            buf.clear();
            buf.extend_from_slice(input);
        } else {
            mutate(&mut rng, input, &corpus, dict, &mut buf);
        }
        match catch_unwind(AssertUnwindSafe(|| f(&buf))) {
            Ok(Ok(())) => r.ok += 1,
            Ok(Err(e)) => {
                r.errors += 1;
                if errors.len() < 100_000 {
                    // The message's shape (digits dropped), as a rough count of distinct paths.
                    let shape: String = e.chars().filter(|c| !c.is_ascii_digit()).take(120).collect();
                    errors.insert(shape);
                }
            }
            Err(_) => {
                r.panics += 1;
                if r.crash_files.len() < 20 {
                    let p = crashes.join(format!("{name}-{i}.bin"));
                    let _ = std::fs::write(&p, &buf);
                    r.crash_files.push(p);
                }
            }
        }
        if let Some(g) = guide {
            let now = g();
            if now > edges {
                edges = now;
                if r.corpus_added < 10_000 {
                    corpus.push(buf.clone());
                    r.corpus_added += 1;
                }
            }
        }
        r.execs += 1;
    }
    r.secs = t0.elapsed().as_secs_f64();
    r.distinct_errors = errors.len();
    r.new_edges = edges - edges0;
    r.late_edges = edges - edges_at_90.unwrap_or(edges0);
    r
}

pub fn files_under(dir: &Path, ext: &str, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        if p.is_dir() {
            files_under(&p, ext, out);
        } else if p.extension().is_some_and(|x| x == ext) {
            out.push(p);
        }
    }
}

/// A contract file's text through the loader `validate` uses ([`drivingagent_schemas::check_any`]:
/// kind detection, the typed parse and the kind's own checks; the cross-file checks read the
/// files a stack names).
pub fn parse_contract(bytes: &[u8]) -> Result<(), String> {
    let text = std::str::from_utf8(bytes).map_err(|e| e.to_string())?;
    drivingagent_schemas::check_any(Path::new("fuzz.ron"), text).map(drop).map_err(|d| d.to_string())
}

/// A sample as a worker or the scheduler reads it: the header, then every tensor it names.
pub fn parse_sample(bytes: &[u8]) -> Result<(), String> {
    use drivingagent_schemas::wire::WireHeader;
    let h = WireHeader::read(bytes).map_err(|e| e.to_string())?;
    for i in 0..h.tensor_count as usize + 1 {
        // Past the count the descriptors are zeroed; reading them must still be safe.
        if i < drivingagent_schemas::wire::MAX_TENSORS {
            let _ = h.tensor(i, bytes.len()).map(|v| v.byte_offset + v.byte_len);
        }
    }
    Ok(())
}

/// Real samples: headers written by the runtime's own layout for the reference shapes.
pub fn sample_corpus() -> Vec<Vec<u8>> {
    use drivingagent_schemas::DType;
    use drivingagent_schemas::wire::{WireHeader, WireKind, layout};
    let shapes: [&[(DType, &[u64])]; 4] = [
        &[(DType::F32, &[1, 8, 64, 64]), (DType::F32, &[1, 1, 64, 64]), (DType::F32, &[1, 3])],
        &[(DType::F32, &[1, 12])],
        &[(DType::F32, &[1, 4, 8, 8]), (DType::I64, &[1])],
        &[(DType::U8, &[300])],
    ];
    let mut v = Vec::new();
    for (k, t) in shapes.iter().enumerate() {
        let (descs, payload) = layout(t);
        let mut h = WireHeader::new(if k == 1 { WireKind::Response } else { WireKind::Request }, 7, 42, 1_000_000);
        h.set_tensors(&descs);
        let head = bytemuck::bytes_of(&h).to_vec();
        let mut s = head;
        // Only the first 4 KiB of payload: the views are bounds-checked against the length.
        s.resize(std::mem::size_of::<WireHeader>() + payload.min(4096), 0x3f);
        v.push(s);
    }
    v
}

/// Words of the contract files' own format, for the mutator.
pub fn contract_dict() -> Vec<&'static [u8]> {
    vec![
        b"Some(",
        b"None",
        b"NaN",
        b"inf",
        b"-inf",
        b"1e309",
        b"-1",
        b"18446744073709551616",
        b"0x",
        b"\"\"",
        b"[]",
        b"()",
        b"((((((((((((((((((((",
        b"[[[[[[[[[[[[[[[[",
        b"name:",
        b"shape:",
        b"dtype:",
        b"tool:",
        b"latency_ms:",
        b"inputs:",
        b"outputs:",
        b"Fixed(",
        b"Symbolic(",
        b"F32",
        b"I64",
        b"#![enable(implicit_some)]",
        b"/*",
        b"//",
        b"r#\"",
        b"'\\u{0}'",
        b"\xc3\x28",
        b"\xf0\x9f\x92\xa9",
    ]
}

/// Words of the nuScenes tables, for the mutator.
pub fn nuscenes_dict() -> Vec<&'static [u8]> {
    vec![
        b"\"token\"",
        b"\"\"",
        b"null",
        b"[]",
        b"{}",
        b"NaN",
        b"1e309",
        b"-1",
        b"\"prev\"",
        b"\"next\"",
        b"\"scene_token\"",
    ]
}

/// The nuScenes target: a dataset written from one scene, its tables as the corpus; each
/// input is written over one table in turn and the dataset opened through the loader (file
/// based: ~200 executions a second). Returns (corpus size line, result).
pub fn fuzz_nuscenes(
    dir: &Path,
    execs: u64,
    seed: u64,
    crashes: &Path,
    guide: Option<Guide>,
) -> Result<(String, TargetResult), String> {
    let nus = dir.join("nuscenes");
    let _ = std::fs::remove_dir_all(&nus);
    let specs = vec![drivingagent_world::scene::scene(drivingagent_world::scene::Split::Val, 0)];
    let root = nus.join("seed");
    let tables =
        drivingagent_world::nuscenes::write_dataset(&root, &specs).map_err(|e| format!("nuScenes fixture: {e}"))?;
    let mut names: Vec<String> = std::fs::read_dir(&tables)
        .map_err(|e| e.to_string())?
        .flatten()
        .filter(|e| e.path().extension().is_some_and(|x| x == "json"))
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    let corpus: Vec<Vec<u8>> = names.iter().map(|n| std::fs::read(tables.join(n)).unwrap_or_default()).collect();
    let work = nus.join("work");
    copy_dir(&root, &work).map_err(|e| e.to_string())?;
    let work_tables = drivingagent_world::nuscenes::table_folder(&work).map_err(|e| e.to_string())?;
    let dict = nuscenes_dict();
    let mut k = 0usize;
    let res = fuzz_target("nuscenes", &corpus, &dict, execs, seed, crashes, guide, |b| {
        // Which table this input came from is unknown after a splice: write it over one of them in turn.
        let name = &names[k % names.len()];
        k += 1;
        let _ = std::fs::write(work_tables.join(name), b);
        let r = drivingagent_world::nuscenes::NuScenesSource::open(&work).map(drop).map_err(|e| e.to_string());
        let _ = std::fs::write(work_tables.join(name), &corpus[names.iter().position(|n| n == name).unwrap_or(0)]);
        r
    });
    let _ = std::fs::remove_dir_all(&nus);
    Ok((format!("{} tables of a written dataset", names.len()), res))
}

/// The contract files under `schemas/examples` and `tests/fixtures` (run from the repository root).
pub fn contract_corpus() -> Vec<Vec<u8>> {
    let mut files = Vec::new();
    files_under(Path::new("schemas/examples"), "ron", &mut files);
    files_under(Path::new("tests/fixtures"), "ron", &mut files);
    files.sort();
    files.iter().filter_map(|f| std::fs::read(f).ok()).collect()
}

pub fn copy_dir(from: &Path, to: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(to)?;
    for e in std::fs::read_dir(from)? {
        let e = e?;
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()))?;
        } else {
            std::fs::copy(&p, to.join(e.file_name()))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    static REACHED: AtomicUsize = AtomicUsize::new(0);
    fn reached() -> usize {
        REACHED.load(Ordering::Relaxed)
    }

    #[test]
    fn an_input_that_reaches_new_code_joins_the_corpus_and_a_panic_is_caught_and_saved() {
        let dir = tempfile::tempdir().unwrap();
        let seen = std::sync::Mutex::new(std::collections::HashSet::new());
        // "Code" = the first byte's value: each new one is a new edge.
        let r = fuzz_target("t", &[b"ab".to_vec()], &[], 3000, 7, dir.path(), Some(reached), |b| {
            if let Some(&c) = b.first()
                && seen.lock().unwrap().insert(c)
            {
                REACHED.fetch_add(1, Ordering::Relaxed);
            }
            if b.starts_with(b"\xff\xff") {
                panic!("found it");
            }
            if b.len() > 2 { Err(format!("{} bytes", b.len())) } else { Ok(()) }
        });
        assert_eq!(r.execs, 3000);
        assert_eq!(r.new_edges, seen.lock().unwrap().len());
        assert!(r.late_edges <= r.new_edges);
        assert!(r.corpus_added > 10 && r.corpus_added <= r.new_edges, "{} added", r.corpus_added);
        assert_eq!(r.ok + r.errors + r.panics, 3000);
        assert!(r.panics > 0, "the seeded run finds the planted panic");
        assert_eq!(r.crash_files.len() as u64, r.panics.min(20));
        for f in &r.crash_files {
            assert!(std::fs::read(f).unwrap().starts_with(b"\xff\xff"));
        }
    }
}
