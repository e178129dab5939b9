//! The learned plan policy — the paper's ablation (§4, Figure 4, Table 3): **A** zero-shot,
//! **B** + GRPO with the episodic reward, **C** + the dense reward, **D** + the FPS
//! calculator's feedback in the context. B–D are trained here (`drivingagent train-policy`,
//! the world's train split) and run like every policy at require 2 / 5 / 8 FPS on the val
//! split, theoretical mode, the A100 latency table: FPS and its error, σ/μ, L2 and VAD
//! collision with per-frame paired differences against A (95 % bootstrap over scenes), the
//! policy's decision latency beside the paper's 651 ms, and the speed–accuracy plot.

use std::path::Path;
use std::time::Instant;

use anyhow::{Result, anyhow};
use drivingagent_learn::{GrpoSettings, Reference};
use drivingagent_runner::{RunOpts, RunReport, Source, run};
use drivingagent_scheduler::policy::PolicyKind;
use drivingagent_world::scene::Split;

use crate::stats::{Diff, scene_bootstrap};
use crate::svg::{Series, linear};

/// Theoretical compute FPS of a run without each scene's first frame (frame index 0), from its
/// frames.csv: a scene starts with nothing computed, so its first frame refreshes every tool
/// of the control families the plan runs at once, whatever the plan's periods (external tools
/// keep their cadence).
fn fps_after_scene_starts(dir: &Path) -> Result<f64> {
    let mut rd = csv::Reader::from_path(dir.join("frames.csv"))?;
    let h = rd.headers()?.clone();
    let col = |n: &str| h.iter().position(|x| x == n).ok_or_else(|| anyhow!("frames.csv has no column `{n}`"));
    let (fr, ms) = (col("frame")?, col("theoretical_ms")?);
    let (mut n, mut total) = (0usize, 0.0f64);
    for r in rd.records() {
        let r = r?;
        if r.get(fr) != Some("0") {
            n += 1;
            total += r.get(ms).and_then(|s| s.parse::<f64>().ok()).ok_or_else(|| anyhow!("bad theoretical_ms"))?;
        }
    }
    Ok(if total > 0.0 { n as f64 * 1000.0 / total } else { f64::NAN })
}

/// Per-frame (scene, L2 avg, collision avg) from a run's frames.csv (frames with a metric).
fn per_frame(dir: &Path) -> Result<Vec<(usize, f64, f64)>> {
    let mut rd = csv::Reader::from_path(dir.join("frames.csv"))?;
    let h = rd.headers()?.clone();
    let col = |n: &str| h.iter().position(|x| x == n).ok_or_else(|| anyhow!("frames.csv has no column `{n}`"));
    let (fr, l2, c) = (
        col("frame")?,
        [col("l2_1s")?, col("l2_2s")?, col("l2_3s")?],
        [col("col_1s")?, col("col_2s")?, col("col_3s")?],
    );
    let mut scene = 0usize;
    let mut out = Vec::new();
    let mut first = true;
    for r in rd.records() {
        let r = r?;
        if r.get(fr) == Some("0") && !first {
            scene += 1;
        }
        first = false;
        let v = |i: usize| r.get(i).and_then(|s| s.parse::<f64>().ok());
        if let (Some(a), Some(b), Some(cc)) = (v(l2[0]), v(l2[1]), v(l2[2]))
            && let (Some(x), Some(y), Some(z)) = (v(c[0]), v(c[1]), v(c[2]))
        {
            out.push((scene, (a + b + cc) / 3.0, (x + y + z) / 3.0 * 100.0));
        }
    }
    Ok(out)
}

fn paired(a: &[(usize, f64, f64)], b: &[(usize, f64, f64)]) -> (Diff, Diff) {
    let l2: Vec<(usize, f64)> = a.iter().zip(b).map(|(x, y)| (x.0, x.1 - y.1)).collect();
    let col: Vec<(usize, f64)> = a.iter().zip(b).map(|(x, y)| (x.0, x.2 - y.2)).collect();
    (scene_bootstrap(&l2), scene_bootstrap(&col))
}

/// One run of the scheduler benchmark: policy (or variant) name, FPS requirement, its report.
pub type Run = (String, f64, RunReport);

/// Where the ablation writes variant `id`'s trained policy (`D`: the variant the appendix
/// table and the closed loop run).
pub fn model_path(data: &Path, id: &str) -> std::path::PathBuf {
    policy_dir(data, id).join("policy.onnx")
}

/// Where `drivingagent train-policy` writes variant `id` (its model, checkpoint and log).
fn policy_dir(data: &Path, id: &str) -> std::path::PathBuf {
    data.join("policy").join(id)
}

/// The paper's per-decision latency of its scheduler LLM (appendix table, ms).
pub const PAPER_POLICY_MS: f64 = 651.45;

/// The ablation section (Markdown) and variant D's runs (named `learned D`, for the appendix
/// table); `reports` are the speed–accuracy runs of the other policies (zero-shot is A).
pub fn section(
    stack: &Path,
    out: &Path,
    data: &Path,
    quick: bool,
    scenes: std::ops::Range<usize>,
    reports: &[Run],
    require: &[f64],
) -> Result<(String, Vec<Run>)> {
    let train_scenes = if quick { 0..4 } else { 0..60 };
    let base = GrpoSettings { epochs: if quick { 1 } else { 6 }, ..GrpoSettings::default() };
    let variants: [(&str, &str, GrpoSettings); 3] = [
        ("B", "+ GRPO, R_epi", GrpoSettings { alpha: 0.0, feedback: false, ..base.clone() }),
        ("C", "+ R_dense", GrpoSettings { feedback: false, ..base.clone() }),
        ("D", "+ FPS calculator", GrpoSettings { feedback: true, ..base.clone() }),
    ];
    let latency = stack.with_file_name("latency_a100.ron");
    let mut md = format!(
        "### The learned policy (the paper's ablation, Figure 4 and Table 3)\n\n**A** is the zero-shot policy; **B**–**D** are the learned policy (`--policy learned`), trained by `drivingagent train-policy --scenes {}..{}` (train split, {} epoch(s), G = {}, H = {}, a branch point every {} frames, the settings below) and served through ONNX Runtime. π_ref is fitted to the {} plans on the train split (`reference`){}. The reward is the paper's (episodic against the zero-shot calibration line, dense = mean frame quality with β = 0) **plus an FPS-instruction term** λ·|F − F_req| / F_req (λ = {}) that the paper does not define (without it nothing in the reward ties a plan to the requirement); it is the same for B, C and D. ΔL2 / ΔCol: per-frame paired differences against A at the same requirement, 95 % bootstrap over scenes.\n\n",
        train_scenes.start,
        train_scenes.end,
        base.epochs,
        base.group,
        base.horizon,
        base.stride,
        base.reference.label(),
        if base.reference == Reference::ZeroShot {
            ""
        } else {
            "; the oracle's: per window, its control-family candidate with the best window cost plus instruction term on the ground truth, the budget it leaves spent on the external tools (dearest first, gated ones not, at the shortest period that still meets the requirement)"
        },
        base.requirement_weight
    );
    let mut runs: Vec<(String, f64, RunReport, std::path::PathBuf)> = Vec::new();
    for (id, what, set) in &variants {
        let dir = policy_dir(data, id);
        let _ = std::fs::remove_dir_all(&dir);
        eprintln!("scheduler: training learned policy {id} ({what})");
        let t0 = Instant::now();
        let r = drivingagent_runner::train::train_policy(
            stack,
            Some(&latency).filter(|p| p.is_file()).map(|p| p.as_path()),
            train_scenes.clone(),
            set,
            &dir,
            false,
        )
        .map_err(|e| anyhow!("training {id}: {e}"))?;
        md += &format!(
            "- **{id}** ({what}): {} groups in {:.0} s; π_ref from {} {} plans; anchors ({:.2} FPS, {:.3}) – ({:.2} FPS, {:.3}); mean group reward per epoch {}.\n",
            r.groups,
            t0.elapsed().as_secs_f64(),
            r.sft_samples,
            r.reference.label(),
            r.anchors.a.fps,
            r.anchors.a.quality,
            r.anchors.c.fps,
            r.anchors.c.quality,
            r.epoch_reward.iter().map(|v| format!("{v:+.4}")).collect::<Vec<_>>().join(", ")
        );
        for &f in require {
            let mut o = RunOpts::new(stack.to_path_buf(), Source::World { split: Split::Val, scenes: scenes.clone() });
            o.policy = Some(PolicyKind::Learned);
            o.policy_model = Some(r.model.clone());
            o.fps = Some(f);
            let odir = data.join("scheduler").join(format!("learned-{id}-{f}"));
            o.out = Some(odir.clone());
            let rep = run(&o).map_err(|e| anyhow!("learned {id} at {f} FPS: {e}"))?;
            runs.push((id.to_string(), f, rep, odir));
        }
    }
    md += "\n| variant | require FPS | avg FPS | FPS error | FPS without scene starts | σ/μ per frame | σ/μ per 16-frame window | L2 avg | ΔL2 vs A [95 %] | Col avg (%) | ΔCol vs A (pp) [95 %] |\n|---|---|---|---|---|---|---|---|---|---|---|\n";
    let mut csv = String::from(
        "variant,require_fps,avg_fps,fps_error,fps_after_scene_starts,cv_frame,cv_window,l2_avg,dl2,dl2_lo,dl2_hi,col_avg,dcol,dcol_lo,dcol_hi\n",
    );
    let a_dir = |f: f64| data.join("scheduler").join(format!("zero-shot-{f}"));
    let mut d_errors = Vec::new();
    let mut d_cv = Vec::new();
    let mut d_steady = Vec::new();
    for &f in require {
        let a = reports.iter().find(|(p, r, _)| p == "zero-shot" && *r == f).map(|x| &x.2);
        let a_frames = per_frame(&a_dir(f)).ok();
        let rows: Vec<(String, &RunReport, Option<std::path::PathBuf>)> = a
            .map(|r| ("A".to_string(), r, None))
            .into_iter()
            .chain(runs.iter().filter(|x| x.1 == f).map(|x| (x.0.clone(), &x.2, Some(x.3.clone()))))
            .collect();
        for (id, r, dir) in rows {
            let s = &r.summary;
            let (l2, col) = s.open_loop();
            let (l2a, cola) = (l2.iter().sum::<f64>() / 3.0, col.iter().sum::<f64>() / 3.0);
            let err = s.avg_fps() / f - 1.0;
            let run_dir = dir.clone().unwrap_or_else(|| a_dir(f));
            let steady = fps_after_scene_starts(&run_dir).map_err(|e| anyhow!("{}: {e}", run_dir.display()))?;
            if id == "D" {
                d_errors.push((f, err));
                d_cv.push((f, s.cv_windowed()));
                d_steady.push((f, steady));
            }
            let diffs = match (&dir, &a_frames) {
                (Some(d), Some(af)) => per_frame(d).ok().filter(|b| b.len() == af.len()).map(|b| paired(&b, af)),
                _ => None,
            };
            let fmt = |d: &Option<Diff>, k: f64| {
                d.map_or("–".to_string(), |d| format!("{:+.4} [{:+.4}, {:+.4}]", d.mean * k, d.lo * k, d.hi * k))
            };
            let (dl, dc) = match &diffs {
                Some((l, c)) => (Some(*l), Some(*c)),
                None => (None, None),
            };
            md += &format!(
                "| {id} | {f} | {:.3} | {:+.1} % | {steady:.3} | {:.3} | {:.3} | {l2a:.3} | {} | {cola:.3} | {} |\n",
                s.avg_fps(),
                err * 100.0,
                s.cv_per_frame(),
                s.cv_windowed(),
                fmt(&dl, 1.0),
                fmt(&dc, 1.0)
            );
            let g = |d: &Option<Diff>| d.map_or(",,".to_string(), |d| format!("{:.5},{:.5},{:.5}", d.mean, d.lo, d.hi));
            csv += &format!(
                "{id},{f},{:.4},{:.4},{steady:.4},{:.4},{:.4},{l2a:.4},{},{cola:.4},{}\n",
                s.avg_fps(),
                err,
                s.cv_per_frame(),
                s.cv_windowed(),
                g(&dl),
                g(&dc)
            );
        }
    }
    std::fs::write(data.join("scheduler_learned.csv"), csv)?;
    let within = d_errors.iter().all(|(_, e)| e.abs() <= 0.03);
    let stable = d_cv.iter().all(|(_, c)| *c <= 0.05);
    md += &format!(
        "\nTargets for D: FPS within 3 % of the requirement at each — **{}** ({}); σ/μ per 16-frame window ≤ 0.05 — **{}** ({}).\n",
        if within { "met" } else { "not met" },
        d_errors.iter().map(|(f, e)| format!("{f} FPS: {:+.1} %", e * 100.0)).collect::<Vec<_>>().join(", "),
        if stable { "met" } else { "not met" },
        d_cv.iter().map(|(f, c)| format!("{f} FPS: {c:.3}")).collect::<Vec<_>>().join(", ")
    );
    md += &format!(
        "\n*FPS without scene starts*: the same run without each scene's first frame. A scene starts with nothing computed, so that frame refreshes every tool of the control families the plan runs, whatever its periods (external tools, which feed no planner, keep their cadence over a scene start); on this world ({} val scenes) it is one frame in {:.0}. D without those frames: {}.\n",
        scenes.len(),
        runs.first().map_or(f64::NAN, |r| r.2.summary.frames as f64 / scenes.len().max(1) as f64),
        d_steady
            .iter()
            .map(|(f, v)| format!("{f} FPS: {v:.3} ({:+.1} %)", (v / f - 1.0) * 100.0))
            .collect::<Vec<_>>()
            .join(", ")
    );

    md += &phases(stack, data, scenes.clone(), require, reports, &runs)?;

    // Decision latency of the served policy (one ONNX Runtime call + decoding).
    if runs.iter().any(|x| x.0 == "D") {
        let model = model_path(data, "D");
        if model.is_file() {
            let loaded = drivingagent_schemas::load_stack(stack, None).map_err(|d| anyhow!("{d}"))?;
            let g = std::sync::Arc::new(drivingagent_scheduler::Graph::new(&loaded, None).map_err(|e| anyhow!("{e}"))?);
            let mut p = drivingagent_scheduler::learned::Learned::load(&model, &g, true).map_err(|e| anyhow!(e))?;
            let s = drivingagent_scheduler::Scheduler::new(
                g.clone(),
                drivingagent_scheduler::Settings::from_stack(&loaded.stack.value.scheduler),
                Box::new(drivingagent_scheduler::policy::ZeroShot::default()),
            );
            let mut times: Vec<f64> = Vec::new();
            use drivingagent_scheduler::PlanPolicy;
            for k in 0..2200 {
                let t0 = Instant::now();
                let _ = p.request(&s.policy_context());
                if k >= 200 {
                    times.push(t0.elapsed().as_secs_f64() * 1e6);
                }
            }
            times.sort_by(f64::total_cmp);
            md += &format!(
                "\nDecision latency of the learned policy on this machine (2000 calls after warm-up, one ONNX Runtime call and the constrained decoding): p50 {:.1} µs, p99 {:.1} µs — the paper's scheduler LLM takes {PAPER_POLICY_MS} ms per decision. Every run above charges each decision of its policy its measured wall time (the appendix table below gives the mean per run).\n",
                times[times.len() / 2],
                times[times.len() * 99 / 100]
            );
        }
    }

    // Figure 4: FPS vs collision with the other policies.
    let fps_collision = |r: &RunReport| (r.summary.avg_fps(), r.summary.open_loop().1.iter().sum::<f64>() / 3.0);
    let from_reports = |name: String, policy: &str| Series {
        name,
        points: reports.iter().filter(|r| r.0 == policy).map(|r| fps_collision(&r.2)).collect(),
    };
    let mut series: Vec<Series> =
        ["all-on", "fixed-rate", "oracle"].iter().map(|p| from_reports(p.to_string(), p)).collect();
    series.push(from_reports("A zero-shot".into(), "zero-shot"));
    for id in ["B", "C", "D"] {
        series.push(Series {
            name: format!("{id} learned"),
            points: runs.iter().filter(|r| r.0 == id).map(|r| fps_collision(&r.2)).collect(),
        });
    }
    std::fs::write(
        out.join("scheduler-learned-fps-collision.svg"),
        linear(
            "Ablation A–D: theoretical compute FPS vs collision (require 2/5/8 FPS)",
            "avg FPS (A100 table)",
            "collision avg (%)",
            &series,
        ),
    )?;
    md += "\n![Ablation: FPS vs collision](scheduler-learned-fps-collision.svg)\n\n";
    md += &format!(
        "Settings of D (RON, `drivingagent train-policy --settings`):\n\n```ron\n{}\n```\n\n",
        ron::ser::to_string_pretty(&variants[2].2, Default::default()).map_err(|e| anyhow!("{e}"))?
    );
    md += &paper_charge(stack, data, scenes, require, &train_scenes, &variants[2].2)?;
    let d = runs.into_iter().filter(|x| x.0 == "D").map(|x| ("learned D".to_string(), x.1, x.2)).collect();
    Ok((md, d))
}

/// A and D again with each decision charged the paper's scheduler LLM latency
/// (`--policy-latency-ms 651.45`): what a policy as slow as the paper's costs in theoretical
/// FPS, whether zero-shot's budget and D's FPS-calculator feedback make up for it, and D
/// trained under that charge (`D'`).
fn paper_charge(
    stack: &Path,
    data: &Path,
    scenes: std::ops::Range<usize>,
    require: &[f64],
    train_scenes: &std::ops::Range<usize>,
    d_settings: &GrpoSettings,
) -> Result<String> {
    let model = model_path(data, "D");
    if !model.is_file() {
        return Err(anyhow!("no trained D at `{}`", model.display()));
    }
    let charged = GrpoSettings { policy_latency_ms: PAPER_POLICY_MS, ..d_settings.clone() };
    let dir = policy_dir(data, "D-charged");
    let _ = std::fs::remove_dir_all(&dir);
    eprintln!("scheduler: training learned policy D' (decisions charged {PAPER_POLICY_MS} ms)");
    let t0 = Instant::now();
    let latency = stack.with_file_name("latency_a100.ron");
    let trained = drivingagent_runner::train::train_policy(
        stack,
        Some(&latency).filter(|p| p.is_file()).map(|p| p.as_path()),
        train_scenes.clone(),
        &charged,
        &dir,
        false,
    )
    .map_err(|e| anyhow!("training D': {e}"))?;
    let mut md = format!(
        "#### Charged as the paper's scheduler LLM\n\nA and D again, each plan-policy decision charged {PAPER_POLICY_MS} ms (`--policy-latency-ms {PAPER_POLICY_MS}`) instead of its measured wall time; same scenes, same latency table. The FPS calculator counts what the decisions cost per frame so far (in its prediction and in the achieved rate) and zero-shot takes it off each frame's tools budget; D sees it only through the calculator's figures in its context, having been trained with decisions charged 0 ms. **D'** is D's settings trained with every decision of its rollouts charged {PAPER_POLICY_MS} ms (`policy_latency_ms: {PAPER_POLICY_MS}`; {} groups in {:.0} s, mean group reward per epoch {}). The paper's appendix table shows this cost: its zero-shot scheduler at require 2 / 5 / 8 FPS reaches 0.502 / 3.217 / 5.718 FPS, its GRPO policy 1.747 / 5.162 / 7.497.\n\n| variant | require FPS | decisions | avg FPS | FPS error | σ/μ per 16-frame window | L2 avg | Col avg (%) |\n|---|---|---|---|---|---|---|---|\n",
        trained.groups,
        t0.elapsed().as_secs_f64(),
        trained.epoch_reward.iter().map(|v| format!("{v:+.4}")).collect::<Vec<_>>().join(", ")
    );
    let mut csv = String::from("variant,require_fps,decisions,avg_fps,fps_error,cv_window,l2_avg,col_avg\n");
    for (id, kind, model) in [
        ("A", PolicyKind::ZeroShot, None),
        ("D", PolicyKind::Learned, Some(model)),
        ("D'", PolicyKind::Learned, Some(trained.model.clone())),
    ] {
        for &f in require {
            let mut o = RunOpts::new(stack.to_path_buf(), Source::World { split: Split::Val, scenes: scenes.clone() });
            o.policy = Some(kind);
            o.policy_model = model.clone();
            o.fps = Some(f);
            o.policy_latency_ms = Some(PAPER_POLICY_MS);
            o.out = Some(data.join("scheduler").join(format!("paper-charge-{}-{f}", id.replace('\'', "-charged"))));
            eprintln!("scheduler: {id} at {f} FPS, decisions charged {PAPER_POLICY_MS} ms");
            let r = run(&o).map_err(|e| anyhow!("{id} at {f} FPS charged {PAPER_POLICY_MS} ms: {e}"))?;
            let s = &r.summary;
            let (l2, col) = s.open_loop();
            let (l2a, cola) = (l2.iter().sum::<f64>() / 3.0, col.iter().sum::<f64>() / 3.0);
            let err = s.avg_fps() / f - 1.0;
            md += &format!(
                "| {id} | {f} | {} | {:.3} | {:+.1} % | {:.3} | {l2a:.3} | {cola:.3} |\n",
                s.policy_calls,
                s.avg_fps(),
                err * 100.0,
                s.cv_windowed()
            );
            csv += &format!(
                "{id},{f},{},{:.4},{:.4},{:.4},{l2a:.4},{cola:.4}\n",
                s.policy_calls,
                s.avg_fps(),
                err,
                s.cv_windowed()
            );
        }
    }
    std::fs::write(data.join("scheduler_paper_charge.csv"), csv)?;
    md += "\n";
    Ok(md)
}

/// A and D again with the scheduler's phases (`--stagger`, `fps::stagger`) beside the runs
/// above (without: a periodic refresh is due `period_frames` after its last run): what the
/// phases do to σ/μ of FPS per frame.
fn phases(
    stack: &Path,
    data: &Path,
    scenes: std::ops::Range<usize>,
    require: &[f64],
    reports: &[Run],
    learned: &[(String, f64, RunReport, std::path::PathBuf)],
) -> Result<String> {
    let mut md = String::from(
        "\n#### Phases\n\nIn every run above a periodic refresh is due `period_frames` after its last run, so when a plan's periodic tools refresh is set by when each last ran. A and D again with `--stagger`: the scheduler gives each periodic refresh a phase (`fps::stagger`), the assignment that makes the latency table's theoretical FPS per frame most even over one cycle (every assignment tried up to 4096, else greedy then one tool at a time); same scenes, same models (D trained without). *without → with*:\n\n| variant | require FPS | avg FPS | σ/μ per frame | σ/μ per 16-frame window | L2 avg |\n|---|---|---|---|---|---|\n",
    );
    for &f in require {
        let a = reports.iter().find(|(p, r, _)| p == "zero-shot" && *r == f).map(|x| ("A", &x.2, None));
        let d_model = model_path(data, "D");
        let d = learned.iter().find(|x| x.0 == "D" && x.1 == f).map(|x| ("D", &x.2, Some(d_model.clone())));
        for (id, without, model) in a.into_iter().chain(d) {
            let mut o = RunOpts::new(stack.to_path_buf(), Source::World { split: Split::Val, scenes: scenes.clone() });
            o.policy = Some(if id == "A" { PolicyKind::ZeroShot } else { PolicyKind::Learned });
            o.policy_model = model;
            o.fps = Some(f);
            o.stagger_phases = true;
            o.out = Some(data.join("scheduler").join(format!("stagger-{id}-{f}")));
            let phased = run(&o).map_err(|e| anyhow!("{id} with phases at {f} FPS: {e}"))?;
            let (a, b) = (&without.summary, &phased.summary);
            let l2 = |s: &drivingagent_scheduler::log::Summary| s.open_loop().0.iter().sum::<f64>() / 3.0;
            md += &format!(
                "| {id} | {f} | {:.3} → {:.3} | {:.3} → {:.3} | {:.3} → {:.3} | {:.3} → {:.3} |\n",
                a.avg_fps(),
                b.avg_fps(),
                a.cv_per_frame(),
                b.cv_per_frame(),
                a.cv_windowed(),
                b.cv_windowed(),
                l2(a),
                l2(b)
            );
        }
    }
    Ok(md)
}
