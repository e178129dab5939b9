//! nuScenes-format tables: read `scene`, `sample`, `sample_data`, `ego_pose`,
//! `sample_annotation`, `instance` and `category` from a nuScenes-layout table folder (e.g.
//! `v1.0-mini/`) and produce, per sample, the ego's future trajectory, every object's future
//! boxes and a BEV raster of the annotated objects — the same [`Frame`] the world produces, so
//! the same metrics apply to real data. The map is not read: the road, route, light and zone
//! channels stay zero.
//!
//! [`write_fixture`] writes world scenes in this layout; the tests load them back.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde_json::{Value, json};

use crate::frame::{BEV_CHANNELS, BEV_SIZE, Frame, channel, ground_truth, paint_box, paint_trail, tokenize};
use crate::geom::{Box2, Pose};
use crate::scene::{HazardKind, NavCommand};
use crate::sim::{Class, Object, Snapshot};
use crate::stream::{FrameSource, StreamError};

pub const TABLES: [&str; 7] =
    ["scene", "sample", "sample_data", "ego_pose", "sample_annotation", "instance", "category"];

fn err(m: String) -> StreamError {
    StreamError::NuScenes(m)
}

struct Table {
    file: PathBuf,
    by_token: HashMap<String, Value>,
    order: Vec<String>,
}

impl Table {
    fn load(dir: &Path, name: &str) -> Result<Table, StreamError> {
        let file = dir.join(format!("{name}.json"));
        let text = std::fs::read_to_string(&file)
            .map_err(|e| err(format!("nuScenes folder `{}`: missing table `{name}.json` ({e})", dir.display())))?;
        let v: Value =
            serde_json::from_str(&text).map_err(|e| err(format!("`{}`: not valid JSON: {e}", file.display())))?;
        let Value::Array(records) = v else {
            return Err(err(format!("`{}`: expected a JSON array of records", file.display())));
        };
        let mut by_token = HashMap::new();
        let mut order = Vec::new();
        for (i, r) in records.into_iter().enumerate() {
            let token = r
                .get("token")
                .and_then(Value::as_str)
                .ok_or_else(|| err(format!("`{}`: record {i} has no string field `token`", file.display())))?
                .to_string();
            order.push(token.clone());
            by_token.insert(token, r);
        }
        Ok(Table { file, by_token, order })
    }

    fn get(&self, token: &str, referrer: &str) -> Result<&Value, StreamError> {
        self.by_token
            .get(token)
            .ok_or_else(|| err(format!("dangling token `{token}` ({referrer}): not in `{}`", self.file.display())))
    }

    fn name(&self) -> String {
        self.file.file_name().unwrap().to_string_lossy().into_owned()
    }
}

fn field<'a>(t: &Table, r: &'a Value, name: &str) -> Result<&'a Value, StreamError> {
    r.get(name).ok_or_else(|| {
        err(format!("`{}`: record `{}` has no field `{name}`", t.name(), r["token"].as_str().unwrap_or("?")))
    })
}

fn str_field<'a>(t: &Table, r: &'a Value, name: &str) -> Result<&'a str, StreamError> {
    field(t, r, name)?.as_str().ok_or_else(|| {
        err(format!("`{}`: record `{}`: field `{name}` is not a string", t.name(), r["token"].as_str().unwrap_or("?")))
    })
}

fn nums<const N: usize>(t: &Table, r: &Value, name: &str) -> Result<[f64; N], StreamError> {
    let bad = || {
        err(format!(
            "`{}`: record `{}`: field `{name}` must be an array of {N} numbers",
            t.name(),
            r["token"].as_str().unwrap_or("?")
        ))
    };
    let arr = field(t, r, name)?.as_array().ok_or_else(bad)?;
    if arr.len() != N {
        return Err(bad());
    }
    let mut out = [0.0; N];
    for (o, v) in out.iter_mut().zip(arr) {
        *o = v.as_f64().ok_or_else(bad)?;
    }
    Ok(out)
}

/// Yaw of a (w, x, y, z) quaternion.
fn yaw_of(q: [f64; 4]) -> f64 {
    let [w, x, y, z] = q;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

fn class_of(category: &str) -> Option<Class> {
    Some(if category.starts_with("vehicle.") {
        Class::Vehicle
    } else if category.starts_with("human.pedestrian") {
        Class::Pedestrian
    } else if category.starts_with("animal") {
        Class::Hazard(HazardKind::Animal)
    } else if category.starts_with("movable_object.debris") {
        Class::Hazard(HazardKind::Debris)
    } else if category.starts_with("movable_object.barrier") || category.starts_with("movable_object.trafficcone") {
        Class::Hazard(HazardKind::Barrier)
    } else {
        return None;
    })
}

struct Sample {
    timestamp_us: u64,
    ego: Pose,
    objects: Vec<Object>,
}

/// All frames of every scene of a nuScenes table folder, in scene order.
pub struct NuScenesSource {
    frames: std::vec::IntoIter<Frame>,
}

impl NuScenesSource {
    pub fn open(dir: &Path) -> Result<NuScenesSource, StreamError> {
        let mut tables = HashMap::new();
        for name in TABLES {
            tables.insert(name, Table::load(dir, name)?);
        }
        let (scenes, samples, sample_data, poses, anns, instances, categories) = (
            &tables["scene"],
            &tables["sample"],
            &tables["sample_data"],
            &tables["ego_pose"],
            &tables["sample_annotation"],
            &tables["instance"],
            &tables["category"],
        );
        // Index: sample -> ego pose (through its LIDAR_TOP key frame), sample -> annotations.
        let mut pose_of_sample: HashMap<String, Pose> = HashMap::new();
        for t in &sample_data.order {
            let r = &sample_data.by_token[t];
            let sample = str_field(sample_data, r, "sample_token")?;
            samples.get(sample, &format!("sample_data `{t}`.sample_token"))?;
            let key = field(sample_data, r, "is_key_frame")?.as_bool().unwrap_or(false);
            let lidar = str_field(sample_data, r, "filename")?.contains("LIDAR_TOP");
            if key && lidar {
                let pt = str_field(sample_data, r, "ego_pose_token")?;
                let p = poses.get(pt, &format!("sample_data `{t}`.ego_pose_token"))?;
                let tr = nums::<3>(poses, p, "translation")?;
                let q = nums::<4>(poses, p, "rotation")?;
                pose_of_sample.insert(sample.to_string(), Pose::new(tr[0], tr[1], yaw_of(q)));
            }
        }
        let mut anns_of_sample: HashMap<String, Vec<Object>> = HashMap::new();
        let mut instance_ids: HashMap<String, u32> = HashMap::new();
        for t in &anns.order {
            let r = &anns.by_token[t];
            let sample = str_field(anns, r, "sample_token")?;
            samples.get(sample, &format!("sample_annotation `{t}`.sample_token"))?;
            let inst_token = str_field(anns, r, "instance_token")?;
            let inst = instances.get(inst_token, &format!("sample_annotation `{t}`.instance_token"))?;
            let cat_token = str_field(instances, inst, "category_token")?;
            let cat = categories.get(cat_token, &format!("instance `{inst_token}`.category_token"))?;
            let Some(class) = class_of(str_field(categories, cat, "name")?) else { continue };
            let tr = nums::<3>(anns, r, "translation")?;
            let size = nums::<3>(anns, r, "size")?; // width, length, height
            let q = nums::<4>(anns, r, "rotation")?;
            let next = instance_ids.len() as u32 + 1;
            let id = *instance_ids.entry(inst_token.to_string()).or_insert(next);
            anns_of_sample.entry(sample.to_string()).or_default().push(Object {
                id,
                class,
                bbox: Box2 { x: tr[0], y: tr[1], yaw: yaw_of(q), length: size[1], width: size[0] },
                velocity: (0.0, 0.0),
            });
        }
        let mut frames = Vec::new();
        for st in &scenes.order {
            let sc = &scenes.by_token[st];
            let name = str_field(scenes, sc, "name")?.to_string();
            let mut token = str_field(scenes, sc, "first_sample_token")?.to_string();
            let mut chain: Vec<Sample> = Vec::new();
            loop {
                let s = samples.get(&token, &format!("scene `{st}` sample chain"))?;
                let ts = field(samples, s, "timestamp")?.as_u64().ok_or_else(|| {
                    err(format!("`sample.json`: record `{token}`: field `timestamp` is not an integer (µs)"))
                })?;
                let ego = *pose_of_sample
                    .get(&token)
                    .ok_or_else(|| err(format!("sample `{token}` has no LIDAR_TOP key frame in `sample_data.json`")))?;
                chain.push(Sample {
                    timestamp_us: ts,
                    ego,
                    objects: anns_of_sample.remove(&token).unwrap_or_default(),
                });
                let next = str_field(samples, s, "next")?;
                if next.is_empty() {
                    break;
                }
                token = next.to_string();
            }
            let snaps = snapshots(&chain);
            for i in 0..chain.len() {
                frames.push(frame_of(&name, &chain, &snaps, i));
            }
        }
        Ok(NuScenesSource { frames: frames.into_iter() })
    }
}

fn frame_of(scene: &str, chain: &[Sample], snaps: &[Snapshot], i: usize) -> Frame {
    let cur = &chain[i];
    let ego = cur.ego;
    let mut bev = vec![0.0f32; BEV_CHANNELS * BEV_SIZE * BEV_SIZE];
    // The previous sample's agents as the motion trail, as in the synthetic world's raster.
    paint_trail(&mut bev, i.checked_sub(1).map_or(&[][..], |p| &chain[p].objects[..]), &ego);
    for o in &cur.objects {
        let ch = match o.class {
            Class::Vehicle => channel::VEHICLE,
            Class::Pedestrian => channel::PEDESTRIAN,
            Class::Hazard(_) => channel::OTHER,
        };
        paint_box(&mut bev, ch, &o.bbox.in_frame(&ego), |_, _| 1.0);
    }
    Frame {
        scene: scene.to_string(),
        index: i,
        event_time_ns: cur.timestamp_us * 1000,
        bev,
        instruction: tokenize(""),
        instruction_text: String::new(),
        ego_speed: snaps[i].ego_v as f32,
        command: NavCommand::Straight,
        gt: ground_truth(snaps, i),
    }
}

/// The samples of a scene as world snapshots (speed from the next sample's displacement).
fn snapshots(chain: &[Sample]) -> Vec<Snapshot> {
    (0..chain.len())
        .map(|i| {
            let cur = &chain[i];
            let speed = chain.get(i + 1).map_or(0.0, |n| {
                let dt = (n.timestamp_us.saturating_sub(cur.timestamp_us)) as f64 / 1e6;
                if dt > 0.0 { (n.ego.x - cur.ego.x).hypot(n.ego.y - cur.ego.y) / dt } else { 0.0 }
            });
            Snapshot {
                t: cur.timestamp_us as f64 / 1e6,
                ego: cur.ego,
                ego_v: speed,
                ego_s: 0.0,
                ego_d: 0.0,
                objects: cur.objects.clone(),
                light: None,
            }
        })
        .collect()
}

impl FrameSource for NuScenesSource {
    fn next_frame(&mut self) -> Result<Option<Frame>, StreamError> {
        Ok(self.frames.next())
    }
}

fn quat(yaw: f64) -> Value {
    json!([(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()])
}

/// Write world scenes as a nuScenes-layout table folder (the fixture the loader is tested on).
pub fn write_fixture(dir: &Path, scenes: &[crate::SceneSpec]) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let (mut scene_t, mut sample_t, mut data_t, mut pose_t, mut ann_t, mut inst_t) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let category_t = vec![
        json!({"token": "cat-car", "name": "vehicle.car", "description": ""}),
        json!({"token": "cat-ped", "name": "human.pedestrian.adult", "description": ""}),
        json!({"token": "cat-debris", "name": "movable_object.debris", "description": ""}),
        json!({"token": "cat-animal", "name": "animal", "description": ""}),
        json!({"token": "cat-barrier", "name": "movable_object.barrier", "description": ""}),
    ];
    let mut instances: HashMap<(usize, u32), String> = HashMap::new();
    for (k, spec) in scenes.iter().enumerate() {
        let snaps = crate::frame::rollout(spec);
        let tok = |i: usize| format!("s{k}-{i}");
        for (i, s) in snaps.iter().enumerate() {
            let ts = 1_500_000_000_000_000u64 + (k as u64 * 100 + i as u64) * 500_000;
            sample_t.push(json!({
                "token": tok(i), "timestamp": ts, "scene_token": format!("scene-{k}"),
                "prev": if i == 0 { String::new() } else { tok(i - 1) },
                "next": if i + 1 == snaps.len() { String::new() } else { tok(i + 1) },
            }));
            pose_t.push(json!({"token": format!("pose-{k}-{i}"), "timestamp": ts, "translation": [s.ego.x, s.ego.y, 0.0], "rotation": quat(s.ego.yaw)}));
            data_t.push(json!({
                "token": format!("sd-{k}-{i}"), "sample_token": tok(i), "ego_pose_token": format!("pose-{k}-{i}"),
                "calibrated_sensor_token": "cs-lidar", "timestamp": ts, "fileformat": "pcd", "is_key_frame": true,
                "filename": format!("samples/LIDAR_TOP/{k}-{i}.pcd.bin"), "prev": "", "next": "",
            }));
            for (n, o) in s.objects.iter().enumerate() {
                let inst = instances.entry((k, o.id)).or_insert_with(|| format!("inst-{k}-{}", o.id)).clone();
                let cat = match o.class {
                    Class::Vehicle => "cat-car",
                    Class::Pedestrian => "cat-ped",
                    Class::Hazard(HazardKind::Debris) => "cat-debris",
                    Class::Hazard(HazardKind::Animal) => "cat-animal",
                    Class::Hazard(HazardKind::Barrier) => "cat-barrier",
                };
                if !inst_t.iter().any(|v: &Value| v["token"] == inst) {
                    inst_t.push(json!({"token": inst, "category_token": cat, "nbr_annotations": 0, "first_annotation_token": "", "last_annotation_token": ""}));
                }
                ann_t.push(json!({
                    "token": format!("ann-{k}-{i}-{n}"), "sample_token": tok(i), "instance_token": inst,
                    "translation": [o.bbox.x, o.bbox.y, 0.8], "size": [o.bbox.width, o.bbox.length, 1.6],
                    "rotation": quat(o.bbox.yaw), "prev": "", "next": "", "attribute_tokens": [], "visibility_token": "4",
                    "num_lidar_pts": 10, "num_radar_pts": 0,
                }));
            }
        }
        scene_t.push(json!({
            "token": format!("scene-{k}"), "name": spec.token(), "description": format!("{:?}", spec.kind),
            "log_token": "log-0", "nbr_samples": snaps.len(), "first_sample_token": tok(0), "last_sample_token": tok(snaps.len() - 1),
        }));
    }
    for (name, rows) in [
        ("scene", scene_t),
        ("sample", sample_t),
        ("sample_data", data_t),
        ("ego_pose", pose_t),
        ("sample_annotation", ann_t),
        ("instance", inst_t),
        ("category", category_t),
    ] {
        std::fs::write(dir.join(format!("{name}.json")), serde_json::to_string_pretty(&Value::Array(rows))?)?;
    }
    Ok(())
}
