//! Streams: recordings replay byte-identically; nuScenes tables load to the same ground truth;
//! bad input names the file and the token.

use drivingagent_world::closed::run_closed_loop;
use drivingagent_world::metrics::closed_loop_summary;
use drivingagent_world::nuscenes::{NuScenesSource, write_fixture};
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
fn nuscenes_tables_give_the_same_ground_truth_as_the_world() {
    let dir = tempfile::tempdir().unwrap();
    let specs: Vec<_> = (0..3).map(|i| scene(Split::Val, i)).collect();
    write_fixture(dir.path(), &specs).unwrap();
    let loaded = drain(&mut NuScenesSource::open(dir.path()).unwrap());
    assert_eq!(loaded.len(), 120);
    let world: Vec<Frame> = specs.iter().flat_map(scene_frames).collect();
    for (a, b) in loaded.iter().zip(&world) {
        assert_eq!(a.scene, b.scene);
        assert_eq!(a.gt.ego_future.len(), b.gt.ego_future.len());
        for (p, q) in a.gt.ego_future.iter().zip(&b.gt.ego_future) {
            assert!((p.0 - q.0).abs() < 1e-6 && (p.1 - q.1).abs() < 1e-6, "{p:?} vs {q:?}");
        }
        let count = |f: &Frame| f.gt.objects_future.iter().map(Vec::len).sum::<usize>();
        assert_eq!(count(a), count(b));
    }
    // Annotated objects are drawn into the BEV's object channels.
    assert!(loaded.iter().any(|f| f.bev.iter().any(|v| *v > 0.5)));
}

fn edit_table(dir: &std::path::Path, table: &str, f: impl FnOnce(&mut serde_json::Value)) {
    let p = dir.join(format!("{table}.json"));
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(p, serde_json::to_string(&v).unwrap()).unwrap();
}

#[test]
fn bad_nuscenes_input_names_the_file_and_the_token() {
    let fixture = || {
        let dir = tempfile::tempdir().unwrap();
        write_fixture(dir.path(), &[scene(Split::Val, 0)]).unwrap();
        dir
    };
    let open_err = |d: &tempfile::TempDir| NuScenesSource::open(d.path()).err().expect("must fail").to_string();

    let d = fixture();
    std::fs::remove_file(d.path().join("ego_pose.json")).unwrap();
    let e = open_err(&d);
    assert!(e.contains("missing table `ego_pose.json`"), "{e}");

    let d = fixture();
    edit_table(d.path(), "sample_annotation", |v| v[0]["instance_token"] = "no-such-instance".into());
    let e = open_err(&d);
    assert!(
        e.contains("dangling token `no-such-instance` (sample_annotation `ann-0-0-0`.instance_token)")
            && e.contains("instance.json"),
        "{e}"
    );

    let d = fixture();
    edit_table(d.path(), "sample", |v| {
        v[3].as_object_mut().unwrap().remove("timestamp");
    });
    let e = open_err(&d);
    assert!(e.contains("`sample.json`: record `s0-3` has no field `timestamp`"), "{e}");

    let d = fixture();
    edit_table(d.path(), "ego_pose", |v| v[2]["rotation"] = serde_json::json!([1.0, 0.0]));
    let e = open_err(&d);
    assert!(e.contains("`ego_pose.json`: record `pose-0-2`: field `rotation` must be an array of 4 numbers"), "{e}");

    let d = fixture();
    std::fs::write(d.path().join("category.json"), "{ not json").unwrap();
    let e = open_err(&d);
    assert!(e.contains("category.json`: not valid JSON"), "{e}");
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
