//! The VAD collision rule against VAD's own code: OpenCV's `cv2.fillPoly`, skimage's
//! `polygon` and VAD's `PlanningMetric` arithmetic, run by `tests/reference/vad_metric.py` in
//! the project's reference venv (`tests/reference/provision-venv.sh`, idempotent). Zero
//! differing cells and flags is the only pass.

use std::io::Write;
use std::process::{Command, Stdio};

use drivingagent_world::frame::{FUTURE_STEPS, FutureBox};
use drivingagent_world::geom::Box2;
use drivingagent_world::metrics::score_frame;
use drivingagent_world::rng::Rng;
use drivingagent_world::scene::{Split, VAL_SCENES, scene};
use drivingagent_world::scene_frames;
use drivingagent_world::sim::Class;
use drivingagent_world::vad::{EGO_COLS, EGO_ROWS, Mask, SIZE, VadOccupancy, box_corners, fill_poly};
use serde_json::{Value, json};

use crate::common::{python, root};

fn start_reference(req: &Value) -> std::process::Child {
    let mut child = Command::new(python())
        .arg(root().join("tests/reference/vad_metric.py"))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start the reference script");
    // The script reads all of its input before it writes: no deadlock on the two pipes.
    child.stdin.take().unwrap().write_all(req.to_string().as_bytes()).unwrap();
    child
}

fn answer(child: std::process::Child) -> Value {
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "the reference script failed");
    serde_json::from_slice(&out.stdout).expect("the reference prints JSON")
}

fn reference(req: &Value) -> Value {
    answer(start_reference(req))
}

/// VAD's per-step flags for each frame, in order. VAD's Python takes ~90 µs a box (8,000
/// frames: ~45 s on one core), so the frames are split over one reference process per core.
fn reference_frames(frames: &[Value]) -> Vec<Value> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let chunk = frames.len().div_ceil(cores).max(1);
    let children: Vec<_> = frames.chunks(chunk).map(|c| start_reference(&json!({ "frames": c }))).collect();
    children.into_iter().flat_map(|c| answer(c)["frames"].as_array().unwrap().clone()).collect()
}

fn painted(pts: &[(i32, i32)]) -> Vec<u64> {
    let mut cells = vec![0u8; SIZE * SIZE];
    fill_poly(&mut Mask { cells: &mut cells, w: SIZE, h: SIZE }, pts);
    (0..cells.len()).filter(|&i| cells[i] != 0).map(|i| i as u64).collect()
}

/// The cells of the reference's answer, which comes as runs `[start, length, ...]`.
fn cells_of(v: &Value) -> Vec<u64> {
    let runs: Vec<u64> = v.as_array().unwrap().iter().map(|c| c.as_u64().unwrap()).collect();
    assert_eq!(runs.len() % 2, 0, "runs come as start, length pairs");
    runs.chunks(2).flat_map(|r| r[0]..r[0] + r[1]).collect()
}

fn class_name(c: Class) -> &'static str {
    match c {
        Class::Vehicle => "vehicle",
        Class::Pedestrian => "pedestrian",
        Class::Hazard(_) => "hazard",
    }
}

fn frame_json(plan: &[(f64, f64)], gt: &[(f64, f64)], objects: &[Vec<FutureBox>]) -> Value {
    json!({
        "plan": plan.iter().map(|p| [p.0, p.1]).collect::<Vec<_>>(),
        "gt": gt.iter().map(|p| [p.0, p.1]).collect::<Vec<_>>(),
        "objects": objects.iter().map(|step| step.iter().map(|b| json!([
            b.bbox.x, b.bbox.y, b.bbox.yaw, b.bbox.length, b.bbox.width, class_name(b.class)
        ])).collect::<Vec<_>>()).collect::<Vec<_>>(),
    })
}

#[test]
fn box_raster_and_ego_block_equal_opencv_and_skimage_cell_for_cell() {
    let mut rng = Rng::new(20261216);
    // Rotated boxes of every size, some across the grid's edge or wholly off it.
    let boxes: Vec<Box2> = (0..4000)
        .map(|_| Box2 {
            x: rng.range(-56.0, 56.0),
            y: rng.range(-56.0, 56.0),
            yaw: rng.range(-std::f64::consts::PI, std::f64::consts::PI),
            length: rng.range(0.2, 14.0),
            width: rng.range(0.2, 4.0),
        })
        .collect();
    // Integer quadrilaterals, convex or not, self-intersecting, degenerate, off the grid.
    let quads: Vec<[(i32, i32); 4]> = (0..2000)
        .map(|_| std::array::from_fn(|_| (rng.int(0, 240) as i32 - 20, rng.int(0, 240) as i32 - 20)))
        .collect();
    let req = json!({
        "boxes": boxes.iter().map(|b| [b.x, b.y, b.yaw, b.length, b.width]).collect::<Vec<_>>(),
        "quads": quads.iter().map(|q| q.iter().map(|p| [p.0, p.1]).collect::<Vec<_>>()).collect::<Vec<_>>(),
    });
    let out = reference(&req);

    let rc: Vec<(i64, i64)> =
        out["ego_rc"].as_array().unwrap().iter().map(|p| (p[0].as_i64().unwrap(), p[1].as_i64().unwrap())).collect();
    let ours: Vec<(i64, i64)> = EGO_ROWS.flat_map(|r| EGO_COLS.map(move |c| (r, c))).collect();
    let mut theirs = rc.clone();
    theirs.sort();
    assert_eq!(theirs, ours, "skimage's ego block");

    let (mut corner_diffs, mut cell_diffs, mut painted_boxes) = (0, 0, 0);
    for (b, r) in boxes.iter().zip(out["boxes"].as_array().unwrap()) {
        let corners: Vec<(i32, i32)> = r["corners"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| (p[0].as_i64().unwrap() as i32, p[1].as_i64().unwrap() as i32))
            .collect();
        let ours = box_corners(b);
        if corners != ours {
            corner_diffs += 1;
            eprintln!("corners differ for {b:?}: VAD {corners:?}, ours {ours:?}");
        }
        let want = cells_of(&r["cells"]);
        painted_boxes += !want.is_empty() as usize;
        if painted(&corners) != want {
            cell_diffs += 1;
            eprintln!("cells differ for corners {corners:?}");
        }
    }
    assert_eq!(corner_diffs, 0, "box corners differing from VAD's arithmetic");
    assert_eq!(cell_diffs, 0, "boxes whose raster differs from cv2.fillPoly");
    assert!(painted_boxes > 3000, "most boxes are on the grid: {painted_boxes}");

    let mut quad_diffs = 0;
    for (q, r) in quads.iter().zip(out["quads"].as_array().unwrap()) {
        if painted(q) != cells_of(r) {
            quad_diffs += 1;
            eprintln!("cells differ for quad {q:?}");
        }
    }
    assert_eq!(quad_diffs, 0, "quadrilaterals whose raster differs from cv2.fillPoly");
}

#[test]
fn collision_flags_equal_vads_code_on_the_val_world_and_on_near_misses() {
    let mut frames = Vec::new();
    let mut ours = Vec::new();
    let mut push = |plan: Vec<(f64, f64)>, gt: &[(f64, f64)], objects: &[Vec<FutureBox>]| {
        let s = score_frame(&plan, gt, objects).expect("6 steps");
        frames.push(frame_json(&plan, gt, objects));
        ours.push(s.collision);
    };
    // Constant velocity on every val frame with 6 future steps (the world baseline).
    for i in 0..VAL_SCENES {
        for f in scene_frames(&scene(Split::Val, i)) {
            if f.gt.ego_future.len() < FUTURE_STEPS || f.gt.objects_future.len() < FUTURE_STEPS {
                continue;
            }
            let v = f.ego_speed as f64;
            let plan: Vec<(f64, f64)> = (1..=6).map(|t| (v * 0.5 * t as f64, 0.0)).collect();
            push(plan, &f.gt.ego_future, &f.gt.objects_future);
        }
    }
    // The four hand-built rules (their flags checked by hand in `the_four_rules_by_hand`).
    for (_, plan, gt, objects, ..) in four_rules() {
        push(plan, &gt, &objects);
    }
    // Near misses: agents within a metre or two of the plan, plans beyond the grid.
    let mut rng = Rng::new(7);
    for _ in 0..3000 {
        let speed = rng.range(0.0, 22.0);
        let gt: Vec<(f64, f64)> = (1..=6).map(|t| (speed * 0.5 * t as f64, rng.range(-0.3, 0.3))).collect();
        let plan: Vec<(f64, f64)> =
            gt.iter().map(|&(x, y)| (x + rng.range(-2.0, 2.0), y + rng.range(-1.5, 1.5))).collect();
        let objects: Vec<Vec<FutureBox>> = (0..6)
            .map(|t| {
                (0..rng.int(1, 4))
                    .map(|k| {
                        let ped = rng.chance(0.4);
                        let class = if rng.chance(0.05) {
                            Class::Hazard(drivingagent_world::scene::HazardKind::Debris)
                        } else if ped {
                            Class::Pedestrian
                        } else {
                            Class::Vehicle
                        };
                        FutureBox {
                            id: k as u32,
                            class,
                            bbox: Box2 {
                                x: plan[t].0 + rng.range(-5.0, 5.0),
                                y: plan[t].1 + rng.range(-3.0, 3.0),
                                yaw: rng.range(-3.2, 3.2),
                                length: if ped { rng.range(0.3, 0.9) } else { rng.range(3.5, 6.0) },
                                width: if ped { rng.range(0.3, 0.9) } else { rng.range(1.6, 2.2) },
                            },
                        }
                    })
                    .collect()
            })
            .collect();
        push(plan, &gt, &objects);
    }
    let theirs = reference_frames(&frames);
    assert_eq!(theirs.len(), ours.len());
    let mut differ = 0;
    let mut colliding = 0;
    for (k, (t, o)) in theirs.iter().zip(&ours).enumerate() {
        let t: Vec<bool> = t.as_array().unwrap().iter().map(|v| v.as_bool().unwrap()).collect();
        colliding += o.iter().filter(|c| **c).count();
        if t != o {
            differ += 1;
            if differ < 5 {
                eprintln!("frame {k}: VAD {t:?}, ours {o:?}");
            }
        }
    }
    assert_eq!(differ, 0, "frames whose collision flags differ from VAD's code");
    assert!(colliding > 500, "the cases exercise collisions: {colliding} colliding steps");
}

/// The four rules of VAD's code that an exact-geometry check does not share, one hand-built
/// frame each: (name, plan, GT, objects, step, VAD's flag at that step, the exact rule's flag).
/// The GT drives 20 m to the right of everything, so it never collides.
type Case = (&'static str, Vec<(f64, f64)>, Vec<(f64, f64)>, Vec<Vec<FutureBox>>, usize, bool, bool);

fn four_rules() -> Vec<Case> {
    let gt: Vec<(f64, f64)> = (1..=6).map(|t| (2.0 * t as f64, -20.0)).collect();
    let at = |step: usize, b: FutureBox| -> Vec<Vec<FutureBox>> {
        (0..6).map(|t| if t == step { vec![b.clone()] } else { vec![] }).collect()
    };
    let plan_at = |step: usize, p: (f64, f64)| -> Vec<(f64, f64)> {
        (0..6).map(|t| if t == step { p } else { (2.0 * (t + 1) as f64, -20.0) }).collect()
    };
    let ped = |x, y, yaw, length, width| FutureBox {
        id: 1,
        class: Class::Pedestrian,
        bbox: Box2 { x, y, yaw, length, width },
    };
    vec![
        // 1. Grid registration: a 0.5 m pedestrian whose rear edge x = 10.25 m lies on a VAD
        //    cell border rounds (half to even, 79.5 → 80) onto the row centred at x = 10.0 m;
        //    the ego at x = 7.7 m (front at 10.242 m) reaches that row but not the box.
        (
            "box edge on a cell border",
            plan_at(1, (7.7, 0.0)),
            gt.clone(),
            at(1, ped(10.5, 0.0, 0.0, 0.5, 0.5)),
            1,
            true,
            false,
        ),
        // 2. Agent boxes: a rotated 1.2 × 0.3 m box whose corner rounds onto the cell centred
        //    (2.0, 1.0) — 0.15 m outside the box's long side — which the ego block covers.
        (
            "rotated box edge pixel outside it",
            plan_at(2, (0.0, 0.0)),
            gt.clone(),
            at(2, ped(2.564, 1.265, 0.95, 1.2, 0.3)),
            2,
            true,
            false,
        ),
        // 3. Ego footprint: a pedestrian 0.1 m to the left of the ego's left side (y 1.025 …
        //    1.525 m): VAD's block reaches y = 1.0 m (a half-cell lateral offset) and the
        //    pedestrian is painted down to the cell centred y = 1.0 m.
        (
            "pedestrian 0.1 m left of the ego",
            plan_at(3, (0.0, 0.0)),
            gt.clone(),
            at(3, ped(0.5, 1.275, 0.0, 0.5, 0.5)),
            3,
            true,
            false,
        ),
        // 4. Grid edge: a plan 54 m ahead is clipped onto the border row (x = 50 m), where a
        //    vehicle at 48 … 52 m sits; the exact footprint (52.458 … 56.542 m) misses it.
        (
            "plan beyond 50 m",
            plan_at(5, (54.0, 0.0)),
            gt.clone(),
            at(
                5,
                FutureBox {
                    id: 2,
                    class: Class::Vehicle,
                    bbox: Box2 { x: 50.0, y: 0.0, yaw: 0.0, length: 4.0, width: 2.0 },
                },
            ),
            5,
            true,
            false,
        ),
    ]
}

#[test]
fn the_four_rules_by_hand() {
    for (name, plan, gt, objects, step, vad, exact) in four_rules() {
        let s = score_frame(&plan, &gt, &objects).unwrap();
        assert_eq!(s.collision[step], vad, "{name}: VAD rule");
        assert_eq!(s.collision_exact[step], exact, "{name}: exact rule");
        let others = (0..6).filter(|&t| t != step);
        assert!(others.clone().all(|t| !s.collision[t] && !s.collision_exact[t]), "{name}: other steps");
    }
}

#[test]
fn an_ego_block_far_ahead_is_clipped_onto_the_border_row() {
    // Rule 4 with VAD's own numbers, no Python needed: at x = 54 m the block's rows
    // 200 − (108 + 97..=104) are all negative and clip to row 0 (x = 50 m).
    let rows: Vec<usize> = VadOccupancy::ego_cells(54.0, 0.0).map(|(r, _)| r).collect();
    assert!(rows.iter().all(|&r| r == 0));
}
