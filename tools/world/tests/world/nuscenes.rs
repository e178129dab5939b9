//! The nuScenes loader reads what nuScenes means (ego speed from the past, VAD's command,
//! wrapped yaws, the devkit's velocities, categories mapped deliberately), the writer writes a
//! complete dataset, and bad input gets an error naming the table, the token and the field.

use std::path::{Path, PathBuf};

use drivingagent_world::frame::Frame;
use drivingagent_world::geom::{Box2, Pose, wrap_angle};
use drivingagent_world::nuscenes::{
    LoadOptions, NuScenesSource, Reference, TABLES, class_of, command_of, write_dataset,
};
use drivingagent_world::scene::{NavCommand, Split, scene};
use drivingagent_world::sim::Class;
use drivingagent_world::stream::FrameSource;
use drivingagent_world::{SceneSpec, scene_frames};
use serde_json::Value;

fn drain(src: &mut dyn FrameSource) -> Vec<Frame> {
    let mut v = Vec::new();
    while let Some(f) = src.next_frame().unwrap() {
        v.push(f);
    }
    v
}

fn dataset(specs: &[SceneSpec]) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let tables = write_dataset(dir.path(), specs).unwrap();
    (dir, tables)
}

fn read(tables: &Path, table: &str) -> Value {
    serde_json::from_str(&std::fs::read_to_string(tables.join(format!("{table}.json"))).unwrap()).unwrap()
}

fn edit(tables: &Path, table: &str, f: impl FnOnce(&mut Vec<Value>)) {
    let Value::Array(mut v) = read(tables, table) else { panic!() };
    f(&mut v);
    std::fs::write(tables.join(format!("{table}.json")), serde_json::to_string(&v).unwrap()).unwrap();
}

fn open_err(dir: &Path) -> String {
    NuScenesSource::open(dir).err().expect("must fail").to_string()
}

const ALL: LoadOptions = LoadOptions { movable_objects_as_hazards: true, reference: Reference::Ego };
const EGO: LoadOptions = LoadOptions { movable_objects_as_hazards: false, reference: Reference::Ego };

#[test]
fn a_written_dataset_has_all_13_tables_and_reads_back_to_the_worlds_ground_truth() {
    let specs: Vec<_> = (0..3).map(|i| scene(Split::Val, i)).collect();
    let (dir, tables) = dataset(&specs);
    for t in TABLES {
        assert!(tables.join(format!("{t}.json")).is_file(), "{t}.json");
    }
    // Tokens are 32 hex digits.
    for r in read(&tables, "sample").as_array().unwrap() {
        let t = r["token"].as_str().unwrap();
        assert!(t.len() == 32 && t.chars().all(|c| c.is_ascii_hexdigit()), "{t}");
    }
    // The dataroot and the table folder both open.
    let loaded = drain(&mut NuScenesSource::open_with(dir.path(), ALL).unwrap());
    assert_eq!(drain(&mut NuScenesSource::open_with(&tables, ALL).unwrap()).len(), loaded.len());
    let world: Vec<Frame> = specs.iter().flat_map(scene_frames).collect();
    assert_eq!(loaded.len(), world.len());
    for (a, b) in loaded.iter().zip(&world) {
        assert_eq!((a.scene.as_str(), a.index), (b.scene.as_str(), b.index));
        assert_eq!(a.gt.ego_future.len(), b.gt.ego_future.len());
        for (p, q) in a.gt.ego_future.iter().zip(&b.gt.ego_future) {
            assert!((p.0 - q.0).abs() < 1e-6 && (p.1 - q.1).abs() < 1e-6, "{p:?} vs {q:?}");
        }
        for (sa, sb) in a.gt.objects_future.iter().zip(&b.gt.objects_future) {
            assert_eq!(sa.len(), sb.len());
            for (x, y) in sa.iter().zip(sb) {
                assert_eq!(x.class, y.class);
                let (u, v) = (&x.bbox, &y.bbox);
                assert!((u.x - v.x).abs() < 1e-6 && (u.y - v.y).abs() < 1e-6, "{u:?} vs {v:?}");
                assert!(wrap_angle(u.yaw - v.yaw).abs() < 1e-6 && (u.length - v.length).abs() < 1e-9);
                assert!(u.yaw > -std::f64::consts::PI && u.yaw <= std::f64::consts::PI);
            }
        }
    }
    assert!(loaded.iter().any(|f| f.bev.iter().any(|v| *v > 0.5)), "annotated objects are drawn");
}

#[test]
fn ego_speed_comes_from_the_past_and_no_input_depends_on_a_later_pose() {
    let spec = scene(Split::Val, 1);
    let (_dir, tables) = dataset(std::slice::from_ref(&spec));
    let frames = drain(&mut NuScenesSource::open_with(&tables, EGO).unwrap());
    let snaps = drivingagent_world::frame::rollout(&spec);
    assert_eq!(frames[0].ego_speed, 0.0, "the first key frame has no earlier pose");
    for i in 1..frames.len() {
        let d = (snaps[i].ego.x - snaps[i - 1].ego.x).hypot(snaps[i].ego.y - snaps[i - 1].ego.y);
        assert!((frames[i].ego_speed as f64 - d / 0.5).abs() < 1e-4, "frame {i}");
    }
    // Move every pose and box after sample k far away: frames 0..=k keep their inputs.
    let k = 20;
    let later: Vec<String> = read(&tables, "sample").as_array().unwrap()[k + 1..]
        .iter()
        .map(|r| r["token"].as_str().unwrap().to_string())
        .collect();
    let later_poses: Vec<String> = read(&tables, "sample_data")
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| later.iter().any(|t| r["sample_token"] == t.as_str()))
        .map(|r| r["ego_pose_token"].as_str().unwrap().to_string())
        .collect();
    edit(&tables, "ego_pose", |v| {
        for r in v.iter_mut().filter(|r| later_poses.iter().any(|t| r["token"] == t.as_str())) {
            r["translation"][0] = (r["translation"][0].as_f64().unwrap() + 37.0).into();
        }
    });
    edit(&tables, "sample_annotation", |v| {
        for r in v.iter_mut().filter(|r| later.iter().any(|t| r["sample_token"] == t.as_str())) {
            r["translation"][1] = (r["translation"][1].as_f64().unwrap() - 11.0).into();
        }
    });
    let moved = drain(&mut NuScenesSource::open_with(&tables, EGO).unwrap());
    for i in 0..=k {
        assert_eq!(moved[i].ego_speed, frames[i].ego_speed, "frame {i}: speed");
        assert_eq!(moved[i].bev, frames[i].bev, "frame {i}: BEV");
        assert_eq!(moved[i].instruction, frames[i].instruction);
    }
    assert_ne!(moved[k + 1].ego_speed, frames[k + 1].ego_speed, "the edit took effect");
}

#[test]
fn a_sweep_between_key_frames_gives_the_speed_over_half_a_second() {
    let (_dir, tables) = dataset(&[scene(Split::Val, 2)]);
    let data = read(&tables, "sample_data");
    let (k1, k2) = (data[1].clone(), data[2].clone());
    let poses = read(&tables, "ego_pose");
    let pose_of =
        |sd: &Value| poses.as_array().unwrap().iter().find(|p| p["token"] == sd["ego_pose_token"]).unwrap().clone();
    let (p1, p2) = (pose_of(&k1), pose_of(&k2));
    // A sweep 0.25 s before key frame 2, placed 3 m off: key frame 2 must look past it to key
    // frame 1 (0.5 s back), not use it.
    let ts = (k1["timestamp"].as_u64().unwrap() + k2["timestamp"].as_u64().unwrap()) / 2;
    let mut sweep_pose = p1.clone();
    sweep_pose["token"] = "sweep-pose".into();
    sweep_pose["timestamp"] = ts.into();
    sweep_pose["translation"][1] = (sweep_pose["translation"][1].as_f64().unwrap() + 3.0).into();
    edit(&tables, "ego_pose", |v| v.push(sweep_pose));
    let mut sweep = k1.clone();
    for (f, val) in [("token", "sweep"), ("ego_pose_token", "sweep-pose"), ("prev", ""), ("next", "")] {
        sweep[f] = val.into();
    }
    sweep["timestamp"] = ts.into();
    sweep["is_key_frame"] = false.into();
    sweep["prev"] = k1["token"].clone();
    sweep["next"] = k2["token"].clone();
    edit(&tables, "sample_data", |v| {
        v[1]["next"] = "sweep".into();
        v[2]["prev"] = "sweep".into();
        v.push(sweep);
    });
    let frames = drain(&mut NuScenesSource::open_with(&tables, EGO).unwrap());
    let d = (p2["translation"][0].as_f64().unwrap() - p1["translation"][0].as_f64().unwrap())
        .hypot(p2["translation"][1].as_f64().unwrap() - p1["translation"][1].as_f64().unwrap());
    assert!((frames[2].ego_speed as f64 - d / 0.5).abs() < 1e-4, "{} vs {}", frames[2].ego_speed, d / 0.5);
}

#[test]
fn by_default_poses_are_the_lidar_sensors_as_vad_uses_them() {
    let spec = scene(Split::Val, 4);
    let (_dir, tables) = dataset(std::slice::from_ref(&spec));
    let lidar = drain(&mut NuScenesSource::open(&tables).unwrap());
    let ego = drain(&mut NuScenesSource::open_with(&tables, EGO).unwrap());
    let cs = &read(&tables, "calibrated_sensor")[0];
    let (mx, my) = (cs["translation"][0].as_f64().unwrap(), cs["translation"][1].as_f64().unwrap());
    let q: Vec<f64> = cs["rotation"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let (w, x, y, z) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    let mount_yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    for (l, e) in lidar.iter().zip(&ego) {
        let (pl, pe) = (&l.gt.snapshot.ego, &e.gt.snapshot.ego);
        let (wx, wy) = pe.to_world(mx, my);
        assert!((pl.x - wx).abs() < 1e-9 && (pl.y - wy).abs() < 1e-9);
        assert!(wrap_angle(pl.yaw - (pe.yaw + mount_yaw + std::f64::consts::FRAC_PI_2)).abs() < 1e-9);
        // The LiDAR sits 0.94 m ahead of the ego pose: its future path is the ego's, shifted.
        assert!((pl.x - pe.x).hypot(pl.y - pe.y) > 0.9);
    }
}

#[test]
fn the_command_is_vads_lateral_threshold_rule() {
    let fut = |y: f64| (1..=6).map(|t| (t as f64 * 2.0, y * t as f64 / 6.0)).collect::<Vec<_>>();
    assert_eq!(command_of(&fut(-2.0)), NavCommand::Right);
    assert_eq!(command_of(&fut(-1.99)), NavCommand::Straight);
    assert_eq!(command_of(&fut(1.99)), NavCommand::Straight);
    assert_eq!(command_of(&fut(2.0)), NavCommand::Left);
    // Near the end of a scene: the last available position; none: straight.
    assert_eq!(command_of(&[(1.0, 0.5), (2.0, 2.5)]), NavCommand::Left);
    assert_eq!(command_of(&[]), NavCommand::Straight);
    // On loaded scenes it follows the future: turning scenes get turn commands.
    let specs: Vec<_> = (0..12).map(|i| scene(Split::Val, i)).collect();
    let (_dir, tables) = dataset(&specs);
    let frames = drain(&mut NuScenesSource::open(&tables).unwrap());
    for f in &frames {
        assert_eq!(f.command, command_of(&f.gt.ego_future));
    }
    assert!(frames.iter().any(|f| f.command != NavCommand::Straight), "some frames turn");
}

#[test]
fn yaw_in_the_ego_frame_is_wrapped() {
    let b = Box2 { x: 1.0, y: 0.0, yaw: 3.0, length: 4.0, width: 2.0 };
    let e = b.in_frame(&Pose::new(0.0, 0.0, -3.0));
    assert!((e.yaw - (6.0 - std::f64::consts::TAU)).abs() < 1e-12, "{}", e.yaw);
    assert_eq!(wrap_angle(0.5), 0.5);
    assert_eq!(wrap_angle(-std::f64::consts::PI), std::f64::consts::PI);
}

#[test]
fn velocities_are_the_devkits_centred_differences() {
    let (_dir, tables) = dataset(&[scene(Split::Val, 0)]);
    let frames = drain(&mut NuScenesSource::open(&tables).unwrap());
    let snaps = drivingagent_world::frame::rollout(&scene(Split::Val, 0));
    let i = 10;
    for o in &frames[i].gt.snapshot.objects {
        let at = |j: usize| snaps[j].objects.iter().find(|p| p.id == o.id).map(|p| (p.bbox.x, p.bbox.y));
        match (at(i - 1), at(i + 1)) {
            (Some(a), Some(b)) => {
                assert!((o.velocity.0 - (b.0 - a.0) / 1.0).abs() < 1e-6, "{:?}", o.velocity);
                assert!((o.velocity.1 - (b.1 - a.1) / 1.0).abs() < 1e-6);
            }
            (None, None) => assert!(o.velocity.0.is_nan()),
            _ => assert!(o.velocity.0.is_finite()),
        }
    }
}

#[test]
fn categories_map_deliberately() {
    let d = LoadOptions::default();
    for c in ["vehicle.car", "vehicle.bus.bendy", "vehicle.motorcycle", "vehicle.bicycle", "vehicle.emergency.police"] {
        assert_eq!(class_of(c, d), Some(Class::Vehicle), "{c}");
    }
    for c in ["human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.wheelchair"] {
        assert_eq!(class_of(c, d), Some(Class::Pedestrian), "{c}");
    }
    assert!(matches!(class_of("animal", d), Some(Class::Hazard(_))));
    for c in
        ["movable_object.barrier", "movable_object.trafficcone", "movable_object.debris", "static_object.bicycle_rack"]
    {
        assert_eq!(class_of(c, d), None, "{c} is not a long-tail hazard by default");
    }
    assert!(matches!(class_of("movable_object.barrier", ALL), Some(Class::Hazard(_))));
    assert_eq!(class_of("static_object.bicycle_rack", ALL), None);
}

#[test]
fn bad_input_names_the_table_the_token_and_the_field() {
    let fixture = |n: usize| dataset(&(0..n).map(|i| scene(Split::Val, i)).collect::<Vec<_>>());
    let tok = |tables: &Path, table: &str, i: usize| read(tables, table)[i]["token"].as_str().unwrap().to_string();

    let (_d, t) = fixture(1);
    std::fs::remove_file(t.join("ego_pose.json")).unwrap();
    assert!(open_err(&t).contains("missing table `ego_pose.json`"));

    let (_d, t) = fixture(1);
    let ann = tok(&t, "sample_annotation", 0);
    edit(&t, "sample_annotation", |v| v[0]["instance_token"] = "no-such-instance".into());
    let e = open_err(&t);
    assert!(
        e.contains(&format!("dangling token `no-such-instance` (sample_annotation `{ann}`.instance_token)")),
        "{e}"
    );

    let (_d, t) = fixture(1);
    let s3 = tok(&t, "sample", 3);
    edit(&t, "sample", |v| {
        v[3].as_object_mut().unwrap().remove("timestamp");
    });
    assert!(open_err(&t).contains(&format!("`sample.json`: record `{s3}` has no field `timestamp`")));

    let (_d, t) = fixture(1);
    let p2 = tok(&t, "ego_pose", 2);
    edit(&t, "ego_pose", |v| v[2]["rotation"] = serde_json::json!([1.0, 0.0]));
    assert!(
        open_err(&t)
            .contains(&format!("`ego_pose.json`: record `{p2}`: field `rotation` must be an array of 4 numbers"))
    );

    let (_d, t) = fixture(1);
    std::fs::write(t.join("category.json"), "{ not json").unwrap();
    assert!(open_err(&t).contains("category.json`: not valid JSON"));

    // A cycle in sample.next: an error, not a hang.
    let (_d, t) = fixture(1);
    let (s0, s5) = (tok(&t, "sample", 0), tok(&t, "sample", 5));
    edit(&t, "sample", |v| v[5]["next"] = s0.clone().into());
    let e = open_err(&t);
    assert!(e.contains("comes back to sample") && e.contains("a cycle") && e.contains(&s0), "{e} ({s5})");

    // `next` into another scene.
    let (_d, t) = fixture(2);
    let n0 = read(&t, "scene")[0]["nbr_samples"].as_u64().unwrap() as usize;
    let first1 = tok(&t, "sample", n0);
    edit(&t, "sample", |v| v[n0 - 1]["next"] = first1.clone().into());
    let e = open_err(&t);
    assert!(e.contains(&format!("record `{first1}`")) && e.contains("field `scene_token`"), "{e}");

    // A duplicated scene record.
    let (_d, t) = fixture(1);
    edit(&t, "scene", |v| {
        let again = v[0].clone();
        v.push(again)
    });
    let e = open_err(&t);
    assert!(e.contains("`scene.json`: token") && e.contains("appears twice"), "{e}");

    // Two scene records sharing a sample chain.
    let (_d, t) = fixture(1);
    edit(&t, "scene", |v| {
        let mut again = v[0].clone();
        again["token"] = "0123456789abcdef0123456789abcdef".into();
        v.push(again)
    });
    let e = open_err(&t);
    assert!(e.contains("is reached from scene") || e.contains("field `scene_token`"), "{e}");

    // is_key_frame as a string.
    let (_d, t) = fixture(1);
    let sd0 = tok(&t, "sample_data", 0);
    edit(&t, "sample_data", |v| v[0]["is_key_frame"] = "true".into());
    let e = open_err(&t);
    assert!(
        e.contains(&format!("`sample_data.json`: record `{sd0}`: field `is_key_frame` must be true or false")),
        "{e}"
    );

    // A non-unit quaternion is an error; a nearly-unit one is normalised.
    let (_d, t) = fixture(1);
    let p4 = tok(&t, "ego_pose", 4);
    edit(&t, "ego_pose", |v| v[4]["rotation"] = serde_json::json!([2.0, 0.0, 0.0, 0.0]));
    let e = open_err(&t);
    assert!(e.contains(&format!("record `{p4}`: field `rotation` is not a unit quaternion (norm 2)")), "{e}");
    let (_d, t) = fixture(1);
    edit(&t, "ego_pose", |v| {
        for q in v[4]["rotation"].as_array_mut().unwrap() {
            *q = (q.as_f64().unwrap() * (1.0 + 1e-5)).into();
        }
    });
    assert!(NuScenesSource::open(&t).is_ok());

    // A timestamp going backwards.
    let (_d, t) = fixture(1);
    let s7 = tok(&t, "sample", 7);
    edit(&t, "sample", |v| v[7]["timestamp"] = (v[6]["timestamp"].as_u64().unwrap() - 1).into());
    let e = open_err(&t);
    assert!(e.contains(&format!("record `{s7}`: field `timestamp`")) && e.contains("is not after"), "{e}");

    // No LIDAR_TOP: the sensor is a camera.
    let (_d, t) = fixture(1);
    edit(&t, "sensor", |v| v[0]["channel"] = "CAM_FRONT".into());
    let e = open_err(&t);
    assert!(e.contains("has no LIDAR_TOP key frame"), "{e}");

    // A folder with no tables.
    let empty = tempfile::tempdir().unwrap();
    assert!(open_err(empty.path()).contains("no `scene.json`"));
}
