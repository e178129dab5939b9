//! The reference stacks' quality gradient: train stack A (dense) and B (light) on the world's
//! train split, export one ONNX model per tool, and score them on val through ONNX Runtime —
//! all fresh, and stack A with detection/occupancy reused from k frames ago — so that the
//! report shows whether staleness costs quality and whether the expensive tools buy it.

use std::path::PathBuf;

use anyhow::{Result, anyhow};
use drivingagent_runtime::OrtModel;
use drivingagent_schemas::DType;
use drivingagent_stack::recovery::Round;
use drivingagent_stack::reference::{Size, train_planner};
use drivingagent_stack::{StackDef, stack_a, stack_b, stream_field_vec};
use drivingagent_world::metrics::{OpenLoopAccumulator, Protocol, score_frame};
use drivingagent_world::scene::{Split, VAL_SCENES, scene};
use drivingagent_world::{Frame, scene_frames};

use crate::stats::{Diff, scene_bootstrap};

pub struct Opts {
    pub out: PathBuf,
    pub data: PathBuf,
    pub cache: PathBuf,
    pub quick: bool,
}

/// The same sizes as the reference stack's, so both share the training cache.
fn size(opts: &Opts) -> Size {
    if opts.quick { Size::Quick } else { Size::Full }
}

struct Trained {
    tools: Vec<(String, OrtModel)>,
    report: String,
}

fn build(def: &StackDef, frames: &[Frame], opts: &Opts) -> Result<Trained> {
    let t0 = std::time::Instant::now();
    let (weights, log) = train_planner(def, frames, size(opts), &opts.cache)?;
    let round = |(k, r): (usize, &Round)| {
        let what = if k == 0 {
            "on the expert's frames".to_string()
        } else {
            match r.added_frames {
                Some(n) => format!("DAgger round {k}: + {n} frames its planner reached in closed loop"),
                None => format!("DAgger round {k}"),
            }
        };
        match &r.report {
            Some(t) => format!(
                "{what}, trained {} steps: held-out loss {:.3} → {:.3} (cached at `{}`)",
                t.steps,
                t.initial_held_out_loss,
                t.held_out_loss,
                r.cache_file.display()
            ),
            None => format!("{what}, loaded from the training cache `{}`", r.cache_file.display()),
        }
    };
    let report = format!(
        "{} ({:.0} s)",
        log.iter().enumerate().map(round).collect::<Vec<_>>().join("; "),
        t0.elapsed().as_secs_f64()
    );
    let dir = opts.cache.join(def.name);
    let mut tools = Vec::new();
    for part in &def.parts {
        let (m, w) = def.tool_model(part, &weights);
        let file = dir.join(format!("{}.onnx", part.tool));
        m.write_onnx(&w, &file)?;
        tools.push((part.tool.to_string(), OrtModel::load(&file, 1)?));
    }
    Ok(Trained { tools, report })
}

fn run(m: &mut OrtModel, inputs: &[(&str, &[u64], &[f32])]) -> Result<Vec<f32>> {
    Ok(m.run_f32(inputs)?.remove(0).2)
}

fn median_ms(m: &mut OrtModel, inputs: &[(&str, &[u64], &[f32])]) -> Result<f64> {
    let bytes: Vec<(&str, DType, &[u64], &[u8])> =
        inputs.iter().map(|(n, d, v)| (*n, DType::F32, *d, bytemuck::cast_slice::<f32, u8>(v))).collect();
    let mut t = Vec::new();
    for i in 0..60 {
        let dt = m.run_timed(&bytes)?;
        if i >= 10 {
            t.push(dt.as_secs_f64() * 1e3);
        }
    }
    t.sort_by(f64::total_cmp);
    Ok(t[t.len() / 2])
}

pub fn bench(opts: &Opts) -> Result<()> {
    std::fs::create_dir_all(&opts.data)?;
    let (n_train, _) = size(opts).training();
    let n_val = if opts.quick { 30 } else { VAL_SCENES };
    eprintln!("stack: rendering {n_train} train scenes");
    let train: Vec<Frame> = (0..n_train).flat_map(|i| scene_frames(&scene(Split::Train, i))).collect();
    let (a_def, b_def) = (stack_a(), stack_b());
    eprintln!("stack: training stack A");
    let mut a = build(&a_def, &train, opts)?;
    eprintln!("stack: training stack B");
    let mut b = build(&b_def, &train, opts)?;
    drop(train);

    const KS: [usize; 3] = [1, 2, 4];
    let mut acc: Vec<(String, OpenLoopAccumulator)> =
        vec![("A, all fresh".into(), Default::default()), ("B, all fresh".into(), Default::default())];
    for k in KS {
        acc.push((format!("A, detection + occupancy reused from {k} frame(s) ago"), Default::default()));
    }
    let mut tail: Vec<(String, OpenLoopAccumulator, OpenLoopAccumulator)> = vec![
        ("A, all fresh".into(), Default::default(), Default::default()),
        ("B, all fresh".into(), Default::default(), Default::default()),
    ];
    // Per configuration, per scored frame: (scene, long-tail, L2 avg, collision avg), in the same
    // frame order for every configuration, for the paired differences.
    let mut per: Vec<Vec<(usize, bool, f64, f64)>> = vec![Vec::new(); acc.len()];
    let bev_dims = [1u64, 8, 64, 64];
    let mut latency: Vec<(String, f64)> = Vec::new();
    for i in 0..n_val {
        let frames = scene_frames(&scene(Split::Val, i));
        // Stack A per frame: the expensive outputs, kept to be reused by later frames.
        let (mut feats, mut dets, mut occs) = (Vec::new(), Vec::new(), Vec::new());
        for f in &frames {
            let feat = run(&mut a.tools[0].1, &[("bev", &bev_dims, &f.bev)])?;
            dets.push(run(&mut a.tools[1].1, &[("bev_feat", &[1, 128], &feat)])?);
            occs.push(run(&mut a.tools[2].1, &[("bev", &bev_dims, &f.bev)])?);
            feats.push(feat);
        }
        for (t, f) in frames.iter().enumerate() {
            let (cmd, speed) = (stream_field_vec("command", f)?, stream_field_vec("speed", f)?);
            let gt = &f.gt;
            let mut plan_a = |det: &[f32], occ: &[f32]| -> Result<Vec<(f64, f64)>> {
                Ok(drivingagent_stack::waypoints(&run(
                    &mut a.tools[3].1,
                    &[
                        ("bev_feat", &[1, 128], &feats[t]),
                        ("det_grid", &[1, 512], det),
                        ("occ_grid", &[1, 1536], occ),
                        ("command", &[1, 3], &cmd),
                        ("speed", &[1, 1], &speed),
                    ],
                )?))
            };
            let fresh = plan_a(&dets[t], &occs[t])?;
            let mut stale = Vec::new();
            for k in KS {
                let s = t.saturating_sub(k);
                stale.push(plan_a(&dets[s], &occs[s])?);
            }
            let bf = run(&mut b.tools[0].1, &[("bev", &bev_dims, &f.bev)])?;
            let bd = run(&mut b.tools[1].1, &[("bev_feat", &[1, 64], &bf)])?;
            let plan_b = drivingagent_stack::waypoints(&run(
                &mut b.tools[2].1,
                &[
                    ("bev_feat", &[1, 64], &bf),
                    ("det_grid", &[1, 512], &bd),
                    ("command", &[1, 3], &cmd),
                    ("speed", &[1, 1], &speed),
                ],
            )?);
            let plans = [&fresh, &plan_b];
            for (j, p) in plans.iter().chain(stale.iter().collect::<Vec<_>>().iter()).enumerate() {
                if let Some(s) = score_frame(p, &gt.ego_future, &gt.objects_future) {
                    let (l2, col) = crate::stats::frame_vad(&s);
                    per[j].push((i, gt.hazard_visible, l2, col));
                    acc[j].1.add(s.clone());
                    if j < 2 {
                        if gt.hazard_visible { tail[j].1.add(s) } else { tail[j].2.add(s) }
                    }
                }
            }
            if i == 0 && t == 0 {
                for (name, m) in a.tools.iter_mut().chain(b.tools.iter_mut()) {
                    let ms = match name.as_str() {
                        "henet-backbone" | "henet-occupancy" | "diffdrive-backbone" => {
                            median_ms(m, &[("bev", &bev_dims, &f.bev)])?
                        }
                        "henet-detection" => median_ms(m, &[("bev_feat", &[1, 128], &feats[0])])?,
                        "diffdrive-perception" => median_ms(m, &[("bev_feat", &[1, 64], &bf)])?,
                        "henet-planner" => median_ms(
                            m,
                            &[
                                ("bev_feat", &[1, 128], &feats[0]),
                                ("det_grid", &[1, 512], &dets[0]),
                                ("occ_grid", &[1, 1536], &occs[0]),
                                ("command", &[1, 3], &cmd),
                                ("speed", &[1, 1], &speed),
                            ],
                        )?,
                        "diffdrive-planner" => median_ms(
                            m,
                            &[
                                ("bev_feat", &[1, 64], &bf),
                                ("det_grid", &[1, 512], &bd),
                                ("command", &[1, 3], &cmd),
                                ("speed", &[1, 1], &speed),
                            ],
                        )?,
                        other => return Err(anyhow!("no latency input for {other}")),
                    };
                    latency.push((name.clone(), ms));
                }
            }
        }
    }
    write(opts, &a.report, &b.report, &acc, &tail, &per, &latency, n_train, n_val)
}

/// Paired per-frame differences of configuration `j` minus `base` (optionally long-tail frames
/// only): (L2, collision in percentage points), each with its scene-bootstrap interval.
fn paired(per: &[Vec<(usize, bool, f64, f64)>], j: usize, base: usize, tail_only: bool) -> (Diff, Diff, usize) {
    let pairs: Vec<_> = per[j].iter().zip(&per[base]).filter(|(x, _)| !tail_only || x.1).collect();
    let l2: Vec<(usize, f64)> = pairs.iter().map(|(x, y)| (x.0, x.2 - y.2)).collect();
    let col: Vec<(usize, f64)> = pairs.iter().map(|(x, y)| (x.0, (x.3 - y.3) * 100.0)).collect();
    (scene_bootstrap(&l2), scene_bootstrap(&col), pairs.len())
}

#[allow(clippy::too_many_arguments)]
fn write(
    opts: &Opts,
    a_report: &str,
    b_report: &str,
    acc: &[(String, OpenLoopAccumulator)],
    tail: &[(String, OpenLoopAccumulator, OpenLoopAccumulator)],
    per: &[Vec<(usize, bool, f64, f64)>],
    latency: &[(String, f64)],
    n_train: usize,
    n_val: usize,
) -> Result<()> {
    let mut md = String::from("## Reference stacks: the quality gradient\n\n");
    md += &format!(
        "Command: `drivingagent-bench stack{}`. Stacks A (dense: backbone → detection, occupancy → planner) and B (light: backbone → perception → planner) are each trained as one graph on {n_train} `train` scenes, split into one ONNX model per tool, and run through ONNX Runtime on {n_val} `val` scenes. Stack A: {a_report}. Stack B: {b_report}.\n\n",
        if opts.quick { " --quick" } else { "" }
    );
    md += &format!(
        "Open loop, VAD protocol (L2 in m, collision in %; *Col* under VAD's collision rule, its reference code bit for bit, and under the exact-geometry rule):\n\n| configuration {}|---|---|---|---|---|---|---|---|---|---|---|---|\n",
        crate::stats::OPEN_LOOP_MD_HEADER
    );
    let mut csv = format!("configuration,{}\n", crate::stats::OPEN_LOOP_CSV_HEADER);
    for (name, a) in acc {
        let r = a.result(Protocol::Vad);
        md += &crate::stats::open_loop_md_row(name, &r);
        csv += &format!("{name},{}\n", crate::stats::open_loop_csv_fields(&r));
    }
    md += "\nLong-tail frames (a hazard in view) vs the rest:\n\n| configuration | long-tail frames | L2 avg | Col avg | other frames | L2 avg | Col avg |\n|---|---|---|---|---|---|---|\n";
    for (name, lt, rest) in tail {
        let (x, y) = (lt.result(Protocol::Vad), rest.result(Protocol::Vad));
        md += &format!(
            "| {name} | {} | {:.3} | {:.3} | {} | {:.3} | {:.3} |\n",
            x.frames,
            x.l2_avg(),
            x.collision_avg() * 100.0,
            y.frames,
            y.l2_avg(),
            y.collision_avg() * 100.0
        );
    }
    md += "\nPaired differences (collision under VAD's rule), per frame (same frames, same ground truth), with 95 % intervals from a bootstrap over whole `val` scenes (2000 resamples); *shown* = the interval excludes zero:\n\n| comparison | frames | ΔL2 avg (m) | 95 % interval | shown | ΔCol avg (pp) | 95 % interval | shown |\n|---|---|---|---|---|---|---|---|\n";
    let mut diff_csv = String::from("comparison,frames,dl2,dl2_lo,dl2_hi,dcol_pp,dcol_lo,dcol_hi\n");
    let mut comparisons: Vec<(String, usize, bool)> = vec![("B − A (both fresh)".into(), 1, false)];
    for (j, (name, _)) in acc.iter().enumerate().skip(2) {
        comparisons.push((format!("{} − A fresh", name.trim_start_matches("A, ")), j, false));
    }
    comparisons.push(("B − A, long-tail frames".into(), 1, true));
    let yes = |d: &Diff| if d.significant() { "yes" } else { "no" };
    for (label, j, tail_only) in comparisons {
        let (l2, col, n) = paired(per, j, 0, tail_only);
        md += &format!(
            "| {label} | {n} | {:+.4} | [{:+.4}, {:+.4}] | {} | {:+.3} | [{:+.3}, {:+.3}] | {} |\n",
            l2.mean,
            l2.lo,
            l2.hi,
            yes(&l2),
            col.mean,
            col.lo,
            col.hi,
            yes(&col)
        );
        diff_csv += &format!(
            "{label},{n},{:.5},{:.5},{:.5},{:.4},{:.4},{:.4}\n",
            l2.mean, l2.lo, l2.hi, col.mean, col.lo, col.hi
        );
    }
    std::fs::write(opts.data.join("stack-paired.csv"), diff_csv)?;
    md += "\nOne forward call per tool (ONNX Runtime, 1 intra-op thread, median of 50 after 10 warm-up, batch 1):\n\n| tool | ms |\n|---|---|\n";
    for (t, ms) in latency {
        md += &format!("| {t} | {ms:.4} |\n");
    }
    std::fs::write(opts.data.join("stack.csv"), csv)?;
    std::fs::write(opts.out.join("stack.md"), md)?;
    Ok(())
}
