//! The design agent (paper §3.1, Table 2): `drivingagent design` on the reference stack, end to
//! end, and its outcome — per gap the evidence it was ranked by; per admitted adapter its
//! latency through ONNX Runtime, parameters, L2, VAD collision and the targeted metric with
//! paired intervals against the base stack A, and the ablation with the external input zeroed;
//! the rejected candidates counted by reason; the wall time. Then the scheduling agent on each
//! extended stack (zero-shot at require 2/5/8 FPS) beside the base stack, and the base and each
//! extended stack driving closed loop all-on on the `val` and the long-tail slice's routes.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Result, anyhow};
use drivingagent_designer::{DesignOptions, DesignSize, design};
use drivingagent_runner::{RunOpts, Source, run};
use drivingagent_scheduler::policy::PolicyKind;
use drivingagent_world::scene::Split;

pub struct Opts {
    pub out: PathBuf,
    pub data: PathBuf,
    pub stack: PathBuf,
    pub cache: PathBuf,
    pub quick: bool,
}

const REQUIRE: [f64; 3] = [2.0, 5.0, 8.0];

/// A path as the report shows it: relative to the repository (the working folder) when inside it.
fn shown(p: &std::path::Path) -> String {
    let cwd = std::env::current_dir().unwrap_or_default();
    p.strip_prefix(&cwd).unwrap_or(p).display().to_string()
}

fn reason_kind(r: &str) -> &'static str {
    if r.starts_with("no shown improvement") {
        "no shown improvement of the targeted metric"
    } else if r.contains("external input") {
        "gain not from the external input (same with it zeroed)"
    } else if r.starts_with("L2 worse") {
        "L2 worse than the margin"
    } else if r.starts_with("VAD collision worse") {
        "VAD collision worse than the margin"
    } else if r.contains("probe held-out loss rose") {
        "probe: held-out loss rose"
    } else if r.contains("not finite") {
        "probe: diverged"
    } else if r.contains("budget") {
        "over a budget"
    } else {
        "verification"
    }
}

pub fn bench(opts: &Opts) -> Result<()> {
    std::fs::create_dir_all(&opts.data)?;
    let out = opts.data.join("design");
    // A fresh design run each time (the training cache still serves unchanged candidates).
    let _ = std::fs::remove_dir_all(&out);
    let size = if opts.quick { DesignSize::Quick } else { DesignSize::Full };
    let d = DesignOptions {
        stack: opts.stack.clone(),
        out: out.clone(),
        // Quick (CI): one gap, the top-ranked of the reference stack (rule compliance from the
        // knowledge retrieval), which is what keeps the suite from rotting; full: every
        // measurable gap.
        gaps: if opts.quick { vec!["rr".into()] } else { vec![] },
        size,
        seed: 7,
        rounds: 2,
        progress: false,
        cache: opts.cache.clone(),
    };
    let t0 = Instant::now();
    let r = design(&d, &drivingagent_runner::design::OrtProbe).map_err(|e| anyhow!("design: {e}"))?;
    let wall = t0.elapsed().as_secs_f64();
    eprintln!("{}", drivingagent_runner::design::summary(&r));
    let b = r.budget;
    let mut md = String::from("## The design agent (the paper's Table 2)\n\n");
    md += &format!(
        "Command: `drivingagent design {} --size {} --out {}` (seed 7, 2 rounds per gap; the design log is `{}/design-log.jsonl`). Wall time of the whole design run on this machine: **{wall:.0} s** (rendering and encoding {} train and {} val scenes, then every candidate's probe, full training and gate). Train: {} `train` scenes + {} long-tail-slice scenes + {} instruction-slice scenes ({} frames); val: {} `val` scenes ({} frames) for L2 and VAD collision + {} long-tail-slice scenes (sudden hazards, `scene_with_hazard`) + {} instruction-slice scenes (an instruction the expert obeys — slow down, stop, move to the left lane — given at 3–12 s, `scene_with_instruction`). Probe {} steps on every fourth training frame, full {} steps, host frozen, AdamW lr {}.\n\n",
        shown(&opts.stack),
        if opts.quick { "quick" } else { "full" },
        shown(&out),
        shown(&out),
        b.train_scenes + b.train_longtail_scenes + b.train_instruction_scenes,
        b.val_scenes + b.val_longtail_scenes + b.val_instruction_scenes,
        b.train_scenes,
        b.train_longtail_scenes,
        b.train_instruction_scenes,
        r.train_frames,
        b.val_scenes,
        r.val_frames,
        b.val_longtail_scenes,
        b.val_instruction_scenes,
        b.probe_steps,
        b.full_steps,
        drivingagent_designer::ADAPTER_LR,
    );
    md += "### Gaps (capabilities that exist but reach no planner), ranked\n\n| gap | tag | recipe | targeted val frames | base failure rate | evidence |\n|---|---|---|---|---|---|\n";
    for g in &r.gaps {
        md += &format!(
            "| `{}` | {} | {} | {} | {} | {} |\n",
            g.name,
            g.short,
            g.recipe,
            g.targeted_frames,
            if g.measurable { format!("{:.3} %", g.base_failure_rate * 100.0) } else { "not measurable".into() },
            g.evidence
        );
    }
    md += &format!(
        "\n### Admitted adapters against the base stack A\n\nPaired per frame on the same val frames, 95 % intervals from a bootstrap over whole scenes; *targeted*: the recipe's metric on the frames it targets; *zeroed*: the same adapter with its external input zeroed (what it reads when the scheduler skips the external tool) minus with it — positive: the external component is what helps. Latency: one call through ONNX Runtime, 1 intra-op thread, batch 1, median of 50.\n\n| stack | adapter latency (ms) | parameters | L2 avg (m) | ΔL2 [95 %] | VAD Col avg (%) | ΔCol pp [95 %] | targeted metric | base → with adapter | Δ [95 %] | zeroed − with [95 %] |\n|---|---|---|---|---|---|---|---|---|---|---|\n| A (base) | — | — | {:.4} | — | {:.3} | — | — | — | — | — |\n",
        r.base_l2,
        r.base_collision * 100.0
    );
    // Through the `csv` crate: a gap or a reason with a comma or a quote is quoted, not
    // altered, and a candidate without a verdict has the same columns, empty.
    let mut csv = csv::Writer::from_path(opts.data.join("design-candidates.csv"))?;
    csv.write_record([
        "candidate",
        "gap",
        "family",
        "stage",
        "admitted",
        "latency_ms",
        "parameters",
        "l2",
        "dl2",
        "dl2_lo",
        "dl2_hi",
        "col",
        "dcol",
        "dcol_lo",
        "dcol_hi",
        "targeted_frames",
        "targeted_base",
        "targeted_cand",
        "dt",
        "dt_lo",
        "dt_hi",
        "attr",
        "attr_lo",
        "attr_hi",
        "reasons",
    ])?;
    let mut admitted = Vec::new();
    for c in &r.candidates {
        let v = c.verdict.as_ref();
        let mut row =
            vec![c.candidate.clone(), c.gap.clone(), c.family.clone(), c.stage.clone(), c.admitted.to_string()];
        match v {
            Some(v) => {
                row.push(format!("{:.4}", v.latency_ms));
                row.push(v.parameters.to_string());
                let d5 = |x: f64| format!("{x:.5}");
                row.extend(
                    [v.l2_candidate, v.l2_diff.mean, v.l2_diff.lo, v.l2_diff.hi]
                        .into_iter()
                        .chain([v.collision_candidate, v.collision_diff.mean, v.collision_diff.lo, v.collision_diff.hi])
                        .map(d5),
                );
                row.push(v.targeted_frames.to_string());
                row.extend(
                    [
                        v.targeted_base,
                        v.targeted_candidate,
                        v.targeted_diff.mean,
                        v.targeted_diff.lo,
                        v.targeted_diff.hi,
                        v.attribution_diff.mean,
                        v.attribution_diff.lo,
                        v.attribution_diff.hi,
                    ]
                    .into_iter()
                    .map(d5),
                );
            }
            None => row.extend(std::iter::repeat_n(String::new(), 19)),
        }
        row.push(c.reasons.join("; "));
        csv.write_record(&row)?;
        if let (true, Some(v), Some(stack)) = (c.admitted, v, &c.stack) {
            let metric = r.gaps.iter().find(|g| g.name == c.gap).map_or("?".to_string(), |g| g.recipe.clone());
            md += &format!(
                "| A + `{}` ({}) | {:.3} | {} | {:.4} | {:+.4} [{:+.4}, {:+.4}] | {:.3} | {:+.3} [{:+.3}, {:+.3}] | {} on {} frames | {:.4} → {:.4} | {:+.4} [{:+.4}, {:+.4}] | {:+.4} [{:+.4}, {:+.4}] |\n",
                c.candidate,
                c.gap,
                v.latency_ms,
                v.parameters,
                v.l2_candidate,
                v.l2_diff.mean,
                v.l2_diff.lo,
                v.l2_diff.hi,
                v.collision_candidate * 100.0,
                v.collision_diff.mean * 100.0,
                v.collision_diff.lo * 100.0,
                v.collision_diff.hi * 100.0,
                metric,
                v.targeted_frames,
                v.targeted_base,
                v.targeted_candidate,
                v.targeted_diff.mean,
                v.targeted_diff.lo,
                v.targeted_diff.hi,
                -v.attribution_diff.mean,
                -v.attribution_diff.hi,
                -v.attribution_diff.lo
            );
            admitted.push((c.candidate.clone(), stack.clone()));
        }
    }
    if admitted.is_empty() {
        md += "\n**No adapter was admitted in this run.**\n";
    }
    csv.flush()?;
    let rejected: Vec<_> = r.candidates.iter().filter(|c| !c.admitted).collect();
    md += &format!(
        "\n### Rejected candidates: {} of {}\n\n| reason (a candidate may have several) | candidates |\n|---|---|\n",
        rejected.len(),
        r.candidates.len()
    );
    let mut kinds: Vec<(&str, usize)> = Vec::new();
    for c in &rejected {
        let mut mine: Vec<&str> = c.reasons.iter().map(|x| reason_kind(x)).collect();
        mine.dedup();
        for k in mine {
            match kinds.iter_mut().find(|x| x.0 == k) {
                Some(x) => x.1 += 1,
                None => kinds.push((k, 1)),
            }
        }
    }
    for (k, n) in &kinds {
        md += &format!("| {k} | {n} |\n");
    }
    md += &format!(
        "\nEvery candidate with its verdict: `{}`; with its spec and repair signals: the design log.\n",
        shown(&opts.data.join("design-candidates.csv"))
    );

    // The scheduling agent on the extended stacks.
    let scenes = if opts.quick { 0..10 } else { 0..50 };
    md += &format!(
        "\n### Scheduling the extended stacks\n\nThe zero-shot policy, theoretical mode on each stack's latency table (the A100 table plus the adapter's measured entry), `val` scenes {}..{}; nothing in the scheduler knows the adapters (they are inline tools of their profiles; the external tool they read stays under the plan's control). L2 and VAD collision only (the runner's metric).\n\n| stack | require FPS | avg FPS | σ/μ per frame | L2 avg (m) | Col avg (%) | invocations of the external tool |\n|---|---|---|---|---|---|---|\n",
        scenes.start, scenes.end
    );
    let mut stacks = vec![("A (base)".to_string(), opts.stack.clone(), None::<String>)];
    for (name, stack) in &admitted {
        let ext = r
            .candidates
            .iter()
            .find(|c| &c.candidate == name)
            .and_then(|c| r.gaps.iter().find(|g| g.name == c.gap))
            .map(|g| g.producer.clone());
        stacks.push((format!("A + `{name}`"), stack.clone(), ext));
    }
    for (label, stack, ext) in &stacks {
        for f in REQUIRE {
            let mut o = RunOpts::new(stack.clone(), Source::World { split: Split::Val, scenes: scenes.clone() });
            o.policy = Some(PolicyKind::ZeroShot);
            o.fps = Some(f);
            let rep = run(&o).map_err(|e| anyhow!("{label} at {f} FPS: {e}"))?;
            let s = &rep.summary;
            let (l2, col) = s.open_loop();
            let inv = invocations(&rep, ext);
            md += &format!(
                "| {label} | {f} | {:.3} | {:.3} | {:.4} | {:.3} | {inv} |\n",
                s.avg_fps(),
                s.cv_per_frame(),
                l2.iter().sum::<f64>() / 3.0,
                col.iter().sum::<f64>() / 3.0
            );
        }
    }
    md += &scheduled_on_the_slice(opts, &stacks)?;
    md += &closed_loop(opts, &stacks)?;
    std::fs::write(opts.out.join("design.md"), md)?;
    Ok(())
}

/// How often a run invoked the external tool `ext` reads ("—" for the base stack, which has none).
fn invocations(rep: &drivingagent_runner::RunReport, ext: &Option<String>) -> String {
    ext.as_ref()
        .and_then(|t| rep.graph.tools.iter().position(|x| &x.name == t))
        .map_or("—".to_string(), |i| rep.summary.invocations[i].to_string())
}

/// The zero-shot scheduler driving each stack closed loop on the long-tail slice's routes, where
/// the long-tail tools have something to find: what scheduling the new tools buys there.
fn scheduled_on_the_slice(opts: &Opts, stacks: &[(String, PathBuf, Option<String>)]) -> Result<String> {
    use drivingagent_world::metrics::Infractions;
    use drivingagent_world::scene::Slice;
    let scenes = if opts.quick { 0..10 } else { 0..50 };
    let mut md = format!(
        "\nThe same, closed loop on the long-tail slice's routes {}..{} (`--source longtail:val:{}..{} --closed-loop`): the zero-shot plan decides when the long-tail tools run, and a hazard hit is a static/layout collision.\n\n| stack | require FPS | avg FPS | DS | SR % | hazard collisions | collisions ped / veh | invocations of the external tool |\n|---|---|---|---|---|---|---|---|\n",
        scenes.start, scenes.end, scenes.start, scenes.end
    );
    for (label, stack, ext) in stacks {
        for f in REQUIRE {
            let mut o = RunOpts::new(
                stack.clone(),
                Source::Slice { slice: Slice::LongTail, split: Split::Val, scenes: scenes.clone() },
            );
            o.policy = Some(PolicyKind::ZeroShot);
            o.fps = Some(f);
            o.closed_loop = true;
            let rep = run(&o).map_err(|e| anyhow!("{label} at {f} FPS on the long-tail slice: {e}"))?;
            let c = rep.closed.as_ref().ok_or_else(|| anyhow!("{label} at {f} FPS: no routes"))?;
            let (ds, sr) = c.summary();
            let sum = Infractions::summed(c.routes.iter().map(|r| &r.result.infractions));
            let inv = invocations(&rep, ext);
            md += &format!(
                "| {label} | {f} | {:.3} | {ds:.2} | {sr:.1} | {} | {} / {} | {inv} |\n",
                rep.summary.avg_fps(),
                sum.layout,
                sum.pedestrian,
                sum.vehicle
            );
        }
    }
    Ok(md)
}

/// The base and every extended stack driving closed loop, all-on (every tool every frame), on
/// the `val` routes and on the long-tail slice's routes: what open loop cannot show — a rule kept
/// along a route, a hazard avoided by the manoeuvre a plan started. Per-route results go to
/// `design-closed-loop.csv`.
fn closed_loop(opts: &Opts, stacks: &[(String, PathBuf, Option<String>)]) -> Result<String> {
    use drivingagent_designer::closed::drive;
    use drivingagent_world::metrics::{Infractions, closed_loop_summary};
    use drivingagent_world::paired::scene_bootstrap;
    use drivingagent_world::scene::{Slice, VAL_SCENES, scene};
    let n = if opts.quick { 10 } else { VAL_SCENES };
    let sets = [
        ("val", (0..n).map(|i| scene(Split::Val, i)).collect::<Vec<_>>()),
        ("long-tail slice", (0..n).map(|i| Slice::LongTail.scene(Split::Val, i)).collect()),
    ];
    let mut md = format!(
        "\n### Closed loop: the base stack and each extended stack\n\nAll-on (every tool every frame), each stack's planner driving the world's routes (Bench2Drive's rules, as in the scheduler's closed-loop table; the stacks' ONNX files imported and run with candle at batch 1 — on the same routes this drives as the runner's all-on does, a test checks it): `val` routes 0..{n} and the long-tail slice's {n} routes (a sudden hazard 2–3.5 s ahead; a hit is a static/layout collision). ΔDS: paired per route against A on the same routes, 95 % bootstrap over routes. *outside lanes*: the share of the distance driven off the route's lanes or in a closed lane (Bench2Drive's factor). Per route: `{}`.\n\n| stack | routes | DS | ΔDS vs A [95 %] | SR % | collisions ped / veh / hazard | red lights | outside lanes % |\n|---|---|---|---|---|---|---|---|\n",
        shown(&opts.data.join("design-closed-loop.csv"))
    );
    let mut csv = csv::Writer::from_path(opts.data.join("design-closed-loop.csv"))?;
    csv.write_record([
        "stack",
        "routes",
        "route",
        "driving_score",
        "completion",
        "pedestrian",
        "vehicle",
        "layout",
        "red_light",
        "timeout",
        "yield",
        "off_route_pct",
    ])?;
    for (set, specs) in &sets {
        let mut base: Option<Vec<f64>> = None;
        for (label, stack, _) in stacks {
            let r = drive(stack, specs).map_err(|e| anyhow!("closed loop of {label} on the {set} routes: {e}"))?;
            let ds: Vec<f64> = r.iter().map(|x| x.driving_score()).collect();
            for (k, x) in r.iter().enumerate() {
                let i = &x.infractions;
                csv.write_record([
                    label.replace('`', ""),
                    set.to_string(),
                    k.to_string(),
                    format!("{:.4}", ds[k]),
                    format!("{:.3}", x.completion),
                    i.pedestrian.to_string(),
                    i.vehicle.to_string(),
                    i.layout.to_string(),
                    i.red_light.to_string(),
                    i.timeout.to_string(),
                    i.yield_.to_string(),
                    format!("{:.3}", i.off_route_pct),
                ])?;
            }
            let (mean, sr) = closed_loop_summary(&r);
            let delta = match &base {
                None => "—".to_string(),
                Some(b) => {
                    let d: Vec<(usize, f64)> = ds.iter().zip(b).enumerate().map(|(k, (c, b))| (k, c - b)).collect();
                    let d = scene_bootstrap(&d);
                    format!("{:+.2} [{:+.2}, {:+.2}]", d.mean, d.lo, d.hi)
                }
            };
            let sum = Infractions::summed(r.iter().map(|x| &x.infractions));
            let outside = r.iter().map(|x| x.infractions.off_route_pct).sum::<f64>() / r.len().max(1) as f64;
            md += &format!(
                "| {label} | {set} | {mean:.2} | {delta} | {sr:.1} | {} / {} / {} | {} | {outside:.2} |\n",
                sum.pedestrian, sum.vehicle, sum.layout, sum.red_light
            );
            base.get_or_insert(ds);
        }
    }
    csv.flush()?;
    Ok(md)
}
