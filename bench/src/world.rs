//! The reference world's baselines on the val split: a floor and a ceiling for every later
//! planner, open loop (VAD and UniAD protocols) and closed loop (Bench2Drive driving score).

use std::path::PathBuf;

use anyhow::Result;
use drivingagent_world::closed::run_closed_loop;
use drivingagent_world::metrics::{OpenLoopAccumulator, Protocol, closed_loop_summary, score_frame};
use drivingagent_world::scene::{ScenarioKind, Split, VAL_SCENES, scene};
use drivingagent_world::{Frame, scene_frames};

pub struct Opts {
    pub out: PathBuf,
    pub data: PathBuf,
    pub quick: bool,
}

/// The constant-velocity baseline: 6 waypoints straight ahead at the current speed.
pub(crate) fn constant_velocity(f: &Frame) -> Vec<(f64, f64)> {
    let v = f.ego_speed as f64;
    (1..=6).map(|t| (v * 0.5 * t as f64, 0.0)).collect()
}

fn stop(_: &Frame) -> Vec<(f64, f64)> {
    vec![(0.0, 0.0); 6]
}

pub fn run(opts: &Opts) -> Result<()> {
    std::fs::create_dir_all(&opts.data)?;
    let n = if opts.quick { 30 } else { VAL_SCENES };
    let mut acc: Vec<(&str, OpenLoopAccumulator)> =
        vec![("expert", Default::default()), ("constant velocity", Default::default()), ("stop", Default::default())];
    let mut long_tail: Vec<(&str, OpenLoopAccumulator)> =
        vec![("constant velocity", Default::default()), ("stop", Default::default())];
    let (mut frames, mut stopped, mut fast, mut hazard_frames) = (0usize, 0usize, 0usize, 0usize);
    let mut kinds = [0usize; 4];
    for i in 0..n {
        let spec = scene(Split::Val, i);
        kinds[match spec.kind {
            ScenarioKind::Urban => 0,
            ScenarioKind::Highway => 1,
            ScenarioKind::Crowded => 2,
            ScenarioKind::Queue => 3,
        }] += 1;
        for f in scene_frames(&spec) {
            frames += 1;
            stopped += (f.ego_speed < 0.5) as usize;
            fast += (f.ego_speed > 20.0) as usize;
            hazard_frames += f.gt.hazard_visible as usize;
            let gt = &f.gt;
            let plans = [gt.ego_future.clone(), constant_velocity(&f), stop(&f)];
            for (k, plan) in plans.iter().enumerate() {
                if let Some(s) = score_frame(plan, &gt.ego_future, &gt.objects_future) {
                    if gt.hazard_visible && k > 0 {
                        long_tail[k - 1].1.add(s.clone());
                    }
                    acc[k].1.add(s);
                }
            }
        }
    }
    let closed: Vec<(&str, Vec<_>)> = vec![
        ("constant velocity", (0..n).map(|i| run_closed_loop(&scene(Split::Val, i), &mut constant_velocity)).collect()),
        ("stop", (0..n).map(|i| run_closed_loop(&scene(Split::Val, i), &mut stop)).collect()),
    ];

    let mut md = String::from("## The reference world: baselines on the val split\n\n");
    md += &format!(
        "Command: `drivingagent-bench world{}`. {n} val scene(s) × 40 frames at 2 Hz = {frames} frames; scenes: {} urban (traffic light), {} highway, {} crowded, {} queue. \
{:.1} % of frames have the ego (nearly) stopped, {:.1} % are above 20 m/s, {} frame(s) show a long-tail hazard.\n\n",
        if opts.quick { " --quick" } else { "" },
        kinds[0],
        kinds[1],
        kinds[2],
        kinds[3],
        stopped as f64 / frames as f64 * 100.0,
        fast as f64 / frames as f64 * 100.0,
        hazard_frames
    );
    let mut csv = format!("planner,protocol,{}\n", crate::stats::OPEN_LOOP_CSV_HEADER);
    for (protocol, name) in
        [(Protocol::Vad, "VAD / ST-P3 (prefix average)"), (Protocol::UniAd, "UniAD (value at the step)")]
    {
        md += &format!(
            "### Open loop, {name}\n\nL2 in metres, collision in % of steps; frames with 6 valid future steps only. *Col* is VAD's collision rule (its reference code bit for bit: boxes rounded to the 0.5 m grid and painted with OpenCV's `fillPoly`, a fixed 8 × 4-cell ego block); *exact rule* is box geometry on cell centres without rounding.\n\n| planner {}|---|---|---|---|---|---|---|---|---|---|---|---|\n",
            crate::stats::OPEN_LOOP_MD_HEADER
        );
        for (label, a) in &acc {
            let r = a.result(protocol);
            md += &crate::stats::open_loop_md_row(label, &r);
            csv += &format!("{label},{protocol:?},{}\n", crate::stats::open_loop_csv_fields(&r));
        }
        md += "\n";
    }
    md += "Long-tail frames only (VAD protocol):\n\n| planner | frames | L2 avg | Col avg | Col avg, exact |\n|---|---|---|---|---|\n";
    for (label, a) in &long_tail {
        let r = a.result(Protocol::Vad);
        md += &format!(
            "| {label} | {} | {:.3} | {:.3} | {:.3} |\n",
            r.frames,
            r.l2_avg(),
            r.collision_avg() * 100.0,
            r.collision_exact.iter().sum::<f64>() / 3.0 * 100.0
        );
    }
    md += "\n### Closed loop (Bench2Drive driving score)\n\nThe expert's own rollout defines each route (90 % of its distance), so the expert scores 100 by construction and is not listed.\n\n| planner | routes | driving score | success rate % | collisions (ped / veh / static) | red lights | yields | timeouts |\n|---|---|---|---|---|---|---|---|\n";
    for (label, routes) in &closed {
        let (ds, sr) = closed_loop_summary(routes);
        let s = drivingagent_world::metrics::Infractions::summed(routes.iter().map(|r| &r.infractions));
        md += &format!(
            "| {label} | {} | {ds:.1} | {sr:.1} | {} / {} / {} | {} | {} | {} |\n",
            routes.len(),
            s.pedestrian,
            s.vehicle,
            s.layout,
            s.red_light,
            s.yield_,
            s.timeout
        );
    }
    std::fs::write(opts.data.join("world.csv"), csv)?;
    std::fs::write(opts.out.join("world.md"), md)?;
    Ok(())
}
