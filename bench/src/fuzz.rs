//! Hostile input, fuzzed: the seeded, structure-aware mutation loop of `drivingagent-fuzz`
//! (here unguided; `fuzzcov` runs the contract, wire and nuScenes targets again guided by
//! coverage, in an instrumented build) over a corpus of real inputs, for each parser that takes
//! bytes from outside: every contract file kind
//! (the loader `validate` uses), the wire header and tensor views of a sample (frames, outputs),
//! nuScenes JSON tables (the loader, from a folder), the `llm` policy's and the design agent's
//! model answers, ONNX
//! inspection / import of a corrupt model file, completion messages as a client reads them, and
//! commands sent to a live worker process (each one waited for: exactly one reply, the same
//! worker process throughout). A panic is a failure: it is caught, counted, and its input saved
//! under `data/fuzz/crashes/` to become a regression test.

use std::path::{Path, PathBuf};
use std::time::Instant;

use bytemuck::Zeroable as _;
use drivingagent_fuzz::{
    Rng, TargetResult, contract_corpus, contract_dict, files_under, fuzz_nuscenes, fuzz_target, parse_contract,
    parse_sample, sample_corpus,
};

pub struct Opts {
    pub out: PathBuf,
    pub data: PathBuf,
    /// Executions per in-memory target (file-based targets run a hundredth of it).
    pub execs: u64,
    pub seed: u64,
}

pub fn bench(o: &Opts) -> anyhow::Result<()> {
    let prev = std::panic::take_hook();
    // Panics are counted, not printed (each one's input is saved).
    std::panic::set_hook(Box::new(|_| {}));
    let result = run_all(o);
    std::panic::set_hook(prev);
    result
}

fn run_all(o: &Opts) -> anyhow::Result<()> {
    let dir = o.data.join("fuzz");
    let crashes = dir.join("crashes");
    std::fs::create_dir_all(&crashes)?;
    std::fs::create_dir_all(&o.out)?;
    let mut rows: Vec<(&str, String, TargetResult)> = Vec::new();

    // 1. Contract files.
    let corpus = contract_corpus();
    anyhow::ensure!(!corpus.is_empty(), "no contract files under schemas/examples (run from the repository root)");
    let dict = contract_dict();
    rows.push((
        "contract files (6 kinds, `validate`'s loader)",
        format!("{} files under schemas/examples", corpus.len()),
        fuzz_target("contracts", &corpus, &dict, o.execs, o.seed, &crashes, None, parse_contract),
    ));

    // 2. Wire samples.
    let corpus = sample_corpus();
    rows.push((
        "wire header + tensor views of a sample",
        format!("{} samples laid out by the runtime", corpus.len()),
        fuzz_target("wire", &corpus, &[], o.execs, o.seed, &crashes, None, parse_sample),
    ));

    // 3. The llm policy's answers.
    let tools: Vec<String> = ["henet-backbone", "henet-planner", "longtail-proposer", "knowledge-retrieval"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let corpus: Vec<Vec<u8>> = [
        r#"{"tools":[{"tool":"henet-backbone","action":"refresh","period_frames":1},{"tool":"henet-planner","action":"refresh","period_frames":1},{"tool":"longtail-proposer","action":"skip"},{"tool":"knowledge-retrieval","action":"reuse"}],"reason":"2 FPS"}"#,
        "Here is the plan:\n```json\n{\"tools\":[{\"tool\":\"henet-planner\",\"action\":\"Refresh\",\"period_frames\":2}]}\n```",
        r#"{"tools":[{"tool":"longtail-proposer","action":"refresh","period_frames":18446744073709551615,"valid_ms":-5}]}"#,
    ]
    .iter()
    .map(|s| s.as_bytes().to_vec())
    .collect();
    let dict: Vec<&[u8]> = vec![
        b"\"tools\"",
        b"\"tool\"",
        b"\"action\"",
        b"\"refresh\"",
        b"\"reuse\"",
        b"\"skip\"",
        b"\"period_frames\"",
        b"null",
        b"true",
        b"1e999",
        b"-0",
        b"{",
        b"}",
        b"[",
        b"]",
        b"\"henet-planner\"",
        b"```",
    ];
    rows.push((
        "the `llm` policy's model answers",
        format!("{} answers (plain, fenced, extreme values)", corpus.len()),
        fuzz_target("llm", &corpus, &dict, o.execs, o.seed, &crashes, None, |b| {
            let text = String::from_utf8_lossy(b);
            drivingagent_scheduler::llm::parse_answer(&text, &tools, 1_000_000_000, 5.0).map(drop)
        }),
    ));

    // 3b. The design agent's model answers (the LLM generator's parser).
    let corpus: Vec<Vec<u8>> = [
        r#"{"candidates":[{"family":"sgate","size":64,"rationale":"gate on the hazard"},{"family":"film","size":32,"rationale":"scale"}]}"#,
        "Two options:\n```json\n{\"candidates\": [{\"family\": \"Bottleneck\", \"size\": 8, \"rationale\": \"concepts\"}]}\n```",
        r#"{"candidates":[{"family":"gate","size":18446744073709551615,"rationale":""},{"family":"transformer","size":8}]}"#,
        r#"{"candidates":[],"modules":[{"name":"Res 1","nodes":[{"name":"fc","op":{"Linear":{"in_features":80,"out_features":16}},"inputs":["h0"],"output":"h1"},{"name":"a","op":"Relu","inputs":["h1"],"output":"out"}],"rationale":"r"}]}"#,
    ]
    .iter()
    .map(|s| s.as_bytes().to_vec())
    .collect();
    let dict: Vec<&[u8]> = vec![
        b"\"candidates\"",
        b"\"family\"",
        b"\"size\"",
        b"\"rationale\"",
        b"\"sgate\"",
        b"\"gate\"",
        b"\"film\"",
        b"\"bottleneck\"",
        b"\"modules\"",
        b"\"nodes\"",
        b"\"op\"",
        b"{\"Linear\":{\"in_features\":",
        b"\"Concat\"",
        b"null",
        b"-1",
        b"1e999",
        b"{",
        b"}",
        b"[",
        b"]",
        b"```",
    ];
    rows.push((
        "the design agent's model answers (LLM generator)",
        format!("{} answers (plain, fenced, out of range, a module of its own)", corpus.len()),
        fuzz_target("design-llm", &corpus, &dict, o.execs, o.seed, &crashes, None, |b| {
            drivingagent_designer::llm::parse_answer(&String::from_utf8_lossy(b)).map(drop)
        }),
    ));

    // 3c. Model definitions a generator writes (the toolchain's operators as JSON), through
    // static shape inference and, where every tensor is small, a forward pass: a module that
    // parses must never panic, however its sizes, axes and permutations are chosen.
    let (corpus, dict) = module_corpus();
    rows.push((
        "model definitions (shape inference, then a forward pass)",
        format!("{} modules using every operator", corpus.len()),
        fuzz_target("modules", &corpus, &dict, o.execs, o.seed, &crashes, None, module_through_toolchain),
    ));

    // 4. ONNX inspection and import of a corrupt model.
    let mut models = Vec::new();
    files_under(Path::new("schemas/examples"), "onnx", &mut models);
    let corpus: Vec<Vec<u8>> = models.iter().filter_map(|f| std::fs::read(f).ok()).collect();
    anyhow::ensure!(!corpus.is_empty(), "no ONNX files under schemas/examples");
    rows.push((
        "ONNX inspection + import of a model file",
        format!("{} models under schemas/examples", corpus.len()),
        fuzz_target("onnx", &corpus, &[], o.execs, o.seed, &crashes, None, |b| {
            let sig = drivingagent_nn::inspect_bytes(b);
            let imp = drivingagent_nn::import_bytes(b, "fuzz.onnx").map(drop).map_err(|e| e.to_string());
            sig.map(drop).and(imp)
        }),
    ));

    // 5. nuScenes JSON tables, through the loader (a folder per input: a hundredth of the
    // executions; each writes the mutated table and opens the dataset).
    let (line, res) =
        fuzz_nuscenes(&dir, (o.execs / 100).max(100), o.seed, &crashes, None).map_err(|e| anyhow::anyhow!(e))?;
    rows.push(("nuScenes JSON tables, through the loader", line, res));

    // 6. Completion messages to a client (any bytes in every field).
    let corpus = completion_corpus();
    rows.push((
        "completion messages, as a client reads them",
        format!("{} failure messages of each status", corpus.len()),
        fuzz_target("completion", &corpus, &[], o.execs, o.seed, &crashes, None, |b| {
            let mut c = drivingagent_runtime::protocol::Completion::zeroed();
            let n = b.len().min(std::mem::size_of_val(&c));
            bytemuck::bytes_of_mut(&mut c)[..n].copy_from_slice(&b[..n]);
            let e = drivingagent_runtime::CallError::from_completion("fuzz", &c);
            Err(e.to_string())
        }),
    ));

    // 7. Commands to a live worker process.
    let (res, live) = live_worker(o, &dir, &crashes)?;
    rows.push(("commands to a live worker process (and wrong-size messages)", live, res));

    let mut md = format!(
        "### Hostile input, fuzzed\n\n`drivingagent-bench fuzz --execs {} --seed {}`: a seeded, structure-aware mutation loop over real inputs (bit flips, interesting bytes, runs deleted / duplicated / inserted, splices, extreme 8-byte words, tokens of each format's own words), unguided here; *distinct errors* counts the error messages of different shape each target gave. The coverage-guided run with the edges reached follows the table. A panic is a failure; its input is kept in `data/fuzz/crashes/`.\n\n| target | corpus | executions | accepted | rejected with an error | distinct errors | panics | execs/s |\n|---|---|---|---|---|---|---|---|\n",
        o.execs, o.seed
    );
    let mut csv = String::from("target,execs,ok,errors,distinct_errors,panics,secs\n");
    let mut panics = 0;
    for (name, corpus, r) in &rows {
        panics += r.panics;
        md += &format!(
            "| {name} | {corpus} | {} | {} | {} | {} | {} | {:.0} |\n",
            r.execs,
            r.ok,
            r.errors,
            r.distinct_errors,
            if r.panics > 0 { format!("**{}**", r.panics) } else { "0".into() },
            r.execs as f64 / r.secs.max(1e-9)
        );
        csv +=
            &format!("\"{name}\",{},{},{},{},{},{:.2}\n", r.execs, r.ok, r.errors, r.distinct_errors, r.panics, r.secs);
        for c in &r.crash_files {
            md += &format!("\n- crash input: `{}`", c.display());
        }
    }
    md += &format!(
        "\n\n{}\n\nThe live worker target sends each mutated command (request ids kept unique; a mutation to kind 2, Stop, which a worker obeys by design, is sent as kind 3) to a real worker process of a one-tool stack and waits for its one reply: an output sample (*accepted*) or a failure message (*rejected*); a command with no reply, a second reply, or a worker replaced during the run would be a failure (counted as a panic). A completion is a failure by definition, so all of those are *rejected*: what is checked is that any bytes become a typed `CallError` with valid text. One command in ten is preceded by a message of the wrong size, which the worker cannot answer and counts (its health report's `malformed`, checked against the number sent). **Not fuzzed**: the frames service end to end (the header and views above are what it parses; `python/tests` send bad frames, each rejected by name).\n",
        if panics == 0 {
            "Zero panics.".to_string()
        } else {
            format!("**{panics} panic(s)**: each input above must become a regression test.")
        }
    );
    std::fs::write(o.data.join("fuzz.csv"), csv)?;
    std::fs::write(o.out.join("fuzz.md"), md)?;
    if panics > 0 {
        anyhow::bail!("{panics} panic(s) found; inputs in {}", crashes.display());
    }
    Ok(())
}

/// Failure messages as workers write them, one of each status, plus a success-status one.
fn completion_corpus() -> Vec<Vec<u8>> {
    use drivingagent_runtime::protocol::{Completion, Status};
    let long = "é".repeat(200);
    let texts = [
        (Status::ShapeRejected, "input `x`: expected f32 [B, 16], given f32 [1, 15]: dimension 1 is 15, expected 16"),
        (Status::InputMissing, "input `x`: sample 7 is not held (held: [8, 9], hold window 4)"),
        (Status::ModelError, "output `y` is f32 [1, 3] but the profile says f32 [1, 4]"),
        (Status::OutputExhausted, "no shared memory left for a 4096-byte sample on `da/s/t/out`"),
        (Status::BadCommand, "command kind 0 is not a kind (1 run, 2 stop): not run"),
        (Status::Ok, long.as_str()),
    ];
    texts
        .iter()
        .enumerate()
        .map(|(i, (status, text))| {
            let mut c = Completion::zeroed();
            c.request_id = i as u64 + 1;
            c.service_ns = 12_345;
            c.status = *status as u32;
            c.set_message(text);
            bytemuck::bytes_of(&c).to_vec()
        })
        .collect()
}

/// Mutated commands to a real worker process (a one-tool Relu stack under a supervisor in
/// this process), each waited for; returns the target's result and its corpus line.
fn live_worker(o: &Opts, dir: &Path, crashes: &Path) -> anyhow::Result<(TargetResult, String)> {
    use drivingagent_nn::fixtures::{Kind, StackOpts, ToolDef, write_stack};
    use drivingagent_runtime::ipc::{self, MsgPublisher, MsgSubscriber, SampleMeta, TensorPublisher, TensorSubscriber};
    use drivingagent_runtime::protocol::{Command, CommandKind, Completion, Health, Names, SOURCE_CLIENT, WorkerState};
    use drivingagent_runtime::worker::{input_sizing, stack_sizing};
    use drivingagent_schemas::DType;
    use std::time::Duration;

    let sdir = dir.join("live");
    let _ = std::fs::remove_dir_all(&sdir);
    let name = format!("fuzz{}live", std::process::id());
    let defs = [ToolDef { name: "relu".into(), kind: Kind::Relu, input_field: "x0".into(), output_field: "y0".into() }];
    let path = write_stack(&sdir, &name, &defs, &StackOpts::default())?;
    let stack = drivingagent_schemas::load_stack(&path, None).map_err(|d| anyhow::anyhow!("{d}"))?;
    let (mut sup, _lines) = crate::transport::start_supervised(&stack, &path)?;
    let names = Names::new(&name);
    let node = ipc::node(&format!("{name}-fuzzer"))?;
    let health = MsgSubscriber::<Health>::open(&node, &names.health("relu"), 4, 1)?;
    let ready = |health: &MsgSubscriber<Health>| -> anyhow::Result<Health> {
        let t0 = Instant::now();
        let mut last = None;
        loop {
            while let Some(h) = health.try_recv()? {
                last = Some(h);
            }
            if let Some(h) = last
                && h.state == WorkerState::Ready as u32
            {
                return Ok(h);
            }
            anyhow::ensure!(t0.elapsed() < Duration::from_secs(60), "the fuzzed worker is not ready");
            std::thread::sleep(Duration::from_millis(5));
        }
    };
    let first = ready(&health)?;
    let mut input = TensorPublisher::open(&node, &names.input("relu"), input_sizing(stack_sizing(&stack)), 4096)?;
    let mut out = TensorSubscriber::open(&node, &names.output("relu"), stack_sizing(&stack))?;
    let cmd = MsgPublisher::<Command>::open(&node, &names.command("relu"), 16, 0)?;
    let garbage = MsgPublisher::<[u64; 5]>::open(&node, &names.command("relu"), 16, 0)?;
    let done = MsgSubscriber::<Completion>::open(&node, &names.completion("relu"), 16, 0)?;
    let wake = ipc::notifier(&node, &names.worker_wake("relu"))?;
    let x = [1.0f32, -2.0, 3.0, -4.0];
    let mut seqs = Vec::new();
    for _ in 0..3 {
        seqs.push(input.publish(SampleMeta::request(0, 0, 0), &[(DType::F32, &[1, 4][..])], |_, d| {
            d.copy_from_slice(bytemuck::cast_slice(&x))
        })?);
    }
    let corpus: Vec<Vec<u8>> = seqs
        .iter()
        .map(|&seq| {
            let mut c = Command::zeroed();
            c.kind = CommandKind::Run as u32;
            c.input_count = 1;
            c.inputs[0].source = SOURCE_CLIENT;
            c.inputs[0].sequence = seq;
            bytemuck::bytes_of(&c).to_vec()
        })
        .collect();
    let mut id = 0u64;
    let mut rng = Rng(o.seed ^ 0x11ae);
    let mut garbage_sent = 0u64;
    let res = fuzz_target("live-worker", &corpus, &[], o.execs.max(1000), o.seed, crashes, None, |b| {
        let mut c = Command::zeroed();
        let n = b.len().min(std::mem::size_of::<Command>());
        bytemuck::bytes_of_mut(&mut c)[..n].copy_from_slice(&b[..n]);
        id += 1;
        c.request_id = id;
        if c.kind == CommandKind::Stop as u32 {
            c.kind = 3;
        }
        if rng.below(10) == 0 {
            let _ = garbage.send(&[rng.next_u64(); 5]);
            garbage_sent += 1;
        }
        cmd.send(&c).map_err(|e| e.to_string())?;
        let _ = wake.notify();
        let t0 = Instant::now();
        loop {
            let mut reply = None;
            let _ = out.drain_with(|h| reply = Some(h.request_id));
            if let Some(r) = reply {
                assert_eq!(r, id, "an output for another command");
                return Ok(());
            }
            if let Ok(Some(d)) = done.try_recv() {
                assert_eq!(d.request_id, id, "a failure message for another command");
                return Err(d.message().to_string());
            }
            assert!(t0.elapsed() < Duration::from_secs(5), "no reply to command {id}");
            std::hint::spin_loop();
        }
    });
    // The same worker process answered everything and counted every wrong-size message.
    let t0 = Instant::now();
    let last = loop {
        let h = ready(&health)?;
        if h.malformed as u64 == garbage_sent || t0.elapsed() > Duration::from_secs(5) {
            break h;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    sup.shutdown();
    anyhow::ensure!(last.pid == first.pid, "the fuzzed worker was replaced (pid {} -> {})", first.pid, last.pid);
    anyhow::ensure!(
        last.malformed as u64 == garbage_sent,
        "the worker counted {} wrong-size messages, {garbage_sent} were sent",
        last.malformed
    );
    let _ = std::fs::remove_dir_all(&sdir);
    Ok((
        res,
        format!(
            "{} valid commands; {garbage_sent} wrong-size messages sent, {} counted by the worker",
            corpus.len(),
            last.malformed
        ),
    ))
}

/// The module target's corpus (every operator, in two modules) and dictionary.
fn module_corpus() -> (Vec<Vec<u8>>, Vec<&'static [u8]>) {
    let corpus: Vec<Vec<u8>> = [
        r#"{"dims":[[8],[12]],"nodes":[{"name":"q","op":{"Linear":{"in_features":8,"out_features":8}},"inputs":["x0"],"output":"q1"},{"name":"s","op":{"Reshape":{"shape":[0,2,4]}},"inputs":["q1"],"output":"q2"},{"name":"t","op":{"Reshape":{"shape":[0,3,-1]}},"inputs":["x1"],"output":"k"},{"name":"kt","op":{"Transpose":{"perm":[0,2,1]}},"inputs":["k"],"output":"kt"},{"name":"m","op":"MatMul","inputs":["q2","kt"],"output":"l"},{"name":"sm","op":{"Softmax":{"axis":-1}},"inputs":["l"],"output":"a"},{"name":"v","op":"MatMul","inputs":["a","k"],"output":"c"},{"name":"n","op":{"LayerNorm":{"features":4,"epsilon":1e-5}},"inputs":["c"],"output":"cn"},{"name":"g","op":{"Gather":{"axis":1,"indices":[1,0,-1]}},"inputs":["cn"],"output":"gc"},{"name":"f","op":{"Reshape":{"shape":[0,-1]}},"inputs":["gc"],"output":"ff"},{"name":"x","op":"Max","inputs":["ff","x1"],"output":"out"}]}"#,
        r#"{"dims":[[2,4,4],[3]],"nodes":[{"name":"p","op":{"AvgPool":{"k":2}},"inputs":["x0"],"output":"p"},{"name":"f","op":{"Flatten":{"axis":1}},"inputs":["p"],"output":"f"},{"name":"c","op":{"Concat":{"axis":1}},"inputs":["f","x1"],"output":"c"},{"name":"r","op":{"ReduceSum":{"axes":[1],"keepdims":true}},"inputs":["c"],"output":"r"},{"name":"e","op":{"Expand":{"shape":[1,5]}},"inputs":["r"],"output":"e"},{"name":"s","op":"Sigmoid","inputs":["e"],"output":"out"}]}"#,
    ]
    .iter()
    .map(|s| s.as_bytes().to_vec())
    .collect();
    let dict: Vec<&'static [u8]> = vec![
        b"\"Reshape\"",
        b"\"Transpose\"",
        b"\"perm\"",
        b"\"MatMul\"",
        b"\"Softmax\"",
        b"\"LayerNorm\"",
        b"\"Gather\"",
        b"\"indices\"",
        b"\"Max\"",
        b"\"Expand\"",
        b"\"AvgPool\"",
        b"\"Concat\"",
        b"\"axis\"",
        b"\"shape\"",
        b"-1",
        b"0",
        b"9223372036854775807",
        b"-9223372036854775808",
        b"65536",
    ];
    (corpus, dict)
}

/// One fuzzed module: `{"dims": [per input, its dims after the batch], "nodes": [...]}` read
/// as a definition over inputs `x0`, `x1`, … writing `out`; shapes inferred for 2 samples,
/// then run with candle when every tensor holds at most 4096 values.
fn module_through_toolchain(b: &[u8]) -> Result<(), String> {
    use drivingagent_schemas::{DType, Dim, Shape};
    let v: serde_json::Value = serde_json::from_slice(b).map_err(|e| e.to_string())?;
    let m_dims: Vec<Vec<u32>> = serde_json::from_value(v["dims"].clone()).map_err(|e| e.to_string())?;
    let nodes: Vec<drivingagent_nn::NodeDef> = serde_json::from_value(v["nodes"].clone()).map_err(|e| e.to_string())?;
    if m_dims.len() > 4 || m_dims.iter().any(|d| d.len() > 4) || nodes.len() > 32 {
        return Err("too large for this target".into());
    }
    let inputs: Vec<(String, DType, Shape)> = m_dims
        .iter()
        .enumerate()
        .map(|(i, d)| {
            let mut s = vec![Dim::Symbol("B".into())];
            s.extend(d.iter().map(|&n| Dim::Fixed(n as u64)));
            (format!("x{i}"), DType::F32, Shape(s))
        })
        .collect();
    let def = drivingagent_nn::ModelDef {
        name: "fuzz".into(),
        inputs,
        nodes,
        outputs: vec![("out".into(), DType::F32, Shape(vec![]))],
    };
    let dims: Vec<Vec<usize>> =
        m_dims.iter().map(|d| std::iter::once(2usize).chain(d.iter().map(|&n| n as usize)).collect()).collect();
    let shapes = def.infer_shapes(&dims).map_err(|e| e.to_string())?;
    let small = |d: &[usize]| drivingagent_nn::elements(d).is_some_and(|n| n <= 4096);
    if !shapes.iter().all(|(_, d)| small(d)) || def.parameter_count() > 1 << 16 {
        return Ok(());
    }
    let model =
        drivingagent_designer::eval::Model::new(def.clone(), &def.init_weights(1)).map_err(|e| e.to_string())?;
    let data: Vec<Vec<f32>> = dims.iter().map(|d| vec![0.5; d.iter().product()]).collect();
    let args: Vec<&[f32]> = data.iter().map(Vec::as_slice).collect();
    let out = model.run(2, &args).map_err(|e| e.to_string())?;
    let want = shapes.iter().find(|(n, _)| n == "out").map(|(_, d)| d.iter().product::<usize>());
    // A disagreement is the toolchain's bug, not the input's: a crash for the fuzzer.
    assert!(
        want.is_none_or(|w| out[0].len() == w),
        "shape inference said {want:?} values, the forward pass made {}",
        out[0].len()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fuzzed_modules_never_panic_the_toolchain() {
        let (corpus, dict) = module_corpus();
        for c in &corpus {
            module_through_toolchain(c).expect("every corpus module runs");
        }
        let crashes = tempfile::tempdir().unwrap();
        let r = fuzz_target("modules", &corpus, &dict, 20_000, 3, crashes.path(), None, module_through_toolchain);
        assert_eq!(r.panics, 0, "panicking inputs saved as {:?}", r.crash_files);
        assert!(r.ok > 0 && r.errors > 0, "{} ok, {} errors", r.ok, r.errors);
    }
}
