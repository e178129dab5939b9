//! The world is deterministic, and its scenario mix makes scheduling matter.

use drivingagent_world::frame::{BEV_CHANNELS, BEV_SIZE, render_bev};
use drivingagent_world::metrics::{OpenLoopAccumulator, Protocol, score_frame};
use drivingagent_world::rng::Rng;
use drivingagent_world::scene::{ScenarioKind, Split, VAL_SCENES, scene};
use drivingagent_world::sim::Class;
use drivingagent_world::{Frame, scene_frames};

fn val_frames() -> Vec<(drivingagent_world::SceneSpec, Vec<Frame>)> {
    (0..VAL_SCENES)
        .map(|i| {
            let s = scene(Split::Val, i);
            let f = scene_frames(&s);
            (s, f)
        })
        .collect()
}

#[test]
fn the_same_split_and_index_give_the_same_frames() {
    let a = scene_frames(&scene(Split::Val, 7));
    let b = scene_frames(&scene(Split::Val, 7));
    assert_eq!(a, b);
    let c = scene_frames(&scene(Split::Train, 7));
    assert_ne!(a[0].bev, c[0].bev, "splits differ");
    assert_eq!(a.len(), 40);
    assert_eq!(a[0].bev.len(), BEV_CHANNELS * BEV_SIZE * BEV_SIZE);
    assert!(a.windows(2).all(|w| w[1].event_time_ns - w[0].event_time_ns == 500_000_000));
}

#[test]
fn the_val_split_has_the_scenario_mix_scheduling_needs() {
    let scenes = val_frames();
    let frames: usize = scenes.iter().map(|(_, f)| f.len()).sum();
    assert_eq!(frames, 6000, "150 scenes × 40 frames, like nuScenes val");

    // Stationary waits: a real share of frames with the ego (nearly) stopped.
    let stopped = scenes.iter().flat_map(|(_, f)| f).filter(|f| f.ego_speed < 0.5).count() as f64 / frames as f64;
    // High-speed stretches.
    let fast = scenes.iter().flat_map(|(_, f)| f).filter(|f| f.ego_speed > 20.0).count() as f64 / frames as f64;
    // Crowded scenes: many agents at once.
    let crowded = scenes.iter().filter(|(_, f)| f.iter().any(|fr| fr.gt.snapshot.objects.len() >= 8)).count();
    // Long-tail hazards: a small share of scenes, visible for several frames each.
    let hazard_scenes: Vec<usize> =
        scenes.iter().map(|(_, f)| f.iter().filter(|fr| fr.gt.hazard_visible).count()).filter(|&n| n > 0).collect();
    let hazard_share = hazard_scenes.len() as f64 / VAL_SCENES as f64;
    // Instruction changes are rare.
    let changes = scenes.iter().flat_map(|(_, f)| f.windows(2)).filter(|w| w[0].instruction != w[1].instruction).count()
        as f64
        / frames as f64;
    eprintln!(
        "stopped {:.1} %, fast {:.1} %, crowded scenes {crowded}, hazard scenes {} ({:.1} %) visible {:?} frames, instruction changes {:.2} % of frames",
        stopped * 100.0,
        fast * 100.0,
        hazard_scenes.len(),
        hazard_share * 100.0,
        hazard_scenes,
        changes * 100.0
    );
    assert!(stopped > 0.05, "stationary waits: {stopped}");
    assert!(fast > 0.10, "high-speed stretches: {fast}");
    assert!(crowded >= 10, "crowded scenes: {crowded}");
    assert!((0.04..=0.11).contains(&hazard_share), "hazard share {hazard_share}");
    assert!(hazard_scenes.iter().all(|&n| n >= 3), "each hazard lasts several frames: {hazard_scenes:?}");
    assert!(changes > 0.0 && changes < 0.02, "instruction changes are rare: {changes}");
    for kind in [ScenarioKind::Urban, ScenarioKind::Highway, ScenarioKind::Crowded, ScenarioKind::Queue] {
        assert!(scenes.iter().any(|(s, _)| s.kind == kind), "{kind:?} present");
    }
}

#[test]
fn long_tail_hazards_are_in_the_open_set_view_and_not_in_the_closed_set_raster() {
    use drivingagent_world::frame::open_view;
    let (mut seen, mut drawn) = (0, 0);
    for i in 0..VAL_SCENES {
        let spec = scene(Split::Val, i);
        if spec.hazard.is_none() {
            continue;
        }
        for f in scene_frames(&spec).iter().filter(|f| f.gt.hazard_visible) {
            let ego = f.gt.snapshot.ego;
            let h = f.gt.snapshot.objects.iter().find(|o| matches!(o.class, Class::Hazard(_))).unwrap();
            let b = h.bbox.in_frame(&ego);
            let (r, c) = ((b.x + 32.0) as usize, (b.y + 32.0) as usize);
            seen += 1;
            // Noise is σ = 0.05; a painted cell is ≥ 0.4 (a box smaller than a cell may paint
            // a neighbour of the one holding its centre, or none).
            let view = open_view(f);
            let near = (r.saturating_sub(1)..(r + 2).min(BEV_SIZE))
                .flat_map(|rr| (c.saturating_sub(1)..(c + 2).min(BEV_SIZE)).map(move |cc| (rr, cc)));
            if near.map(|(rr, cc)| view[rr * BEV_SIZE + cc]).fold(f32::MIN, f32::max) > 0.25 {
                drawn += 1;
            }
            assert_eq!(open_view(f), view, "the view is deterministic");
            // The hazard alone paints nothing in any channel of the closed-set raster.
            let mut alone = f.gt.snapshot.clone();
            alone.objects.retain(|o| matches!(o.class, Class::Hazard(_)));
            let with = render_bev(&spec, &alone, None, &mut Rng::new(1));
            alone.objects.clear();
            let without = render_bev(&spec, &alone, None, &mut Rng::new(1));
            assert_eq!(with, without, "a hazard is drawn into the closed-set raster");
        }
    }
    assert!(seen > 30, "hazard frames: {seen}");
    assert!(drawn as f64 > 0.9 * seen as f64, "hazards are visible in the open-set view: {drawn}/{seen}");
}

#[test]
fn baselines_give_a_floor_and_a_ceiling() {
    let scenes = val_frames();
    let mut expert = OpenLoopAccumulator::default();
    let mut cv = OpenLoopAccumulator::default();
    let mut stop = OpenLoopAccumulator::default();
    for f in scenes.iter().flat_map(|(_, f)| f) {
        let gt = &f.gt;
        let v = f.ego_speed as f64;
        let cv_plan: Vec<(f64, f64)> = (1..=6).map(|t| (v * 0.5 * t as f64, 0.0)).collect();
        if let Some(s) = score_frame(&gt.ego_future, &gt.ego_future, &gt.objects_future) {
            expert.add(s);
        }
        if let Some(s) = score_frame(&cv_plan, &gt.ego_future, &gt.objects_future) {
            cv.add(s);
        }
        if let Some(s) = score_frame(&[(0.0, 0.0); 6], &gt.ego_future, &gt.objects_future) {
            stop.add(s);
        }
    }
    let (e, c, s) = (expert.result(Protocol::Vad), cv.result(Protocol::Vad), stop.result(Protocol::Vad));
    eprintln!("expert {e:?}\nconst-vel {c:?}\nstop {s:?}");
    assert_eq!(e.frames, 150 * 34, "frames with 6 future steps");
    assert_eq!(e.l2_avg(), 0.0);
    assert_eq!(e.collision_avg(), 0.0);
    assert!(c.l2_avg() > 0.1 && s.l2_avg() > c.l2_avg(), "stop is the floor on L2");
    assert!(c.collision_avg() > 0.0, "constant velocity collides sometimes");
}

#[test]
fn the_long_tail_slice_puts_a_sudden_hazard_within_reach_and_changes_nothing_else() {
    use drivingagent_world::frame::FUTURE_STEPS;
    use drivingagent_world::metrics::hazard_collisions;
    use drivingagent_world::scene::scene_with_hazard;
    let (mut frames, mut straight_hits) = (0, 0);
    for i in 0..12 {
        let (base, slice) = (scene(Split::Val, VAL_SCENES + i), scene_with_hazard(Split::Val, VAL_SCENES + i));
        let h = slice.hazard.clone().expect("every slice scene has a hazard");
        assert_eq!(scene_with_hazard(Split::Val, VAL_SCENES + i).hazard, Some(h.clone()), "deterministic");
        // Nothing but the hazard differs.
        assert_eq!(
            (base.vehicles, base.pedestrians, base.zones, base.instructions),
            (slice.vehicles.clone(), slice.pedestrians.clone(), slice.zones.clone(), slice.instructions.clone())
        );
        for f in scene_frames(&slice).iter().filter(|f| f.gt.hazard_visible && f.gt.ego_future.len() == FUTURE_STEPS) {
            frames += 1;
            // A plan that ignores the hazard: straight on at the current speed.
            let v = f.ego_speed as f64;
            let plan: Vec<(f64, f64)> = (1..=FUTURE_STEPS).map(|t| (v * 0.5 * t as f64, 0.0)).collect();
            if hazard_collisions(&plan, &f.gt.ego_future, &f.gt.objects_future).unwrap().iter().any(|c| *c) {
                straight_hits += 1;
            }
        }
    }
    assert!(frames > 100, "hazard frames in 12 slice scenes: {frames}");
    // The hazard matters: ignoring it hits it on a share of the frames the expert avoids it on.
    assert!(straight_hits * 20 > frames, "a plan ignoring the hazard hits it on {straight_hits} of {frames} frames");
}

#[test]
fn the_instruction_slice_changes_the_instruction_the_expert_obeys_and_nothing_else() {
    use drivingagent_world::frame::FUTURE_STEPS;
    use drivingagent_world::metrics::{InstructionContext, instruction_violated};
    use drivingagent_world::scene::{INSTRUCTION_SLICE_OFFSET, Instructed, scene_with_instruction};
    let (mut told, mut expert_broke) = (0, 0);
    // Frames just after the change with the ego moving: (frames, broken by ignoring it).
    let mut early = std::collections::HashMap::<Instructed, (usize, usize)>::new();
    let mut kinds = std::collections::HashSet::new();
    for i in 0..24 {
        let (base, slice) = (
            scene(Split::Val, VAL_SCENES + INSTRUCTION_SLICE_OFFSET + i),
            scene_with_instruction(Split::Val, VAL_SCENES + INSTRUCTION_SLICE_OFFSET + i),
        );
        assert_eq!(
            (&base.vehicles, &base.pedestrians, &base.zones, &base.hazard),
            (&slice.vehicles, &slice.pedestrians, &slice.zones, &slice.hazard),
            "nothing but the instruction differs"
        );
        assert_eq!(base.instructions[0], slice.instructions[0]);
        let (at, text) = slice.instructions[1].clone();
        let what = Instructed::of(&text).expect("the slice's instruction is obeyed");
        kinds.insert(what);
        assert_eq!(
            scene_with_instruction(Split::Val, VAL_SCENES + INSTRUCTION_SLICE_OFFSET + i).instructions,
            slice.instructions
        );
        assert_eq!(base.behaviour_at(30.0), None, "the splits' own instructions ask nothing");
        let (bf, sf) = (scene_frames(&base), scene_frames(&slice));
        // The expert drives the same until the change.
        for (b, s) in bf.iter().zip(&sf).take_while(|(b, _)| b.gt.snapshot.t < at) {
            assert_eq!(b.gt.snapshot.ego_s, s.gt.snapshot.ego_s);
        }
        for (k, f) in sf.iter().enumerate() {
            let t = f.gt.snapshot.t;
            if t < at || t >= at + 5.0 || f.gt.ego_future.len() < FUTURE_STEPS {
                continue;
            }
            let ctx = InstructionContext::of(&slice, &sf, k);
            assert_eq!(ctx.instructed, Some(what));
            told += 1;
            assert_eq!(instruction_violated(&f.gt.ego_future, &f.gt.ego_future, &ctx), Some(false));
            // Ignoring the instruction: the current speed, on along the lane it is in.
            let (snap, v) = (&f.gt.snapshot, f.ego_speed as f64);
            let plan: Vec<(f64, f64)> = (1..=FUTURE_STEPS)
                .map(|k| {
                    let p = slice.route.pose_at(snap.ego_s + v * 0.5 * k as f64, snap.ego_d);
                    snap.ego.to_local(p.x, p.y)
                })
                .collect();
            if t < at + 1.5 && v > 5.0 {
                let e = early.entry(what).or_default();
                e.0 += 1;
                e.1 += (instruction_violated(&plan, &f.gt.ego_future, &ctx) == Some(true)) as usize;
            }
            // A plan 1 m off the expert's everywhere still obeys.
            let near: Vec<(f64, f64)> = f.gt.ego_future.iter().map(|&(x, y)| (x + 1.0, y - 0.3)).collect();
            if instruction_violated(&near, &f.gt.ego_future, &ctx) == Some(true) {
                expert_broke += 1;
            }
        }
    }
    assert_eq!(kinds.len(), 3, "all three instructions drawn: {kinds:?}");
    assert!(told > 150, "targeted frames in 24 slice scenes: {told}");
    // The instruction matters: ignoring it breaks it on most frames right after the change.
    for (what, (n, broken)) in &early {
        assert!(*n >= 3 && broken * 4 > n * 3, "{what:?}: ignoring it broke it on {broken} of {n} early frames");
    }
    assert_eq!(early.len(), 3, "early frames of every instruction: {early:?}");
    assert_eq!(expert_broke, 0, "a plan 1 m from the obeying expert broke it");
}

#[test]
fn a_labelled_closed_loop_frame_is_the_experts_label_from_the_state_reached() {
    use drivingagent_world::closed::ClosedLoop;
    let spec = (0..VAL_SCENES).map(|i| scene(Split::Val, i)).find(|s| s.kind == ScenarioKind::Queue).unwrap();
    let open = scene_frames(&spec);
    let mut cl = ClosedLoop::new(&spec);
    // At the start the closed-loop state is the expert's: the label is the open-loop one.
    let first = cl.labelled_frame();
    assert_eq!(first.gt.ego_future, open[0].gt.ego_future);
    assert_eq!(first.gt.objects_future, open[0].gt.objects_future);
    assert_eq!(first.bev, open[0].bev);
    // Labelling forks the world: the run goes on as if it had not been asked.
    let mut twin = ClosedLoop::new(&spec);
    let fast: Vec<(f64, f64)> = (1..=6).map(|t| (8.0 * t as f64, 0.0)).collect();
    for _ in 0..6 {
        let _ = cl.labelled_frame();
        cl.step(&fast);
        twin.step(&fast);
    }
    assert_eq!(cl.frame().bev, twin.frame().bev);
    assert_eq!(cl.ego_pose(), twin.ego_pose());
    // Off the expert's path (driven at 16 m/s into a queue), the label is the expert's answer
    // from there: six steps, starting where the ego is, not where the expert would be.
    let here = cl.labelled_frame();
    assert_eq!(here.gt.ego_future.len(), 6);
    assert_eq!(here.gt.objects_future.len(), 6);
    assert_ne!(here.gt.ego_future, open[6].gt.ego_future);
    assert_eq!(here.gt.snapshot.ego, cl.ego_pose());
}
