//! The official nuScenes devkit (PyPI `nuscenes-devkit`, in the reference venv that
//! `tests/reference/provision-venv.sh` installs) loads what the project exports, and reads the
//! same ego poses, boxes and velocities the project does — within 1e-6 of the world itself.

use std::process::{Command, Stdio};

use drivingagent_world::geom::wrap_angle;
use drivingagent_world::nuscenes::{LoadOptions, NuScenesSource, Reference, VERSION, token, write_dataset};
use drivingagent_world::scene::{Split, scene};
use drivingagent_world::stream::FrameSource;
use serde_json::Value;

use crate::common::{python, root};

fn close(a: f64, b: f64, what: &str) {
    assert!((a - b).abs() < 1e-6, "{what}: {a} vs {b}");
}

#[test]
fn the_devkit_loads_an_exported_world_and_reads_what_the_project_reads() {
    let specs: Vec<_> = (0..3).map(|i| scene(Split::Val, i)).collect();
    let dir = tempfile::tempdir().unwrap();
    write_dataset(dir.path(), &specs).unwrap();
    let out = Command::new(python())
        .arg(root().join("tests/reference/nuscenes_roundtrip.py"))
        .arg(dir.path())
        .arg(VERSION)
        .stderr(Stdio::inherit())
        .output()
        .unwrap();
    assert!(out.status.success(), "the devkit could not load the exported dataset");
    let devkit: Vec<Value> = serde_json::from_slice(&out.stdout).unwrap();

    let mut src = NuScenesSource::open_with(
        dir.path(),
        LoadOptions { movable_objects_as_hazards: true, reference: Reference::Ego },
    )
    .unwrap();
    let mut n = 0;
    for spec in &specs {
        let snaps = drivingagent_world::frame::rollout(spec);
        for s in &snaps {
            let d = &devkit[n];
            let f = src.next_frame().unwrap().expect("the loader has as many samples as the devkit");
            n += 1;
            assert_eq!(d["scene"], spec.token().as_str());
            assert_eq!(d["channel"], "LIDAR_TOP");
            // The devkit against the world.
            let (x, y, yaw) =
                (d["ego"][0].as_f64().unwrap(), d["ego"][1].as_f64().unwrap(), d["ego"][2].as_f64().unwrap());
            close(x, s.ego.x, "ego x");
            close(y, s.ego.y, "ego y");
            close(wrap_angle(yaw - s.ego.yaw), 0.0, "ego yaw");
            let boxes = d["boxes"].as_array().unwrap();
            assert_eq!(boxes.len(), s.objects.len());
            for (b, o) in boxes.iter().zip(&s.objects) {
                assert_eq!(b["instance"], token("instance", &format!("{}/{}", spec.token(), o.id)).as_str());
                close(b["x"].as_f64().unwrap(), o.bbox.x, "box x");
                close(b["y"].as_f64().unwrap(), o.bbox.y, "box y");
                close(wrap_angle(b["yaw"].as_f64().unwrap() - o.bbox.yaw), 0.0, "box yaw");
                close(b["w"].as_f64().unwrap(), o.bbox.width, "box width");
                close(b["l"].as_f64().unwrap(), o.bbox.length, "box length");
            }
            // The project's loader against the devkit.
            let g = &f.gt.snapshot;
            close(g.ego.x, x, "loaded ego x");
            close(g.ego.y, y, "loaded ego y");
            close(wrap_angle(g.ego.yaw - yaw), 0.0, "loaded ego yaw");
            assert_eq!(g.objects.len(), boxes.len());
            for (o, b) in g.objects.iter().zip(boxes) {
                close(o.bbox.x, b["x"].as_f64().unwrap(), "loaded box x");
                close(wrap_angle(o.bbox.yaw - b["yaw"].as_f64().unwrap()), 0.0, "loaded box yaw");
                match (b["vx"].as_f64(), b["vy"].as_f64()) {
                    (Some(vx), Some(vy)) => {
                        close(o.velocity.0, vx, "velocity x");
                        close(o.velocity.1, vy, "velocity y");
                    }
                    _ => assert!(o.velocity.0.is_nan() && o.velocity.1.is_nan(), "NaN where the devkit has none"),
                }
            }
        }
    }
    assert_eq!(n, devkit.len());
    assert!(src.next_frame().unwrap().is_none());
    assert!(devkit.iter().any(|d| d["boxes"].as_array().unwrap().iter().any(|b| b["vx"].is_f64())), "velocities");
}
