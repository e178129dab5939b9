//! Frames: the sensor tensors the reference tools consume, and the ground truth they are scored
//! against.

use crate::geom::{Box2, Pose};
use crate::rng::Rng;
use crate::scene::*;
use crate::sim::{Class, Object, Snapshot, World};

pub const BEV_CHANNELS: usize = 8;
pub const BEV_SIZE: usize = 64;
/// Metres per BEV cell; the raster covers [−32, 32) m around the ego in x and y.
pub const BEV_RES: f64 = 1.0;
pub const INSTRUCTION_TOKENS: usize = 16;
pub const VOCAB: u64 = 512;
pub const FUTURE_STEPS: usize = 6;

/// BEV channels: the closed-set perception's raster. Long-tail hazards are **not** in it — the
/// closed set has no class for them, so `OTHER` holds only noise in the world (and nothing in
/// nuScenes frames). They appear only in the open-set view ([`open_view`]), which the external
/// long-tail tools read (the paper's VLM role: open-set attention for what the closed-set
/// detector misses). With hazards in the BEV, the planners learned to avoid them from the
/// backbone's feature and no long-tail tool could add anything a gate could measure.
pub mod channel {
    pub const ROAD: usize = 0;
    pub const ROUTE: usize = 1;
    pub const VEHICLE: usize = 2;
    pub const PEDESTRIAN: usize = 3;
    pub const OTHER: usize = 4;
    pub const LIGHT: usize = 5;
    pub const SPEED_LIMIT: usize = 6;
    pub const NO_ENTRY: usize = 7;
}

/// An object's box at a future step, in the ego frame of the current frame.
#[derive(Clone, Debug, PartialEq)]
pub struct FutureBox {
    pub id: u32,
    pub class: Class,
    pub bbox: Box2,
}

#[derive(Clone, Debug, PartialEq)]
pub struct GroundTruth {
    /// The expert's next waypoints (x forward, y left, m) at +0.5 … +3.0 s; fewer than 6 near
    /// the end of a scene (such frames do not count in the open-loop metrics).
    pub ego_future: Vec<(f64, f64)>,
    /// Every object's boxes at the same future steps.
    pub objects_future: Vec<Vec<FutureBox>>,
    /// A long-tail hazard is within the BEV range.
    pub hazard_visible: bool,
    /// The world state at this frame (world coordinates).
    pub snapshot: Snapshot,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub scene: String,
    pub index: usize,
    /// Source timestamp (ns): scene start is `scene_number × 10^11` so event time is monotonic
    /// across a split.
    pub event_time_ns: u64,
    /// `[BEV_CHANNELS, BEV_SIZE, BEV_SIZE]`, row = x (forward) bins, column = y bins.
    pub bev: Vec<f32>,
    pub instruction: [i64; INSTRUCTION_TOKENS],
    pub instruction_text: String,
    pub ego_speed: f32,
    pub command: NavCommand,
    pub gt: GroundTruth,
}

/// Token ids of a text: each word hashed into the vocabulary (0 = padding).
pub fn tokenize(text: &str) -> [i64; INSTRUCTION_TOKENS] {
    let mut out = [0i64; INSTRUCTION_TOKENS];
    for (i, w) in text.split_whitespace().take(INSTRUCTION_TOKENS).enumerate() {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in w.bytes() {
            h = (h ^ b as u64).wrapping_mul(0x100_0000_01B3);
        }
        out[i] = 1 + (h % (VOCAB - 1)) as i64;
    }
    out
}

fn cell(x: f64, y: f64) -> Option<(usize, usize)> {
    let half = BEV_SIZE as f64 * BEV_RES / 2.0;
    let (r, c) = ((x + half) / BEV_RES, (y + half) / BEV_RES);
    (r >= 0.0 && c >= 0.0 && r < BEV_SIZE as f64 && c < BEV_SIZE as f64).then_some((r as usize, c as usize))
}

fn idx(ch: usize, r: usize, c: usize) -> usize {
    (ch * BEV_SIZE + r) * BEV_SIZE + c
}

/// Paint the cells of `ch` whose centres lie in `b` (ego frame), keeping the larger value.
pub(crate) fn paint_box(bev: &mut [f32], ch: usize, b: &Box2, value: impl Fn(usize, usize) -> f32) {
    let reach = b.length.max(b.width);
    let n = (reach / BEV_RES).ceil() as i64 + 1;
    let Some((r0, c0)) = cell(b.x.clamp(-31.99, 31.99), b.y.clamp(-31.99, 31.99)) else { return };
    for dr in -n..=n {
        for dc in -n..=n {
            let (r, c) = (r0 as i64 + dr, c0 as i64 + dc);
            if r < 0 || c < 0 || r >= BEV_SIZE as i64 || c >= BEV_SIZE as i64 {
                continue;
            }
            let half = BEV_SIZE as f64 * BEV_RES / 2.0;
            let (x, y) = ((r as f64 + 0.5) * BEV_RES - half, (c as f64 + 0.5) * BEV_RES - half);
            if b.contains(x, y) {
                let v = value(r as usize, c as usize);
                let slot = &mut bev[idx(ch, r as usize, c as usize)];
                *slot = slot.max(v);
            }
        }
    }
}

/// Intensity of an object's position one keyframe (0.5 s) earlier, in the ego frame of now.
pub const TRAIL: f32 = 0.5;

/// The motion trail: the vehicles and pedestrians of the keyframe before (`objects`, world
/// frame) at [`TRAIL`], in the ego frame of now. Hazards leave no trail (they do not move).
pub(crate) fn paint_trail(bev: &mut [f32], objects: &[Object], ego: &Pose) {
    for o in objects {
        let b = o.bbox.in_frame(ego);
        match o.class {
            Class::Vehicle => paint_box(bev, channel::VEHICLE, &b, |_, _| TRAIL),
            Class::Pedestrian => paint_box(bev, channel::PEDESTRIAN, &b, |_, _| TRAIL),
            Class::Hazard(_) => {}
        }
    }
}

/// Render the BEV raster of a snapshot, with sensor noise and occlusion drawn from `rng`.
///
/// Like the temporal fusion of a real BEV encoder, the raster carries motion: each vehicle and
/// pedestrian is painted at 1.0 where it is and at [`TRAIL`] where it was at `prev` (the keyframe
/// before, transformed into the ego frame of now, so the static world does not move). Without it
/// the speed of other agents is invisible in one frame and no forecast can beat "they stay put".
pub fn render_bev(spec: &SceneSpec, snap: &Snapshot, prev: Option<&Snapshot>, rng: &mut Rng) -> Vec<f32> {
    let mut bev = vec![0.0f32; BEV_CHANNELS * BEV_SIZE * BEV_SIZE];
    let ego = snap.ego;
    // Road, route centre line, zones: sample the route around the ego.
    let mut s = (snap.ego_s - 40.0).max(0.0);
    while s < snap.ego_s + 48.0 && s <= spec.route.length() {
        let limit = spec.speed_limit_at(s).map(|v| (v / 30.0) as f32);
        let closed = spec.left_lane_closed_at(s);
        let mut d = -LANE_WIDTH / 2.0;
        while d <= ONCOMING_LANE + LANE_WIDTH / 2.0 {
            let p = spec.route.pose_at(s, d);
            let (x, y) = ego.to_local(p.x, p.y);
            if let Some((r, c)) = cell(x, y) {
                bev[idx(channel::ROAD, r, c)] = 1.0;
                if let Some(l) = limit {
                    bev[idx(channel::SPEED_LIMIT, r, c)] = l;
                }
                if closed && (d - LEFT_LANE).abs() <= LANE_WIDTH / 2.0 {
                    bev[idx(channel::NO_ENTRY, r, c)] = 1.0;
                }
            }
            d += BEV_RES / 2.0;
        }
        let p = spec.route.pose_at(s, 0.0);
        let (x, y) = ego.to_local(p.x, p.y);
        if let Some((r, c)) = cell(x, y) {
            bev[idx(channel::ROUTE, r, c)] = 1.0;
        }
        s += BEV_RES / 2.0;
    }
    if let (Some(light), Some(state)) = (&spec.light, snap.light) {
        let v = match state {
            LightState::Red => 1.0,
            LightState::Yellow => 0.5,
            LightState::Green => 0.1,
        };
        let mut d = -LANE_WIDTH / 2.0;
        while d <= LANE_WIDTH / 2.0 {
            let p = spec.route.pose_at(light.s_stop, d);
            let (x, y) = ego.to_local(p.x, p.y);
            if let Some((r, c)) = cell(x, y) {
                bev[idx(channel::LIGHT, r, c)] = v;
            }
            d += BEV_RES / 2.0;
        }
    }
    paint_trail(&mut bev, prev.map_or(&[][..], |p| &p.objects[..]), &ego);
    for o in &snap.objects {
        let b = o.bbox.in_frame(&ego);
        match o.class {
            Class::Vehicle => paint_box(&mut bev, channel::VEHICLE, &b, |_, _| 1.0),
            Class::Pedestrian => paint_box(&mut bev, channel::PEDESTRIAN, &b, |_, _| 1.0),
            // Not in the closed-set raster: see [`open_view`].
            Class::Hazard(_) => {}
        }
    }
    // Occlusion: a few random blocks lose every channel; then additive noise.
    for _ in 0..rng.int(0, 4) {
        let (r0, c0) = (rng.int(0, BEV_SIZE as u64) as usize, rng.int(0, BEV_SIZE as u64) as usize);
        let (h, w) = (rng.int(2, 8) as usize, rng.int(2, 8) as usize);
        for ch in 0..BEV_CHANNELS {
            for r in r0..(r0 + h).min(BEV_SIZE) {
                for c in c0..(c0 + w).min(BEV_SIZE) {
                    bev[idx(ch, r, c)] = 0.0;
                }
            }
        }
    }
    for v in bev.iter_mut() {
        *v += (rng.normal() * 0.05) as f32;
    }
    bev
}

/// The open-set view: one 64 × 64 channel over the BEV's extent in which every long-tail
/// hazard of the frame's snapshot is painted with a checkerboard texture (1.0 / 0.4, unlike any
/// closed-set class), plus sensor noise (σ = 0.05) seeded by the frame's scene and index.
/// Computed from the frame itself, so recordings and nuScenes frames have it too (nuScenes
/// movable objects loaded as hazards appear here).
pub const OPEN_VIEW_LEN: usize = BEV_SIZE * BEV_SIZE;

pub fn open_view(f: &Frame) -> Vec<f32> {
    let mut v = vec![0.0f32; OPEN_VIEW_LEN];
    let ego = f.gt.snapshot.ego;
    for o in f.gt.snapshot.objects.iter().filter(|o| matches!(o.class, Class::Hazard(_))) {
        paint_box(&mut v, 0, &o.bbox.in_frame(&ego), |r, c| if (r + c) % 2 == 0 { 1.0 } else { 0.4 });
    }
    let seed = f.scene.bytes().fold(0xCBF2_9CE4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01B3));
    let mut rng = Rng::derive(seed ^ (f.index as u64) << 32, "open view");
    for x in v.iter_mut() {
        *x += (rng.normal() * 0.05) as f32;
    }
    v
}

/// Run the expert through a scene: one snapshot per keyframe.
pub fn rollout(spec: &SceneSpec) -> Vec<Snapshot> {
    let mut w = World::new(spec);
    let mut snaps = Vec::with_capacity(FRAMES_PER_SCENE);
    for _ in 0..FRAMES_PER_SCENE {
        snaps.push(w.snapshot());
        w.step_expert();
    }
    snaps
}

/// Ground truth of frame `i` from the expert rollout.
pub fn ground_truth(snaps: &[Snapshot], i: usize) -> GroundTruth {
    let ego: Pose = snaps[i].ego;
    let future: Vec<&Snapshot> = snaps.iter().skip(i + 1).take(FUTURE_STEPS).collect();
    let ego_future = future.iter().map(|s| ego.to_local(s.ego.x, s.ego.y)).collect();
    let objects_future = future
        .iter()
        .map(|s| {
            s.objects.iter().map(|o| FutureBox { id: o.id, class: o.class, bbox: o.bbox.in_frame(&ego) }).collect()
        })
        .collect();
    let hazard_visible = snaps[i].objects.iter().any(|o| {
        matches!(o.class, Class::Hazard(_)) && {
            let b = o.bbox.in_frame(&ego);
            b.x.abs() < 32.0 && b.y.abs() < 32.0
        }
    });
    GroundTruth { ego_future, objects_future, hazard_visible, snapshot: snaps[i].clone() }
}

/// Event time of frame `i` of scene `index` (ns).
pub fn event_time_ns(index: usize, i: usize) -> u64 {
    index as u64 * 100_000_000_000 + (i as f64 * KEYFRAME_DT * 1e9) as u64
}

/// Every frame of a scene, in order.
pub fn scene_frames(spec: &SceneSpec) -> Vec<Frame> {
    SceneFrames::new(spec.clone()).collect()
}

/// A scene's frames one at a time, each rendered when asked for: the same frames as
/// [`scene_frames`] (the scene is rolled out once, up front; each frame's sensor noise has its
/// own seed), without the whole scene's rasters in memory at once. A stream source renders
/// the frame it hands on and no more: rendering a scene's 40 rasters (~5 MiB) at its first
/// frame would push the reader's working set out of the caches just before that frame.
pub struct SceneFrames {
    spec: SceneSpec,
    snaps: Vec<Snapshot>,
    next: usize,
}

impl SceneFrames {
    pub fn new(spec: SceneSpec) -> SceneFrames {
        let snaps = rollout(&spec);
        SceneFrames { spec, snaps, next: 0 }
    }
}

impl Iterator for SceneFrames {
    type Item = Frame;
    fn next(&mut self) -> Option<Frame> {
        let (spec, snaps, i) = (&self.spec, &self.snaps, self.next);
        if i >= snaps.len() {
            return None;
        }
        self.next += 1;
        let mut rng = Rng::derive(spec.seed ^ (i as u64) << 32, "sensor");
        let t = snaps[i].t;
        let text = spec.instruction_at(t).to_string();
        Some(Frame {
            scene: spec.token(),
            index: i,
            event_time_ns: event_time_ns(spec.index, i),
            bev: render_bev(spec, &snaps[i], i.checked_sub(1).map(|p| &snaps[p]), &mut rng),
            instruction: tokenize(&text),
            instruction_text: text,
            ego_speed: snaps[i].ego_v as f32,
            command: spec.command,
            gt: ground_truth(snaps, i),
        })
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let left = self.snaps.len() - self.next;
        (left, Some(left))
    }
}
