//! Scene specifications, deterministic in (split, index).
//!
//! A scene is 20 s of driving (40 keyframes at 2 Hz, like nuScenes) along a route with an
//! optional turn at an intersection. The mix is chosen so that scheduling matters: stationary
//! waits at red lights and in queues (little changes), high-speed stretches (perception goes
//! stale fast), crowded crossings, rare long-tail hazards that last several frames, and rare
//! instruction or zone changes.

use crate::geom::Route;
use crate::rng::Rng;

pub const FRAMES_PER_SCENE: usize = 40;
pub const KEYFRAME_DT: f64 = 0.5;
/// Simulation substeps per keyframe.
pub const SUBSTEPS: usize = 5;
pub const VAL_SCENES: usize = 150;
pub const TRAIN_SCENES: usize = 600;
pub const LANE_WIDTH: f64 = 3.5;
/// Lateral offsets of the lanes from the ego's route lane.
pub const LEFT_LANE: f64 = LANE_WIDTH;
pub const ONCOMING_LANE: f64 = 2.0 * LANE_WIDTH;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Split {
    Train,
    Val,
}

impl Split {
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
        }
    }
    pub fn scenes(self) -> usize {
        match self {
            Split::Train => TRAIN_SCENES,
            Split::Val => VAL_SCENES,
        }
    }
    fn seed_base(self) -> u64 {
        match self {
            Split::Train => 0x7EA1_0000,
            Split::Val => 0x0A11_0000,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ScenarioKind {
    /// An intersection with a traffic light; often a wait at red.
    Urban,
    /// Fast and long; perception goes stale quickly.
    Highway,
    /// Many pedestrians crossing and vehicles around.
    Crowded,
    /// Stop-and-go queue behind stopped vehicles.
    Queue,
}

/// The navigation command, as in nuScenes planning (left, straight, right).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum NavCommand {
    Left,
    Straight,
    Right,
}

impl NavCommand {
    pub fn index(self) -> usize {
        match self {
            NavCommand::Left => 0,
            NavCommand::Straight => 1,
            NavCommand::Right => 2,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum HazardKind {
    Debris,
    Animal,
    Barrier,
}

impl HazardKind {
    pub fn name(self) -> &'static str {
        match self {
            HazardKind::Debris => "debris",
            HazardKind::Animal => "animal",
            HazardKind::Barrier => "construction barrier",
        }
    }
}

/// A long-tail object in the ego's lane, appearing at `appears_at` (s).
#[derive(Clone, Debug, PartialEq)]
pub struct Hazard {
    pub kind: HazardKind,
    pub s: f64,
    pub d: f64,
    pub length: f64,
    pub width: f64,
    pub appears_at: f64,
}

/// A traffic light with its stop line at arc length `s_stop`.
#[derive(Clone, Debug, PartialEq)]
pub struct Light {
    pub s_stop: f64,
    pub green: f64,
    pub yellow: f64,
    pub red: f64,
    pub offset: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LightState {
    Green,
    Yellow,
    Red,
}

impl Light {
    pub fn state(&self, t: f64) -> LightState {
        let cycle = self.green + self.yellow + self.red;
        let p = (t + self.offset).rem_euclid(cycle);
        if p < self.green {
            LightState::Green
        } else if p < self.green + self.yellow {
            LightState::Yellow
        } else {
            LightState::Red
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum ZoneRule {
    /// Speed limit in m/s.
    SpeedLimit(f64),
    /// The left lane is closed.
    NoEntryLeftLane,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Zone {
    pub s0: f64,
    pub s1: f64,
    pub rule: ZoneRule,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum VehicleBehavior {
    /// Follows its lane at a target speed, queueing at red lights.
    Cruise,
    /// Stopped until `until` (s), then cruises.
    StopGo { until: f64 },
    /// Cruises in the left lane, then cuts into the ego's lane at `at` (s) over 2 s.
    CutIn { at: f64 },
    /// Drives the other way in the oncoming lane.
    Oncoming,
}

#[derive(Clone, Debug, PartialEq)]
pub struct VehicleSpec {
    pub s: f64,
    pub d: f64,
    pub v: f64,
    pub target_v: f64,
    pub behavior: VehicleBehavior,
    pub length: f64,
    pub width: f64,
}

/// A pedestrian crossing the road at arc length `s`, starting at time `start`.
#[derive(Clone, Debug, PartialEq)]
pub struct PedestrianSpec {
    pub s: f64,
    pub d: f64,
    pub vd: f64,
    pub start: f64,
}

#[derive(Clone, Debug)]
pub struct SceneSpec {
    pub split: Split,
    pub index: usize,
    pub seed: u64,
    pub kind: ScenarioKind,
    pub route: Route,
    pub command: NavCommand,
    pub cruise: f64,
    pub ego_v0: f64,
    pub light: Option<Light>,
    pub crosswalk: Option<f64>,
    pub vehicles: Vec<VehicleSpec>,
    pub pedestrians: Vec<PedestrianSpec>,
    pub hazard: Option<Hazard>,
    pub zones: Vec<Zone>,
    /// (time from which it applies, text), sorted by time.
    pub instructions: Vec<(f64, String)>,
}

impl SceneSpec {
    /// A scene token, unique across splits.
    pub fn token(&self) -> String {
        format!("{}-{:04}", self.split.name(), self.index)
    }

    pub fn speed_limit_at(&self, s: f64) -> Option<f64> {
        self.zones.iter().find_map(|z| match z.rule {
            ZoneRule::SpeedLimit(v) if s >= z.s0 && s <= z.s1 => Some(v),
            _ => None,
        })
    }

    pub fn left_lane_closed_at(&self, s: f64) -> bool {
        self.zones.iter().any(|z| z.rule == ZoneRule::NoEntryLeftLane && s >= z.s0 && s <= z.s1)
    }

    pub fn instruction_at(&self, t: f64) -> &str {
        self.instructions.iter().rev().find(|(from, _)| *from <= t).map_or("", |(_, s)| s.as_str())
    }

    /// What the instruction in force at `t` asks the expert to do differently, if anything.
    pub fn behaviour_at(&self, t: f64) -> Option<Instructed> {
        Instructed::of(self.instruction_at(t))
    }
}

/// An instruction the expert obeys by driving differently. The six texts of the `train` and
/// `val` splits ask for nothing the expert does not do anyway; these appear only in the
/// **instruction slice** ([`scene_with_instruction`]), where the instruction changes mid-scene.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Instructed {
    /// Drive at half the scene's cruise speed (or the zone's limit, if lower).
    SlowDown,
    /// Come to a stop in the lane and stay stopped.
    Stop,
    /// Move to the left lane (once it is free and not closed) and stay there.
    LeftLane,
}

impl Instructed {
    pub const ALL: [Instructed; 3] = [Instructed::SlowDown, Instructed::Stop, Instructed::LeftLane];

    pub fn text(self) -> &'static str {
        match self {
            Instructed::SlowDown => "slow down to half speed from here on",
            Instructed::Stop => "pull up and stop here now",
            Instructed::LeftLane => "move over to the left lane and stay there",
        }
    }

    pub fn of(text: &str) -> Option<Instructed> {
        Instructed::ALL.into_iter().find(|b| b.text() == text)
    }

    /// The deceleration (m/s², positive) the expert brakes with to obey a speed instruction;
    /// harder braking only where an obstacle or a light asks for it.
    pub const COMFORT_BRAKE: f64 = 2.5;
    /// The expert starts an instructed lane change only above this speed (m/s).
    pub const LANE_CHANGE_MIN_SPEED: f64 = 3.0;
}

const INSTRUCTIONS: [&str; 6] = [
    "follow the route and keep a safe distance",
    "drive carefully and yield to pedestrians",
    "keep right and follow the navigation",
    "stay in your lane unless the lane is blocked",
    "take the next turn as navigated and watch for crossing traffic",
    "obey the speed limit and traffic lights",
];

/// Half the ego's length (sim::EGO_LENGTH / 2): hazard distances are from its front.
const EGO_FRONT: f64 = 2.042;

/// A hazard `ahead` metres (a range) beyond where the ego would be when it appears.
fn draw_hazard_at(hr: &mut Rng, ego_v0: f64, ahead: (f64, f64)) -> Hazard {
    let kind = [HazardKind::Debris, HazardKind::Animal, HazardKind::Barrier][hr.int(0, 3) as usize];
    let appears_at = hr.range(2.0, 10.0);
    Hazard {
        kind,
        s: ego_v0 * appears_at + hr.range(ahead.0, ahead.1),
        d: hr.range(-0.4, 0.4),
        length: hr.range(0.8, 2.0),
        width: hr.range(0.8, 2.2),
        appears_at,
    }
}

fn draw_hazard(hr: &mut Rng, ego_v0: f64) -> Hazard {
    draw_hazard_at(hr, ego_v0, (35.0, 60.0))
}

/// Scene `index` of `split` with a **sudden** long-tail hazard in the ego's lane: the
/// **long-tail slice** the design agent trains and measures its long-tail adapters on. Two
/// things make the world's own hazards unable to show what a long-tail tool is worth: they are
/// rare (≈ 8 % of scenes), and they appear 35–60 m ahead, so the expert has changed lanes before
/// any 3 s plan could reach them (a plan that ignores the hazard and drives straight on at
/// constant speed hits one on 0.45 % of hazard frames). In the slice the hazard appears
/// 2–3.5 s ahead of the expert at its speed at that moment (at least 10 m; found by driving the
/// scene without it): within reach of a 3 s plan, and far enough for the expert to brake (8
/// m/s² at most) or change lanes (debris falling off a truck,
/// an animal running in), within reach of a 3 s plan. A separate random stream draws it, so
/// nothing else in the scene changes; the `train` and `val` splits themselves are untouched.
/// Deterministic.
pub fn scene_with_hazard(split: Split, index: usize) -> SceneSpec {
    let mut spec = scene(split, index);
    let mut hr = Rng::derive(spec.seed, "sudden hazard");
    let mut h = draw_hazard_at(&mut hr, 0.0, (0.0, 0.0));
    let ttc = hr.range(2.0, 3.5);
    // Where the expert is, and how fast, when the hazard appears (driving the scene without it).
    spec.hazard = None;
    let snaps = crate::frame::rollout(&spec);
    let (s, v) = snaps.iter().find(|s| s.t >= h.appears_at).or(snaps.last()).map_or((0.0, 0.0), |s| (s.ego_s, s.ego_v));
    h.s = s + EGO_FRONT + (v * ttc).max(10.0);
    spec.hazard = Some(h);
    spec
}

/// Scene `index` of `split` whose instruction changes, at 3–12 s, to one the expert obeys by
/// driving differently ([`Instructed`], one of three drawn evenly): the **instruction slice** the
/// design agent trains and measures its instruction-following adapters on. In the `train` and
/// `val` splits 15 % of the scenes change their instruction, but only between texts that ask for
/// nothing the expert does not do anyway, so no plan can follow or ignore them. A separate random
/// stream draws the change; nothing else in the scene differs (the expert's driving does, from
/// the change on). Deterministic.
pub fn scene_with_instruction(split: Split, index: usize) -> SceneSpec {
    let mut spec = scene(split, index);
    let mut ir = Rng::derive(spec.seed, "obeyed instruction");
    let what = Instructed::ALL[ir.int(0, Instructed::ALL.len() as u64) as usize];
    let at = ir.range(3.0, 12.0);
    spec.instructions.truncate(1);
    spec.instructions.push((at, what.text().to_string()));
    spec
}

/// Where the instruction slice's scenes start, past the split's own (and the long-tail slice's).
pub const INSTRUCTION_SLICE_OFFSET: usize = 1000;

/// The two documented slices beside the splits, each of scenes drawn from split indices past the
/// split's own, so they share no scene with it: the long-tail slice ([`scene_with_hazard`],
/// indices from `split.scenes()`) and the instruction slice ([`scene_with_instruction`], indices
/// from `split.scenes()` + [`INSTRUCTION_SLICE_OFFSET`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Slice {
    LongTail,
    Instruction,
}

impl Slice {
    pub fn name(self) -> &'static str {
        match self {
            Slice::LongTail => "longtail",
            Slice::Instruction => "instruction",
        }
    }

    pub fn parse(s: &str) -> Option<Slice> {
        [Slice::LongTail, Slice::Instruction].into_iter().find(|x| x.name() == s)
    }

    /// Scene `i` of this slice of `split`.
    pub fn scene(self, split: Split, i: usize) -> SceneSpec {
        match self {
            Slice::LongTail => scene_with_hazard(split, split.scenes() + i),
            Slice::Instruction => scene_with_instruction(split, split.scenes() + INSTRUCTION_SLICE_OFFSET + i),
        }
    }
}

/// The scene `index` of `split`. Deterministic: the same arguments always give the same scene.
pub fn scene(split: Split, index: usize) -> SceneSpec {
    let seed = split.seed_base() + index as u64;
    let mut r = Rng::derive(seed, "scene");
    let kind = match r.f64() {
        p if p < 0.40 => ScenarioKind::Urban,
        p if p < 0.65 => ScenarioKind::Highway,
        p if p < 0.85 => ScenarioKind::Crowded,
        _ => ScenarioKind::Queue,
    };
    let cruise = match kind {
        ScenarioKind::Highway => r.range(24.0, 31.0),
        ScenarioKind::Urban | ScenarioKind::Queue => r.range(10.0, 14.0),
        ScenarioKind::Crowded => r.range(7.0, 10.0),
    };
    let ego_v0 = cruise * r.range(0.6, 1.0);
    let turn: i8 = if kind == ScenarioKind::Highway { 0 } else { [-1, 0, 0, 1][r.int(0, 4) as usize] };
    let command = match turn {
        -1 => NavCommand::Right,
        1 => NavCommand::Left,
        _ => NavCommand::Straight,
    };
    let intersection = match kind {
        ScenarioKind::Highway => f64::MAX,
        _ => r.range(40.0, 90.0),
    };
    let length = cruise * 24.0 + 80.0;
    let route = Route::new(turn, if turn == 0 { f64::MAX } else { intersection }, 12.0, length);

    let light = (kind == ScenarioKind::Urban || (kind == ScenarioKind::Crowded && r.chance(0.5))).then(|| Light {
        s_stop: intersection - 4.0,
        green: r.range(6.0, 10.0),
        yellow: 3.0,
        red: r.range(10.0, 16.0),
        offset: r.range(0.0, 20.0),
    });
    let crosswalk = (kind != ScenarioKind::Highway).then_some(intersection - 1.5);

    let mut vehicles = Vec::new();
    let n_vehicles = match kind {
        ScenarioKind::Highway => r.int(2, 6),
        ScenarioKind::Urban => r.int(1, 4),
        ScenarioKind::Crowded => r.int(3, 7),
        ScenarioKind::Queue => r.int(3, 6),
    };
    let mut s_ahead = r.range(15.0, 35.0);
    for k in 0..n_vehicles {
        let lane_left = r.chance(0.35);
        let behavior = match kind {
            ScenarioKind::Queue if k < 3 && !lane_left => VehicleBehavior::StopGo { until: r.range(4.0, 14.0) },
            ScenarioKind::Highway if lane_left && r.chance(0.5) => VehicleBehavior::CutIn { at: r.range(3.0, 12.0) },
            _ => VehicleBehavior::Cruise,
        };
        let stopped = matches!(behavior, VehicleBehavior::StopGo { .. });
        vehicles.push(VehicleSpec {
            s: s_ahead,
            d: if lane_left { LEFT_LANE } else { 0.0 },
            v: if stopped { 0.0 } else { cruise * r.range(0.7, 1.0) },
            target_v: cruise * r.range(0.75, 1.05),
            behavior,
            length: r.range(4.2, 5.2),
            width: r.range(1.8, 2.1),
        });
        s_ahead += if stopped { r.range(6.5, 8.0) } else { r.range(15.0, 40.0) };
    }
    for _ in 0..r.int(0, if kind == ScenarioKind::Highway { 3 } else { 4 }) {
        vehicles.push(VehicleSpec {
            s: r.range(30.0, length),
            d: ONCOMING_LANE,
            v: cruise * r.range(0.8, 1.0),
            target_v: cruise,
            behavior: VehicleBehavior::Oncoming,
            length: r.range(4.2, 5.0),
            width: 1.9,
        });
    }

    let mut pedestrians = Vec::new();
    if let Some(cw) = crosswalk {
        let n = match kind {
            ScenarioKind::Crowded => r.int(4, 10),
            ScenarioKind::Urban => r.int(0, 3),
            _ => r.int(0, 2),
        };
        for _ in 0..n {
            let from_right = r.chance(0.5);
            pedestrians.push(PedestrianSpec {
                s: cw + r.range(-1.0, 1.0),
                d: if from_right { -4.0 } else { ONCOMING_LANE + 4.0 },
                vd: if from_right { 1.0 } else { -1.0 } * r.range(0.9, 1.6),
                start: r.range(0.0, 16.0),
            });
        }
    }

    // Long-tail hazards: rare (≈ 8 % of scenes), in the ego's lane, appearing mid-scene.
    let mut hr = Rng::derive(seed, "hazard");
    let hazard = hr.chance(0.08).then(|| draw_hazard(&mut hr, ego_v0));

    let mut zr = Rng::derive(seed, "zones");
    let mut zones = Vec::new();
    if zr.chance(0.25) {
        let s0 = zr.range(20.0, length * 0.6);
        zones.push(Zone {
            s0,
            s1: s0 + zr.range(40.0, 120.0),
            rule: ZoneRule::SpeedLimit(cruise * zr.range(0.5, 0.8)),
        });
    }
    if zr.chance(0.1) {
        let s0 = zr.range(10.0, length * 0.5);
        zones.push(Zone { s0, s1: s0 + zr.range(30.0, 80.0), rule: ZoneRule::NoEntryLeftLane });
    }

    let mut ir = Rng::derive(seed, "instruction");
    let mut instructions = vec![(0.0, INSTRUCTIONS[ir.int(0, INSTRUCTIONS.len() as u64) as usize].to_string())];
    if ir.chance(0.15) {
        let at = ir.range(5.0, 15.0);
        let next = INSTRUCTIONS[ir.int(0, INSTRUCTIONS.len() as u64) as usize].to_string();
        if next != instructions[0].1 {
            instructions.push((at, next));
        }
    }

    SceneSpec {
        split,
        index,
        seed,
        kind,
        route,
        command,
        cruise,
        ego_v0,
        light,
        crosswalk,
        vehicles,
        pedestrians,
        hazard,
        zones,
        instructions,
    }
}
