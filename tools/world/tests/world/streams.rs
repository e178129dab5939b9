//! Streams: recordings replay byte-identically; bad input names the file; closed loop scores
//! (nuScenes: `nuscenes.rs` and `nuscenes_devkit.rs`).

use drivingagent_world::closed::run_closed_loop;
use drivingagent_world::metrics::closed_loop_summary;
use drivingagent_world::scene::{Split, scene};
use drivingagent_world::stream::{FrameSource, RecordedSource, StreamError, WorldSource, encode, record};
use drivingagent_world::{Frame, scene_frames};

fn drain(src: &mut dyn FrameSource) -> Vec<Frame> {
    let mut v = Vec::new();
    while let Some(f) = src.next_frame().unwrap() {
        v.push(f);
    }
    v
}

/// The world source renders a frame per `next_frame` (`SceneFrames`), not a scene's worth at
/// its first frame: the stream is still every scene's frames in order, scene boundaries and
/// the end included, value for value what the whole scene rendered at once gives.
#[test]
fn the_world_source_renders_frame_by_frame_the_frames_of_its_scenes() {
    let streamed = drain(&mut WorldSource::new(Split::Val, 2..5));
    let whole: Vec<Frame> = (2..5).flat_map(|i| scene_frames(&scene(Split::Val, i))).collect();
    assert_eq!(streamed.len(), 120);
    assert_eq!(streamed, whole);
    let mut one = drivingagent_world::SceneFrames::new(scene(Split::Val, 7));
    assert_eq!(one.size_hint(), (40, Some(40)));
    let third = one.nth(2).unwrap();
    assert_eq!(one.size_hint(), (37, Some(37)), "frames are rendered when asked for, one at a time");
    assert_eq!(third, scene_frames(&scene(Split::Val, 7))[2]);
    assert!(drain(&mut WorldSource::new(Split::Val, 3..3)).is_empty());
}

#[test]
fn a_recording_replays_byte_identically_with_event_times() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("val.darec");
    let n = record(&mut WorldSource::new(Split::Val, 0..3), &path).unwrap();
    assert_eq!(n, 120);
    let original = drain(&mut WorldSource::new(Split::Val, 0..3));
    let replay = drain(&mut RecordedSource::open(&path).unwrap());
    assert_eq!(replay, original);
    // Re-recording the replay gives the same bytes.
    let again = dir.path().join("again.darec");
    record(&mut RecordedSource::open(&path).unwrap(), &again).unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), std::fs::read(&again).unwrap());
}

#[test]
fn a_truncated_recording_reports_the_last_whole_frame_and_replays_up_to_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cut.darec");
    record(&mut WorldSource::new(Split::Val, 0..1), &path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let frame_len = 4 + encode(&scene_frames(&scene(Split::Val, 0))[0]).len();
    // Keep 5 whole frames and half of the sixth.
    std::fs::write(&path, &bytes[..8 + 5 * frame_len + frame_len / 2]).unwrap();
    let mut src = RecordedSource::open(&path).unwrap();
    let mut got = Vec::new();
    let e = loop {
        match src.next_frame() {
            Ok(Some(f)) => got.push(f),
            Ok(None) => panic!("a truncated file must say so"),
            Err(e) => break e,
        }
    };
    assert_eq!(got.len(), 5);
    assert!(matches!(&e, StreamError::Truncated { frames: 5, .. }), "{e}");
    assert!(e.to_string().contains("last whole frame: scene val-0000, frame 4"), "{e}");
    assert!(src.next_frame().unwrap().is_none());
    std::fs::write(&path, b"not a recording").unwrap();
    assert!(matches!(RecordedSource::open(&path), Err(StreamError::BadMagic { .. })));
}

#[test]
fn closed_loop_scores_the_expert_high_and_stopping_zero() {
    let specs: Vec<_> = (0..12).map(|i| scene(Split::Val, i)).collect();
    let mut follow = Vec::new();
    let mut stop = Vec::new();
    for s in &specs {
        // "Replay the expert": plan the expert's open-loop GT from the same state is not
        // available closed-loop, so drive at the scene's cruise speed along the route.
        let cruise = s.cruise;
        follow.push(run_closed_loop(s, &mut |f: &Frame| {
            let v = (f.ego_speed as f64 + 1.0).min(cruise);
            (1..=6).map(|t| (v * 0.5 * t as f64, 0.0)).collect()
        }));
        stop.push(run_closed_loop(s, &mut |_f: &Frame| vec![(0.0, 0.0); 6]));
    }
    let (ds_stop, sr_stop) = closed_loop_summary(&stop);
    // Stopping only covers the braking distance from the initial speed.
    assert!(stop.iter().all(|r| r.completion < 35.0), "{stop:?}");
    assert_eq!(sr_stop, 0.0);
    assert!(stop.iter().all(|r| r.infractions.timeout == 1));
    let (ds_follow, _) = closed_loop_summary(&follow);
    assert!(ds_follow > ds_stop, "driving forward beats stopping: {ds_follow} vs {ds_stop}");
    // A planner that ignores the world gets infractions somewhere in 12 scenes.
    assert!(follow.iter().any(|r| r.infractions.any()), "{follow:?}");
}

#[test]
fn a_forked_closed_loop_leaves_the_original_untouched() {
    use drivingagent_world::closed::ClosedLoop;
    let spec = scene(Split::Val, 3);
    let cruise = |f: &Frame| -> Vec<(f64, f64)> {
        let v = (f.ego_speed as f64 + 1.0).min(12.0);
        (1..=6).map(|t| (v * 0.5 * t as f64, 0.0)).collect()
    };
    let mut a = ClosedLoop::new(&spec);
    for _ in 0..10 {
        let f = a.frame();
        a.step(&cruise(&f));
    }
    // The fork brakes for the rest of the route; the original keeps cruising.
    let mut fork = a.clone();
    while !fork.done() {
        fork.step(&[]);
    }
    while !a.done() {
        let f = a.frame();
        a.step(&cruise(&f));
    }
    let direct = drivingagent_world::closed::run_closed_loop(&spec, &mut |f: &Frame| cruise(f));
    assert_eq!(a.result(), direct, "forking and driving the fork changed nothing of the original");
    assert!(fork.result().completion < a.result().completion);
}

#[test]
fn driving_in_a_closed_lane_counts_as_outside_the_route_lanes() {
    use drivingagent_world::scene::ZoneRule;
    let spec = (0..VAL_SCENES_FOR_ZONES)
        .map(|i| scene(Split::Val, i))
        .find(|s| {
            s.command == drivingagent_world::scene::NavCommand::Straight
                && s.zones.iter().any(|z| z.rule == ZoneRule::NoEntryLeftLane)
        })
        .expect("a straight val scene with a closed left lane");
    let mut open = spec.clone();
    open.zones.retain(|z| z.rule != ZoneRule::NoEntryLeftLane);
    // Along the left lane's centre at 8 m/s.
    let route = spec.route.clone();
    let left = |f: &Frame| -> Vec<(f64, f64)> {
        let snap = &f.gt.snapshot;
        (1..=6)
            .map(|t| {
                let p = route.pose_at(snap.ego_s + 4.0 * t as f64, 3.5);
                snap.ego.to_local(p.x, p.y)
            })
            .collect()
    };
    let (closed_run, open_run) = (run_closed_loop(&spec, &mut |f| left(f)), run_closed_loop(&open, &mut |f| left(f)));
    assert_eq!(open_run.infractions.off_route_pct, 0.0, "the open left lane is a route lane");
    assert!(closed_run.infractions.off_route_pct > 0.0, "{closed_run:?}");
    assert!(closed_run.driving_score() < open_run.driving_score());
}

const VAL_SCENES_FOR_ZONES: usize = 150;
