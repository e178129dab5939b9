//! nuScenes, read as the official devkit reads it, and the world written as a dataset the devkit
//! loads unchanged.
//!
//! **Reading** ([`NuScenesSource`]): a dataroot (`DIR/<version>/*.json`) or the table folder
//! itself. Per key-frame sample of every scene, in scene order, the same [`Frame`] the world
//! produces, so the same metrics apply to real data:
//! - the ego pose is the `ego_pose` of the sample's `LIDAR_TOP` key frame, found through
//!   `sample_data → calibrated_sensor → sensor.channel == "LIDAR_TOP"` (as the devkit builds
//!   `sample['data']`);
//! - **ego speed comes from the past only**: the displacement from the `LIDAR_TOP` record about
//!   0.5 s earlier (walking `sample_data.prev`, sweeps at 20 Hz and key frames alike, until at
//!   least [`SPEED_WINDOW_S`] back or the chain ends), divided by the time between them. The
//!   first key frame of a scene with no earlier `LIDAR_TOP` record has speed 0 (nothing in the
//!   past says otherwise);
//! - **the driving command** is VAD's converter's rule (`vad_nuscenes_converter.py`): the last
//!   of the 6 future ego positions (the last available one near a scene's end, the current
//!   position when there is none), 2 m or more to the right → Right, 2 m or more to the left →
//!   Left, else Straight. Like VAD it is derived from the ground-truth future: it is the
//!   protocol's navigation intent, not an estimate;
//! - object boxes in the ego frame with yaw wrapped to (−π, π]; **object velocities** as the
//!   devkit's `box_velocity` computes them (centred difference over the annotation's `prev`
//!   and `next`, at most 1.5 s apart — 3 s for a centred difference — else NaN, as the devkit);
//!   they are ground truth, not an input of any tool;
//! - the BEV raster paints the annotated vehicles, pedestrians and long-tail objects and the
//!   previous sample's agents as the motion trail; the map is not read (road, route, light and
//!   zone channels stay zero).
//!
//! **Categories** (nuScenes → the world's classes; the table is also in the README):
//!
//! | nuScenes category | class |
//! |---|---|
//! | `vehicle.*` (car, truck, bus.bendy, bus.rigid, trailer, construction, emergency.*, motorcycle, bicycle) | vehicle |
//! | `human.pedestrian.*` (adult, child, construction_worker, police_officer, personal_mobility, stroller, wheelchair) | pedestrian |
//! | `animal` | long-tail hazard (animal) |
//! | `movable_object.*` (barrier, trafficcone, pushable_pullable, debris) | not loaded; long-tail hazard only with [`LoadOptions::movable_objects_as_hazards`] |
//! | `static_object.bicycle_rack`, anything else | not loaded |
//!
//! VAD's collision check counts the vehicle and pedestrian classes (its `category_index`), so
//! the mapping keeps its figures comparable; barriers and cones, on most nuScenes frames, would
//! otherwise turn the "hazard visible" flag on nearly everywhere.
//!
//! **Bad input** gets an error naming the table, the token and the field: a missing or
//! malformed table, a duplicated token, a dangling reference, `is_key_frame` that is not a
//! boolean, a quaternion whose norm is not within [`QUAT_NORM_TOLERANCE`] of 1 (within it, it is
//! normalised), a cycle in `sample.next`, a `next` that leads into another scene, a sample
//! reached from two scenes, a timestamp that does not increase along a chain, a sample without a
//! `LIDAR_TOP` key frame.
//!
//! **Writing** ([`write_dataset`]): world scenes as a complete nuScenes dataroot — all 13
//! tables, 32-hex tokens, `prev`/`next` chains of samples, sample data and annotations,
//! instance counts with first and last annotations, a log and a map record — that
//! `NuScenes(version=VERSION, dataroot=DIR)` of the devkit loads unchanged
//! (`drivingagent export-nuscenes`).

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use serde_json::{Value, json};

use crate::frame::{
    BEV_CHANNELS, BEV_SIZE, FUTURE_STEPS, Frame, channel, ground_truth, paint_box, paint_trail, tokenize,
};
use crate::geom::{Box2, Pose};
use crate::scene::{HazardKind, NavCommand};
use crate::sim::{Class, Object, Snapshot};
use crate::stream::{FrameSource, StreamError};

/// The dataset version folder [`write_dataset`] writes.
pub const VERSION: &str = "v1.0-drivingagent";
/// The 13 tables of a nuScenes release (what the devkit loads).
pub const TABLES: [&str; 13] = [
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
];
/// The tables the loader reads.
const READ: [&str; 9] = [
    "scene",
    "sample",
    "sample_data",
    "ego_pose",
    "calibrated_sensor",
    "sensor",
    "sample_annotation",
    "instance",
    "category",
];
/// How far back the ego speed looks (s).
pub const SPEED_WINDOW_S: f64 = 0.5;
/// A quaternion whose norm is further than this from 1 is an error; closer, it is normalised.
pub const QUAT_NORM_TOLERANCE: f64 = 1e-3;
/// VAD's lateral threshold for a turn command (m).
pub const COMMAND_LATERAL_M: f64 = 2.0;
/// The devkit's `box_velocity` default `max_time_diff` (s).
const MAX_TIME_DIFF_S: f64 = 1.5;

fn err(m: String) -> StreamError {
    StreamError::NuScenes(m)
}

/// The frame trajectories and boxes are expressed in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Reference {
    /// The `LIDAR_TOP` sensor's pose (ego pose ∘ `calibrated_sensor`), turned so that x points
    /// forward: what VAD's converter uses (`get_global_sensor_pose`), so its L2 and collision
    /// figures can be put beside VAD's.
    #[default]
    Lidar,
    /// The `ego_pose` itself (the rear-axle centre).
    Ego,
}

/// How nuScenes is read: the reference frame and how categories become the world's classes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LoadOptions {
    /// Load `movable_object.*` as long-tail hazards (debris as debris, the rest as barriers).
    pub movable_objects_as_hazards: bool,
    pub reference: Reference,
}

/// The world class of a nuScenes category (see the module's table); `None`: not loaded.
pub fn class_of(category: &str, opts: LoadOptions) -> Option<Class> {
    if category.starts_with("vehicle.") {
        Some(Class::Vehicle)
    } else if category.starts_with("human.pedestrian.") {
        Some(Class::Pedestrian)
    } else if category == "animal" {
        Some(Class::Hazard(HazardKind::Animal))
    } else if let Some(kind) = category.strip_prefix("movable_object.") {
        opts.movable_objects_as_hazards.then_some(Class::Hazard(if kind == "debris" {
            HazardKind::Debris
        } else {
            HazardKind::Barrier
        }))
    } else {
        None
    }
}

struct Table {
    name: &'static str,
    by_token: HashMap<String, Value>,
    order: Vec<String>,
}

impl Table {
    fn load(dir: &Path, name: &'static str) -> Result<Table, StreamError> {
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
                .ok_or_else(|| err(format!("`{name}.json`: record {i} has no string field `token`")))?
                .to_string();
            if by_token.contains_key(&token) {
                return Err(err(format!("`{name}.json`: token `{token}` appears twice (record {i})")));
            }
            order.push(token.clone());
            by_token.insert(token, r);
        }
        Ok(Table { name, by_token, order })
    }

    fn get(&self, token: &str, referrer: &str) -> Result<&Value, StreamError> {
        self.by_token
            .get(token)
            .ok_or_else(|| err(format!("dangling token `{token}` ({referrer}): not in `{}.json`", self.name)))
    }

    fn field<'a>(&self, r: &'a Value, name: &str) -> Result<&'a Value, StreamError> {
        r.get(name).ok_or_else(|| err(format!("`{}.json`: record `{}` has no field `{name}`", self.name, tok(r))))
    }

    fn bad(&self, r: &Value, name: &str, what: &str) -> StreamError {
        err(format!("`{}.json`: record `{}`: field `{name}` {what}", self.name, tok(r)))
    }

    fn str<'a>(&self, r: &'a Value, name: &str) -> Result<&'a str, StreamError> {
        self.field(r, name)?.as_str().ok_or_else(|| self.bad(r, name, "is not a string"))
    }

    fn bool(&self, r: &Value, name: &str) -> Result<bool, StreamError> {
        let v = self.field(r, name)?;
        v.as_bool().ok_or_else(|| self.bad(r, name, &format!("must be true or false, not {v}")))
    }

    fn timestamp(&self, r: &Value) -> Result<u64, StreamError> {
        self.field(r, "timestamp")?.as_u64().ok_or_else(|| self.bad(r, "timestamp", "is not an integer (µs)"))
    }

    fn nums<const N: usize>(&self, r: &Value, name: &str) -> Result<[f64; N], StreamError> {
        let bad = || self.bad(r, name, &format!("must be an array of {N} numbers"));
        let arr = self.field(r, name)?.as_array().ok_or_else(bad)?;
        if arr.len() != N {
            return Err(bad());
        }
        let mut out = [0.0; N];
        for (o, v) in out.iter_mut().zip(arr) {
            *o = v.as_f64().filter(|x| x.is_finite()).ok_or_else(bad)?;
        }
        Ok(out)
    }

    /// A (w, x, y, z) rotation, normalised; an error if its norm is far from 1.
    fn quat(&self, r: &Value, name: &str) -> Result<[f64; 4], StreamError> {
        let q = self.nums::<4>(r, name)?;
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if (n - 1.0).abs() > QUAT_NORM_TOLERANCE {
            return Err(self.bad(r, name, &format!("is not a unit quaternion (norm {n})")));
        }
        Ok(q.map(|v| v / n))
    }
}

fn tok(r: &Value) -> &str {
    r["token"].as_str().unwrap_or("?")
}

/// Yaw of a unit (w, x, y, z) quaternion (the devkit's `quaternion_yaw` for rotations about
/// any axis: the heading of the rotated x axis in the ground plane).
fn yaw_of(q: [f64; 4]) -> f64 {
    let [w, x, y, z] = q;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

struct Sample {
    timestamp_us: u64,
    ego: Pose,
    ego_speed: f64,
    objects: Vec<Object>,
}

/// All frames of every scene of a nuScenes dataset, in scene order.
pub struct NuScenesSource {
    frames: std::vec::IntoIter<Frame>,
}

/// The folder holding the tables: `dir` itself, or its only `v*` subfolder that has them.
pub fn table_folder(dir: &Path) -> Result<PathBuf, StreamError> {
    if dir.join("scene.json").is_file() {
        return Ok(dir.to_path_buf());
    }
    let entries = std::fs::read_dir(dir).map_err(|e| err(format!("nuScenes folder `{}`: {e}", dir.display())))?;
    let mut found: Vec<PathBuf> =
        entries.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.join("scene.json").is_file()).collect();
    found.sort();
    match found.len() {
        1 => Ok(found.remove(0)),
        0 => Err(err(format!(
            "nuScenes folder `{}`: no `scene.json` in it or in a version folder under it (e.g. `v1.0-mini/`)",
            dir.display()
        ))),
        _ => Err(err(format!(
            "nuScenes folder `{}`: several version folders ({}); name one",
            dir.display(),
            found.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
        ))),
    }
}

/// One `LIDAR_TOP` sample-data record.
struct Lidar {
    timestamp_us: u64,
    pose: Pose,
    prev: String,
}

impl NuScenesSource {
    pub fn open(dir: &Path) -> Result<NuScenesSource, StreamError> {
        Self::open_with(dir, LoadOptions::default())
    }

    pub fn open_with(dir: &Path, opts: LoadOptions) -> Result<NuScenesSource, StreamError> {
        let dir = table_folder(dir)?;
        let mut t = HashMap::new();
        for name in READ {
            t.insert(name, Table::load(&dir, name)?);
        }
        let (scenes, samples, sample_data, poses) = (&t["scene"], &t["sample"], &t["sample_data"], &t["ego_pose"]);
        let (calibrated, sensors) = (&t["calibrated_sensor"], &t["sensor"]);
        let (anns, instances, categories) = (&t["sample_annotation"], &t["instance"], &t["category"]);

        // LIDAR_TOP through calibrated_sensor → sensor.channel, with each one's mounting
        // (translation in the ego frame, yaw of the sensor's x axis).
        let mut lidar_cs: HashMap<&str, (f64, f64, f64)> = HashMap::new();
        for ct in &calibrated.order {
            let c = &calibrated.by_token[ct];
            let st = calibrated.str(c, "sensor_token")?;
            let s = sensors.get(st, &format!("calibrated_sensor `{ct}`.sensor_token"))?;
            if sensors.str(s, "channel")? == "LIDAR_TOP" {
                let tr = calibrated.nums::<3>(c, "translation")?;
                let q = calibrated.quat(c, "rotation")?;
                lidar_cs.insert(ct.as_str(), (tr[0], tr[1], yaw_of(q)));
            }
        }
        let mut lidar: HashMap<&str, Lidar> = HashMap::new();
        let mut key_of_sample: HashMap<&str, &str> = HashMap::new();
        for sdt in &sample_data.order {
            let r = &sample_data.by_token[sdt];
            let cs = sample_data.str(r, "calibrated_sensor_token")?;
            calibrated.get(cs, &format!("sample_data `{sdt}`.calibrated_sensor_token"))?;
            let key = sample_data.bool(r, "is_key_frame")?;
            let Some(&(mx, my, myaw)) = lidar_cs.get(cs) else {
                continue;
            };
            let pt = sample_data.str(r, "ego_pose_token")?;
            let p = poses.get(pt, &format!("sample_data `{sdt}`.ego_pose_token"))?;
            let tr = poses.nums::<3>(p, "translation")?;
            let q = poses.quat(p, "rotation")?;
            let ego = Pose::new(tr[0], tr[1], yaw_of(q));
            let pose = match opts.reference {
                Reference::Ego => ego,
                Reference::Lidar => {
                    // The sensor's pose in the world; its x axis points right, y forward: turn
                    // it by +90° so that x points forward as in the project's frames.
                    let (x, y) = ego.to_world(mx, my);
                    Pose::new(x, y, crate::geom::wrap_angle(ego.yaw + myaw + std::f64::consts::FRAC_PI_2))
                }
            };
            lidar.insert(
                sdt,
                Lidar { timestamp_us: sample_data.timestamp(r)?, pose, prev: sample_data.str(r, "prev")?.to_string() },
            );
            if key {
                let st = sample_data.str(r, "sample_token")?;
                samples.get(st, &format!("sample_data `{sdt}`.sample_token"))?;
                if let Some(other) = key_of_sample.insert(st, sdt) {
                    return Err(err(format!(
                        "`sample_data.json`: sample `{st}` has two LIDAR_TOP key frames, `{other}` and `{sdt}`"
                    )));
                }
            }
        }

        // Annotations per sample, with the devkit's velocity.
        let sample_time =
            |st: &str, referrer: &str| -> Result<u64, StreamError> { samples.timestamp(samples.get(st, referrer)?) };
        let mut objects_of_sample: HashMap<&str, Vec<Object>> = HashMap::new();
        let mut instance_ids: HashMap<&str, u32> = HashMap::new();
        for at in &anns.order {
            let r = &anns.by_token[at];
            let st = anns.str(r, "sample_token")?;
            samples.get(st, &format!("sample_annotation `{at}`.sample_token"))?;
            let it = anns.str(r, "instance_token")?;
            let inst = instances.get(it, &format!("sample_annotation `{at}`.instance_token"))?;
            let ct = instances.str(inst, "category_token")?;
            let cat = categories.get(ct, &format!("instance `{it}`.category_token"))?;
            let Some(class) = class_of(categories.str(cat, "name")?, opts) else { continue };
            let tr = anns.nums::<3>(r, "translation")?;
            let size = anns.nums::<3>(r, "size")?; // width, length, height
            let q = anns.quat(r, "rotation")?;
            let velocity = box_velocity(anns, r, &sample_time)?;
            let next = instance_ids.len() as u32 + 1;
            let id = *instance_ids.entry(it).or_insert(next);
            objects_of_sample.entry(st).or_default().push(Object {
                id,
                class,
                bbox: Box2 { x: tr[0], y: tr[1], yaw: yaw_of(q), length: size[1], width: size[0] },
                velocity,
            });
        }

        // The scenes' sample chains.
        let mut owner: HashMap<&str, &str> = HashMap::new();
        let mut frames = Vec::new();
        for sct in &scenes.order {
            let sc = &scenes.by_token[sct];
            let name = scenes.str(sc, "name")?.to_string();
            let mut token: &str = scenes.str(sc, "first_sample_token")?;
            samples.get(token, &format!("scene `{sct}`.first_sample_token"))?;
            let mut chain: Vec<Sample> = Vec::new();
            let mut seen: HashSet<&str> = HashSet::new();
            let mut last_ts: Option<(u64, &str)> = None;
            loop {
                let s = samples.get(token, &format!("scene `{sct}` sample chain"))?;
                if !seen.insert(token) {
                    return Err(err(format!(
                        "`sample.json`: the `next` chain of scene `{sct}` comes back to sample `{token}` (a cycle)"
                    )));
                }
                if let Some(other) = owner.insert(token, sct) {
                    return Err(err(format!(
                        "`sample.json`: sample `{token}` is reached from scene `{other}` and from scene `{sct}`"
                    )));
                }
                let in_scene = samples.str(s, "scene_token")?;
                if in_scene != sct {
                    return Err(err(format!(
                        "`sample.json`: record `{token}`, reached from scene `{sct}`'s `next` chain: field `scene_token` is `{in_scene}`"
                    )));
                }
                let ts = samples.timestamp(s)?;
                if let Some((prev_ts, prev)) = last_ts
                    && ts <= prev_ts
                {
                    return Err(err(format!(
                        "`sample.json`: record `{token}`: field `timestamp` {ts} is not after that of the previous sample `{prev}` ({prev_ts})"
                    )));
                }
                last_ts = Some((ts, token));
                let sdt = *key_of_sample
                    .get(token)
                    .ok_or_else(|| err(format!("sample `{token}` has no LIDAR_TOP key frame in `sample_data.json`")))?;
                let cur = &lidar[sdt];
                chain.push(Sample {
                    timestamp_us: ts,
                    ego: cur.pose,
                    ego_speed: past_speed(&lidar, sdt, sample_data)?,
                    objects: objects_of_sample.remove(token).unwrap_or_default(),
                });
                let next = samples.str(s, "next")?;
                if next.is_empty() {
                    break;
                }
                token = next;
            }
            if let Some(last) = sc.get("last_sample_token").and_then(Value::as_str)
                && last != token
            {
                return Err(err(format!(
                    "`scene.json`: record `{sct}`: field `last_sample_token` is `{last}`, but its `next` chain ends at `{token}`"
                )));
            }
            let snaps = snapshots(&chain);
            for i in 0..chain.len() {
                frames.push(frame_of(&name, &chain, &snaps, i));
            }
        }
        Ok(NuScenesSource { frames: frames.into_iter() })
    }
}

/// The devkit's `NuScenes.box_velocity(token, max_time_diff=1.5)` in the ground plane.
fn box_velocity(
    anns: &Table,
    cur: &Value,
    sample_time: &dyn Fn(&str, &str) -> Result<u64, StreamError>,
) -> Result<(f64, f64), StreamError> {
    let (prev, next) = (anns.str(cur, "prev")?, anns.str(cur, "next")?);
    if prev.is_empty() && next.is_empty() {
        return Ok((f64::NAN, f64::NAN));
    }
    let at = tok(cur);
    let first = if prev.is_empty() { cur } else { anns.get(prev, &format!("sample_annotation `{at}`.prev"))? };
    let last = if next.is_empty() { cur } else { anns.get(next, &format!("sample_annotation `{at}`.next"))? };
    let (p0, p1) = (anns.nums::<3>(first, "translation")?, anns.nums::<3>(last, "translation")?);
    let t_of = |r: &Value| -> Result<f64, StreamError> {
        let st = anns.str(r, "sample_token")?;
        Ok(1e-6 * sample_time(st, &format!("sample_annotation `{}`.sample_token", tok(r)))? as f64)
    };
    let dt = t_of(last)? - t_of(first)?;
    let max = if !prev.is_empty() && !next.is_empty() { 2.0 * MAX_TIME_DIFF_S } else { MAX_TIME_DIFF_S };
    if dt > max {
        return Ok((f64::NAN, f64::NAN));
    }
    Ok(((p1[0] - p0[0]) / dt, (p1[1] - p0[1]) / dt))
}

/// Speed at a key frame from earlier `LIDAR_TOP` records only (see the module docs).
fn past_speed(lidar: &HashMap<&str, Lidar>, key: &str, sample_data: &Table) -> Result<f64, StreamError> {
    let cur = &lidar[key];
    let mut at = key;
    let mut back: Option<&Lidar> = None;
    let mut steps = 0usize;
    loop {
        let r = &lidar[at];
        if r.prev.is_empty() {
            break;
        }
        let p = lidar.get(r.prev.as_str()).ok_or_else(|| {
            err(format!(
                "`sample_data.json`: record `{at}`: field `prev` `{}` is not a LIDAR_TOP record of `sample_data.json`",
                r.prev
            ))
        })?;
        if p.timestamp_us >= r.timestamp_us {
            let rec = sample_data.get(at, "LIDAR_TOP chain")?;
            return Err(sample_data.bad(
                rec,
                "timestamp",
                &format!("{} is not after that of its `prev` `{}` ({})", r.timestamp_us, r.prev, p.timestamp_us),
            ));
        }
        steps += 1;
        if steps > lidar.len() {
            return Err(err(format!("`sample_data.json`: the `prev` chain of `{key}` has a cycle")));
        }
        back = Some(p);
        at = r.prev.as_str();
        if (cur.timestamp_us - p.timestamp_us) as f64 / 1e6 >= SPEED_WINDOW_S - 1e-3 {
            break;
        }
    }
    Ok(back.map_or(0.0, |b| {
        let dt = (cur.timestamp_us - b.timestamp_us) as f64 / 1e6;
        (cur.pose.x - b.pose.x).hypot(cur.pose.y - b.pose.y) / dt
    }))
}

/// VAD's command rule on the ego frame's future (x forward, y left).
pub fn command_of(ego_future: &[(f64, f64)]) -> NavCommand {
    let (_, lateral) = ego_future[..ego_future.len().min(FUTURE_STEPS)].last().copied().unwrap_or((0.0, 0.0));
    if lateral <= -COMMAND_LATERAL_M {
        NavCommand::Right
    } else if lateral >= COMMAND_LATERAL_M {
        NavCommand::Left
    } else {
        NavCommand::Straight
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
            // Long-tail objects are in the open-set view (`frame::open_view`), as in the world.
            Class::Hazard(_) => continue,
        };
        paint_box(&mut bev, ch, &o.bbox.in_frame(&ego), |_, _| 1.0);
    }
    let gt = ground_truth(snaps, i);
    Frame {
        scene: scene.to_string(),
        index: i,
        event_time_ns: cur.timestamp_us * 1000,
        bev,
        instruction: tokenize(""),
        instruction_text: String::new(),
        ego_speed: cur.ego_speed as f32,
        command: command_of(&gt.ego_future),
        gt,
    }
}

fn snapshots(chain: &[Sample]) -> Vec<Snapshot> {
    chain
        .iter()
        .map(|cur| Snapshot {
            t: cur.timestamp_us as f64 / 1e6,
            ego: cur.ego,
            ego_v: cur.ego_speed,
            ego_s: 0.0,
            ego_d: 0.0,
            objects: cur.objects.clone(),
            light: None,
        })
        .collect()
}

impl FrameSource for NuScenesSource {
    fn next_frame(&mut self) -> Result<Option<Frame>, StreamError> {
        Ok(self.frames.next())
    }
}

/// A deterministic 32-hex token (128 bits of FNV-1a over `kind` and `key`).
pub fn token(kind: &str, key: &str) -> String {
    let mut h: [u64; 2] = [0xcbf2_9ce4_8422_2325, 0x6c62_272e_07bb_0142];
    for (k, seed) in h.iter_mut().zip([0u8, 0x5a]) {
        for b in kind.bytes().chain([0, seed]).chain(key.bytes()) {
            *k ^= b as u64;
            *k = k.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    format!("{:016x}{:016x}", h[0], h[1])
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut c = 0xffff_ffffu32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xedb8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

/// A 1 × 1 black 8-bit greyscale PNG (stored deflate block, no compression library): the map
/// mask the devkit's `MapMask` requires to exist. The world's road map is not exported.
fn placeholder_png() -> Vec<u8> {
    let chunk = |out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]| {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let start = out.len();
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        let crc = crc32(&out[start..]);
        out.extend_from_slice(&crc.to_be_bytes());
    };
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&1u32.to_be_bytes());
    ihdr.extend_from_slice(&1u32.to_be_bytes());
    ihdr.extend_from_slice(&[8, 0, 0, 0, 0]);
    chunk(&mut png, b"IHDR", &ihdr);
    // zlib: header, one final stored block of the scan line [filter 0, pixel 0], Adler-32.
    let raw = [0u8, 0u8];
    let (mut a, mut b) = (1u32, 0u32);
    for &x in &raw {
        a = (a + x as u32) % 65_521;
        b = (b + a) % 65_521;
    }
    let mut z = vec![0x78, 0x01, 0x01, 2, 0, !2u8, 0xff];
    z.extend_from_slice(&raw);
    z.extend_from_slice(&((b << 16) | a).to_be_bytes());
    chunk(&mut png, b"IDAT", &z);
    chunk(&mut png, b"IEND", &[]);
    png
}

fn quat(yaw: f64) -> Value {
    json!([(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()])
}

fn category_name(c: Class) -> &'static str {
    match c {
        Class::Vehicle => "vehicle.car",
        Class::Pedestrian => "human.pedestrian.adult",
        Class::Hazard(HazardKind::Debris) => "movable_object.debris",
        Class::Hazard(HazardKind::Animal) => "animal",
        Class::Hazard(HazardKind::Barrier) => "movable_object.barrier",
    }
}

/// Write world scenes as a nuScenes dataroot: `dir/VERSION/*.json` (all 13 tables) and
/// `dir/maps/`. Returns the table folder. The world's long-tail objects are written under
/// their nuScenes categories (`movable_object.debris`, `movable_object.barrier`, `animal`),
/// so [`LoadOptions::movable_objects_as_hazards`] reads them back as hazards.
pub fn write_dataset(dir: &Path, scenes: &[crate::SceneSpec]) -> std::io::Result<PathBuf> {
    let tables = dir.join(VERSION);
    std::fs::create_dir_all(&tables)?;
    std::fs::create_dir_all(dir.join("maps"))?;
    std::fs::write(dir.join("maps/drivingagent-world.png"), placeholder_png())?;
    let log = token("log", "world");
    let sensor = token("sensor", "LIDAR_TOP");
    let cs = token("calibrated_sensor", "LIDAR_TOP");
    let categories =
        ["vehicle.car", "human.pedestrian.adult", "movable_object.debris", "movable_object.barrier", "animal"];
    let category_t: Vec<Value> = categories
        .iter()
        .map(|n| json!({"token": token("category", n), "name": n, "description": format!("{n} (DrivingAgent reference world)")}))
        .collect();
    let attribute_t: Vec<Value> = [
        "vehicle.moving",
        "vehicle.stopped",
        "vehicle.parked",
        "cycle.with_rider",
        "cycle.without_rider",
        "pedestrian.sitting_lying_down",
        "pedestrian.standing",
        "pedestrian.moving",
    ]
    .iter()
    .map(|n| json!({"token": token("attribute", n), "name": n, "description": ""}))
    .collect();
    let visibility_t: Vec<Value> = [("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100")]
        .iter()
        .map(|(t, l)| json!({"token": t, "level": l, "description": format!("visibility of whole object is between {l}")}))
        .collect();
    let sensor_t = vec![json!({"token": sensor, "channel": "LIDAR_TOP", "modality": "lidar"})];
    // LIDAR_TOP mounted as on the nuScenes vehicles (x right, y forward: a −90° yaw).
    let calibrated_t = vec![json!({
        "token": cs, "sensor_token": sensor, "translation": [0.943713, 0.0, 1.84023],
        "rotation": [0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817],
        "camera_intrinsic": [],
    })];
    let log_t = vec![json!({
        "token": log, "logfile": "drivingagent-world", "vehicle": "drivingagent-ego",
        "date_captured": "2026-01-01", "location": "drivingagent-world",
    })];
    let map_t = vec![json!({
        "token": token("map", "world"), "log_tokens": [log], "category": "semantic_prior",
        "filename": "maps/drivingagent-world.png",
    })];
    let (mut scene_t, mut sample_t, mut data_t, mut pose_t, mut ann_t) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    // instance token -> (category token, annotation tokens in order)
    let mut instances: Vec<(String, String, Vec<String>)> = Vec::new();
    let mut inst_index: HashMap<String, usize> = HashMap::new();
    for (k, spec) in scenes.iter().enumerate() {
        let snaps = crate::frame::rollout(spec);
        let key = |what: &str, i: usize| format!("{}/{what}/{i}", spec.token());
        let sample_tok = |i: usize| token("sample", &key("sample", i));
        let data_tok = |i: usize| token("sample_data", &key("lidar", i));
        let scene_tok = token("scene", &spec.token());
        // annotation token of (instance, sample index) for the prev/next chains
        let mut ann_of: HashMap<(u32, usize), String> = HashMap::new();
        for (i, s) in snaps.iter().enumerate() {
            for o in &s.objects {
                ann_of.insert((o.id, i), token("sample_annotation", &format!("{}/{}/{i}", spec.token(), o.id)));
            }
        }
        for (i, s) in snaps.iter().enumerate() {
            let ts = 1_500_000_000_000_000u64 + (k as u64 * 100 + i as u64) * 500_000;
            let link = |f: &dyn Fn(usize) -> String, j: Option<usize>| j.map_or(String::new(), f);
            let prev = i.checked_sub(1);
            let next = (i + 1 < snaps.len()).then_some(i + 1);
            sample_t.push(json!({
                "token": sample_tok(i), "timestamp": ts, "scene_token": scene_tok,
                "prev": link(&sample_tok, prev), "next": link(&sample_tok, next),
            }));
            let pose = token("ego_pose", &key("pose", i));
            pose_t.push(json!({"token": pose, "timestamp": ts, "translation": [s.ego.x, s.ego.y, 0.0], "rotation": quat(s.ego.yaw)}));
            data_t.push(json!({
                "token": data_tok(i), "sample_token": sample_tok(i), "ego_pose_token": pose,
                "calibrated_sensor_token": cs, "timestamp": ts, "fileformat": "pcd", "is_key_frame": true,
                "height": 0, "width": 0,
                "filename": format!("samples/LIDAR_TOP/{}__LIDAR_TOP__{ts}.pcd.bin", spec.token()),
                "prev": link(&data_tok, prev), "next": link(&data_tok, next),
            }));
            for o in &s.objects {
                let it = token("instance", &format!("{}/{}", spec.token(), o.id));
                let at = ann_of[&(o.id, i)].clone();
                let idx = *inst_index.entry(it.clone()).or_insert_with(|| {
                    instances.push((it.clone(), token("category", category_name(o.class)), Vec::new()));
                    instances.len() - 1
                });
                instances[idx].2.push(at.clone());
                let around = |j: Option<usize>| j.and_then(|j| ann_of.get(&(o.id, j)).cloned()).unwrap_or_default();
                ann_t.push(json!({
                    "token": at, "sample_token": sample_tok(i), "instance_token": it,
                    "visibility_token": "4", "attribute_tokens": [],
                    "translation": [o.bbox.x, o.bbox.y, 0.8], "size": [o.bbox.width, o.bbox.length, 1.6],
                    "rotation": quat(o.bbox.yaw), "prev": around(prev), "next": around(next),
                    "num_lidar_pts": 10, "num_radar_pts": 0,
                }));
            }
        }
        scene_t.push(json!({
            "token": scene_tok, "name": spec.token(), "description": format!("{:?}", spec.kind),
            "log_token": log, "nbr_samples": snaps.len(), "first_sample_token": sample_tok(0),
            "last_sample_token": sample_tok(snaps.len() - 1),
        }));
    }
    let instance_t: Vec<Value> = instances
        .iter()
        .map(|(t, c, a)| {
            json!({"token": t, "category_token": c, "nbr_annotations": a.len(),
                   "first_annotation_token": a[0], "last_annotation_token": a[a.len() - 1]})
        })
        .collect();
    for (name, rows) in [
        ("category", category_t),
        ("attribute", attribute_t),
        ("visibility", visibility_t),
        ("instance", instance_t),
        ("sensor", sensor_t),
        ("calibrated_sensor", calibrated_t),
        ("ego_pose", pose_t),
        ("log", log_t),
        ("scene", scene_t),
        ("sample", sample_t),
        ("sample_data", data_t),
        ("sample_annotation", ann_t),
        ("map", map_t),
    ] {
        std::fs::write(tables.join(format!("{name}.json")), serde_json::to_string_pretty(&Value::Array(rows))?)?;
    }
    Ok(tables)
}
