//! The scheduling agent in closed loop — the paper's Figure 3(b) for this project: every policy
//! at "require 2 / 5 / 8 FPS" drives the world's val routes (`drivingagent run --closed-loop`,
//! theoretical mode, the A100 latency table) → theoretical compute FPS, Bench2Drive driving
//! score, success rate and infractions per kind, with per-route paired differences against
//! all-on (95 % bootstrap over routes), the base planners alone for reference, and the plot of
//! driving score vs FPS. The learned policy (variant D of the ablation, trained before this
//! section runs) drives the same routes at the same requirements.

use std::path::Path;

use anyhow::{Result, anyhow};
use drivingagent_runner::closed::ClosedLoopReport;
use drivingagent_runner::{RunOpts, RunReport, Source, run};
use drivingagent_scheduler::Graph;
use drivingagent_scheduler::policy::PolicyKind;
use drivingagent_schemas::Action;
use drivingagent_world::RouteResult;
use drivingagent_world::closed::{InfractionKind, run_closed_loop};
use drivingagent_world::metrics::closed_loop_summary;
use drivingagent_world::scene::{Split, scene};

use crate::stats::scene_bootstrap;
use crate::svg::{Series, linear};

/// One configuration's routes, for the table.
struct Row {
    label: String,
    require: Option<f64>,
    fps: Option<f64>,
    routes: Vec<RouteResult>,
    report: Option<ClosedLoopReport>,
}

fn counts(r: &Row) -> String {
    match &r.report {
        Some(c) => {
            let k = |kind| c.count(kind);
            format!(
                "{} / {} / {} | {} | {} | {} | {}",
                k(InfractionKind::PedestrianCollision),
                k(InfractionKind::VehicleCollision),
                k(InfractionKind::LayoutCollision),
                k(InfractionKind::RedLight),
                k(InfractionKind::FailureToYield),
                k(InfractionKind::Timeout),
                c.held_frames()
            )
        }
        None => {
            let s = drivingagent_world::metrics::Infractions::summed(r.routes.iter().map(|x| &x.infractions));
            format!(
                "{} / {} / {} | {} | {} | {} | –",
                s.pedestrian, s.vehicle, s.layout, s.red_light, s.yield_, s.timeout
            )
        }
    }
}

/// A trained learned policy to drive the routes beside the built-in policies: its label in
/// the table and plot, and its ONNX model (`drivingagent run --policy learned --policy-model`).
pub struct LearnedModel {
    pub label: String,
    pub model: std::path::PathBuf,
}

/// The closed-loop section of the scheduler report (Markdown), writing its CSV and plot.
pub fn section(
    stack: &Path,
    out: &Path,
    data: &Path,
    scenes: std::ops::Range<usize>,
    policies: &[&str],
    learned: &[LearnedModel],
    require: &[f64],
) -> Result<String> {
    let loaded = drivingagent_schemas::load_stack(stack, None).map_err(|d| anyhow!("{d}"))?;
    let g = Graph::new(&loaded, None).map_err(|e| anyhow!("{e}"))?;
    let mut rows: Vec<Row> = Vec::new();
    let mut go = |label: String,
                  require: Option<f64>,
                  policy: PolicyKind,
                  fixed: Option<(&'static str, Vec<Action>)>,
                  model: Option<std::path::PathBuf>|
     -> Result<()> {
        eprintln!("scheduler, closed loop: {label}");
        let mut o = RunOpts::new(stack.to_path_buf(), Source::World { split: Split::Val, scenes: scenes.clone() });
        o.policy = Some(policy);
        o.fps = require;
        o.closed_loop = true;
        o.fixed_plan = fixed;
        o.policy_model = model;
        o.out = Some(data.join("scheduler-closed").join(label.replace([' ', '/'], "-")));
        let r: RunReport = run(&o).map_err(|e| anyhow!("closed loop, {label}: {e}"))?;
        let c = r.closed.clone().ok_or_else(|| anyhow!("closed loop, {label}: no routes"))?;
        rows.push(Row {
            label,
            require,
            fps: Some(r.summary.avg_fps()),
            routes: c.routes.iter().map(|x| x.result).collect(),
            report: Some(c),
        });
        Ok(())
    };
    for &p in policies {
        for &f in require {
            go(p.to_string(), Some(f), PolicyKind::from_name(p).map_err(|e| anyhow!(e))?, None, None)?;
        }
    }
    for l in learned {
        if !l.model.is_file() {
            return Err(anyhow!("closed loop, {}: no trained model at `{}`", l.label, l.model.display()));
        }
        for &f in require {
            go(l.label.clone(), Some(f), PolicyKind::Learned, None, Some(l.model.clone()))?;
        }
    }
    // The base planners alone: one family's tools every frame, everything else skipped.
    let families: Vec<(String, Vec<Action>)> = g
        .control
        .iter()
        .enumerate()
        .map(|(fi, &c)| {
            let mut actions = vec![Action::Skip; g.tools.len()];
            for &t in &g.families[fi] {
                actions[t] = Action::refresh(1);
            }
            (format!("{} alone", g.fields[c].name), actions)
        })
        .collect();
    for (label, actions) in families {
        let name: &'static str = if label.starts_with("henet") { "stack A alone" } else { "stack B alone" };
        go(format!("{name} ({label})"), None, PolicyKind::AllOn, Some((name, actions)), None)?;
    }
    let cv: Vec<RouteResult> =
        scenes.clone().map(|i| run_closed_loop(&scene(Split::Val, i), &mut crate::world::constant_velocity)).collect();
    rows.push(Row { label: "constant velocity (no stack)".into(), require: None, fps: None, routes: cv, report: None });

    // Per-route paired differences against all-on.
    let all_on = rows.iter().find(|r| r.label == "all-on").map(|r| r.routes.clone());
    let mut md = format!(
        "### Closed loop (the paper's Figure 3(b))\n\nEach configuration drives the world's val routes {}..{} (`drivingagent run … --closed-loop`, theoretical mode, the A100 latency table): the ego follows the scheduler's control output with pure pursuit, one keyframe per frame, and the world reacts; a frame without a fresh output drives on the held trajectory (counted). Driving score (DS) and success rate (SR) as Bench2Drive defines them; ΔDS is the mean per-route difference to all-on (same route), with a 95 % bootstrap interval over routes; *shown* = the interval excludes zero. *learned D*: the learned policy, variant D of the ablation above, trained on the train split with its open-loop reward (L2 and collision of the planner's output against the logged future), never on the driving score.\n\n| configuration | require FPS | theoretical FPS | DS | ΔDS vs all-on | 95 % interval | shown | route completion % | SR % | collisions ped / veh / static | red lights | failures to yield | timeouts | held frames |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
        scenes.start, scenes.end
    );
    let mut csv =
        String::from("configuration,require_fps,avg_fps,driving_score,d_ds,d_ds_lo,d_ds_hi,completion,success_rate\n");
    let mut separated = 0;
    let mut compared = 0;
    for r in &rows {
        let (ds, sr) = closed_loop_summary(&r.routes);
        let rc = r.routes.iter().map(|x| x.completion).sum::<f64>() / r.routes.len().max(1) as f64;
        let d = all_on.as_ref().filter(|_| r.label != "all-on").map(|base| {
            let diffs: Vec<(usize, f64)> = r
                .routes
                .iter()
                .zip(base)
                .enumerate()
                .map(|(i, (a, b))| (i, a.driving_score() - b.driving_score()))
                .collect();
            scene_bootstrap(&diffs)
        });
        if let Some(d) = &d
            && r.report.is_some()
            && r.require.is_some()
        {
            compared += 1;
            separated += d.significant() as usize;
        }
        let (dm, interval, shown) = d.map_or(("–".into(), "–".into(), "–"), |d| {
            (
                format!("{:+.2}", d.mean),
                format!("[{:+.2}, {:+.2}]", d.lo, d.hi),
                if d.significant() { "yes" } else { "no" },
            )
        });
        md += &format!(
            "| {} | {} | {} | {ds:.2} | {dm} | {interval} | {shown} | {rc:.1} | {sr:.1} | {} |\n",
            r.label,
            r.require.map_or("–".into(), |f| format!("{f}")),
            r.fps.map_or("–".into(), |f| format!("{f:.2}")),
            counts(r)
        );
        csv += &format!(
            "{},{},{},{ds:.4},{},{},{},{rc:.4},{sr:.4}\n",
            r.label,
            r.require.map_or(String::new(), |f| f.to_string()),
            r.fps.map_or(String::new(), |f| format!("{f:.4}")),
            d.map_or(String::new(), |d| format!("{:.4}", d.mean)),
            d.map_or(String::new(), |d| format!("{:.4}", d.lo)),
            d.map_or(String::new(), |d| format!("{:.4}", d.hi)),
        );
    }
    md += &format!(
        "\n{separated} of the {compared} scheduled configurations other than all-on have a driving score whose interval against all-on excludes zero{}.\n",
        if separated == 0 { ": on these routes the closed-loop score does **not** separate the policies" } else { "" }
    );
    std::fs::write(data.join("scheduler_closed_loop.csv"), csv)?;
    let series: Vec<Series> = policies
        .iter()
        .map(|p| p.to_string())
        .chain(learned.iter().map(|l| l.label.clone()))
        .map(|p| Series {
            points: rows
                .iter()
                .filter(|r| r.label == p)
                .filter_map(|r| r.fps.map(|f| (f, closed_loop_summary(&r.routes).0)))
                .collect(),
            name: p,
        })
        .collect();
    std::fs::write(
        out.join("scheduler-closed-loop-ds.svg"),
        linear(
            "Closed loop: theoretical compute FPS vs driving score (require 2/5/8 FPS)",
            "avg FPS (A100 table)",
            "driving score",
            &series,
        ),
    )?;
    md += "\n![FPS vs driving score](scheduler-closed-loop-ds.svg)\n\n";
    Ok(md)
}
