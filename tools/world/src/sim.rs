//! The simulation: scripted agents, a privileged expert driver, and a bicycle-model ego for
//! closed loop.

use crate::geom::{Box2, Pose};
use crate::scene::*;

pub const EGO_LENGTH: f64 = 4.084;
pub const EGO_WIDTH: f64 = 1.85;
const WHEELBASE: f64 = 2.7;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Class {
    Vehicle,
    Pedestrian,
    /// A long-tail object (not a class a closed-set detector knows).
    Hazard(HazardKind),
}

#[derive(Clone, Debug, PartialEq)]
pub struct Agent {
    pub id: u32,
    pub class: Class,
    /// Route arc length and lateral offset.
    pub s: f64,
    pub d: f64,
    /// Speed along the route (negative: oncoming).
    pub v: f64,
    /// Lateral speed.
    pub vd: f64,
    pub length: f64,
    pub width: f64,
    pub active: bool,
    behavior: Option<VehicleBehavior>,
    target_v: f64,
    start: f64,
}

/// One object as seen at a keyframe, in world coordinates.
#[derive(Clone, Debug, PartialEq)]
pub struct Object {
    pub id: u32,
    pub class: Class,
    pub bbox: Box2,
    /// World velocity (m/s).
    pub velocity: (f64, f64),
}

#[derive(Clone, Debug, PartialEq)]
pub struct Snapshot {
    pub t: f64,
    pub ego: Pose,
    pub ego_v: f64,
    /// Ego route arc length and lateral offset.
    pub ego_s: f64,
    pub ego_d: f64,
    pub objects: Vec<Object>,
    pub light: Option<LightState>,
}

#[derive(Clone)]
pub struct World<'a> {
    pub spec: &'a SceneSpec,
    pub t: f64,
    pub agents: Vec<Agent>,
    /// Expert state (route coordinates) or closed-loop ego (pose).
    pub ego_s: f64,
    pub ego_d: f64,
    pub ego_v: f64,
    pub ego_pose: Pose,
    target_lane: f64,
}

fn idm(v: f64, v0: f64, gap: f64, dv: f64) -> f64 {
    let (a, b, t_head, s0): (f64, f64, f64, f64) = (2.0, 3.0, 1.2, 2.5);
    let s_star = s0 + (v * t_head + v * dv / (2.0 * (a * b).sqrt())).max(0.0);
    let free = 1.0 - (v / v0.max(0.1)).powi(4);
    let inter = (s_star / gap.max(0.1)).powi(2);
    (a * (free - inter)).clamp(-8.0, a)
}

impl<'a> World<'a> {
    pub fn new(spec: &'a SceneSpec) -> World<'a> {
        let mut agents = Vec::new();
        for (i, v) in spec.vehicles.iter().enumerate() {
            agents.push(Agent {
                id: i as u32 + 1,
                class: Class::Vehicle,
                s: v.s,
                d: v.d,
                v: if v.behavior == VehicleBehavior::Oncoming { -v.v } else { v.v },
                vd: 0.0,
                length: v.length,
                width: v.width,
                active: true,
                behavior: Some(v.behavior),
                target_v: v.target_v,
                start: 0.0,
            });
        }
        for (i, p) in spec.pedestrians.iter().enumerate() {
            agents.push(Agent {
                id: 100 + i as u32,
                class: Class::Pedestrian,
                s: p.s,
                d: p.d,
                v: 0.0,
                vd: p.vd,
                length: 0.6,
                width: 0.6,
                active: false,
                behavior: None,
                target_v: 0.0,
                start: p.start,
            });
        }
        if let Some(h) = &spec.hazard {
            agents.push(Agent {
                id: 900,
                class: Class::Hazard(h.kind),
                s: h.s,
                d: h.d,
                v: 0.0,
                vd: 0.0,
                length: h.length,
                width: h.width,
                active: false,
                behavior: None,
                target_v: 0.0,
                start: h.appears_at,
            });
        }
        World {
            spec,
            t: 0.0,
            agents,
            ego_s: 0.0,
            ego_d: 0.0,
            ego_v: spec.ego_v0,
            ego_pose: spec.route.pose_at(0.0, 0.0),
            target_lane: 0.0,
        }
    }

    pub fn light(&self) -> Option<LightState> {
        self.spec.light.as_ref().map(|l| l.state(self.t))
    }

    fn red_ahead(&self, s: f64, v: f64) -> Option<f64> {
        let l = self.spec.light.as_ref()?;
        let gap = l.s_stop - s;
        match l.state(self.t) {
            LightState::Red if gap > -1.0 => Some(l.s_stop),
            // Stop on yellow only when a comfortable stop is possible.
            LightState::Yellow if gap > v * v / (2.0 * 3.0) => Some(l.s_stop),
            _ => None,
        }
    }

    fn step_agents(&mut self, dt: f64) {
        let t = self.t;
        let snapshot: Vec<(f64, f64, f64, Class, bool)> =
            self.agents.iter().map(|a| (a.s, a.d, a.v, a.class, a.active)).collect();
        for i in 0..self.agents.len() {
            let a = &self.agents[i];
            match a.class {
                Class::Pedestrian | Class::Hazard(_) => {
                    let active = t >= a.start;
                    let a = &mut self.agents[i];
                    a.active = active;
                    if active && a.class == Class::Pedestrian {
                        a.d += a.vd * dt;
                    }
                }
                Class::Vehicle => {
                    let behavior = a.behavior.expect("vehicles have a behavior");
                    if behavior == VehicleBehavior::Oncoming {
                        self.agents[i].s += a.v * dt;
                        continue;
                    }
                    // Leader: nearest vehicle or hazard ahead in the same lane, or a red light.
                    let mut gap = f64::MAX;
                    let mut dv = 0.0;
                    for (j, &(s, d, v, class, active)) in snapshot.iter().enumerate() {
                        let obstacle = matches!(class, Class::Vehicle | Class::Hazard(_));
                        if j != i && active && obstacle && (d - a.d).abs() < 1.5 && s > a.s {
                            let g = s - a.s - a.length;
                            if g < gap {
                                gap = g;
                                dv = a.v - v;
                            }
                        }
                    }
                    if a.d.abs() < 1.0
                        && let Some(stop) = self.red_ahead(a.s + a.length / 2.0, a.v)
                    {
                        let g = stop - a.s - a.length / 2.0;
                        if g < gap && g > -0.5 {
                            gap = g.max(0.1);
                            dv = a.v;
                        }
                    }
                    let held = matches!(behavior, VehicleBehavior::StopGo { until } if t < until);
                    let acc = if held { -8.0 } else { idm(a.v, a.target_v, gap, dv) };
                    let a = &mut self.agents[i];
                    a.v = (a.v + acc * dt).max(0.0);
                    a.s += a.v * dt;
                    if let VehicleBehavior::CutIn { at } = behavior
                        && t >= at
                    {
                        a.d = (a.d - LEFT_LANE / 2.0 * dt).max(0.0);
                    }
                }
            }
        }
    }

    /// Whether a vehicle is in the lane at lateral offset `lane`, within `within` m of `s` along
    /// the route (the expert's check before it changes lanes).
    fn vehicle_near(&self, lane: f64, s: f64, within: f64) -> bool {
        self.agents.iter().any(|a| a.class == Class::Vehicle && (a.d - lane).abs() < 1.5 && (a.s - s).abs() < within)
    }

    /// The expert's longitudinal and lateral decision for one substep (privileged: it sees
    /// every agent, the light, the zones and the hazard).
    fn expert_step(&mut self, dt: f64) {
        let spec = self.spec;
        let s = self.ego_s;
        let instructed = spec.behaviour_at(self.t);
        // Lane choice around a blocking hazard, or to the left lane when told to.
        let hazard_ahead = self
            .agents
            .iter()
            .find(|a| matches!(a.class, Class::Hazard(_)) && a.active && a.s > s - 8.0 && a.s - s < 45.0);
        if let Some(h) = hazard_ahead {
            let left_free = !spec.left_lane_closed_at(h.s) && !self.vehicle_near(LEFT_LANE, s, 25.0);
            if h.s > s && left_free {
                self.target_lane = LEFT_LANE;
            }
        } else if instructed == Some(Instructed::LeftLane) {
            // Never into a closed lane: a rule outranks an instruction.
            let closed = spec.left_lane_closed_at(s) || spec.left_lane_closed_at(s + 30.0);
            let left_free = !self.vehicle_near(LEFT_LANE, s, 15.0);
            // A lane change needs speed (the lateral move is not a crab walk).
            if closed {
                self.target_lane = 0.0;
            } else if left_free && self.ego_v > Instructed::LANE_CHANGE_MIN_SPEED {
                self.target_lane = LEFT_LANE;
            }
        } else if self.target_lane != 0.0 {
            let right_free = !self.vehicle_near(0.0, s, 12.0);
            if right_free {
                self.target_lane = 0.0;
            }
        }
        let dd = (self.target_lane - self.ego_d).clamp(-1.2 * dt, 1.2 * dt);
        self.ego_d += dd;

        let v0 = spec.speed_limit_at(s).map_or(spec.cruise, |l| l.min(spec.cruise));
        let front = s + EGO_LENGTH / 2.0;
        let mut gap = f64::MAX;
        let mut dv = 0.0;
        for a in self.agents.iter().filter(|a| a.active) {
            let half = a.width / 2.0 + EGO_WIDTH / 2.0 + 0.3;
            let in_corridor = (a.d - self.ego_d).abs() < half
                || (a.class == Class::Pedestrian && (a.d - self.ego_d).abs() < half + 1.5);
            if in_corridor && a.s + a.length / 2.0 > front - 0.5 && a.v >= 0.0 {
                let g = a.s - a.length / 2.0 - front;
                if g < gap {
                    gap = g;
                    dv = self.ego_v - a.v.max(0.0);
                }
            }
        }
        if let Some(stop) = self.red_ahead(front, self.ego_v) {
            let g = stop - front;
            if g < gap {
                gap = g.max(0.1);
                dv = self.ego_v;
            }
        }
        let mut acc = idm(self.ego_v, v0, gap, dv);
        // A speed instruction brakes comfortably; an obstacle or a light may still brake harder.
        let told = match instructed {
            Some(Instructed::SlowDown) => Some(idm(self.ego_v, 0.5 * v0, gap, dv)),
            Some(Instructed::Stop) => Some(-Instructed::COMFORT_BRAKE),
            _ => None,
        };
        if let Some(a) = told {
            acc = acc.min(a.max(-Instructed::COMFORT_BRAKE));
        }
        self.ego_v = (self.ego_v + acc * dt).max(0.0);
        self.ego_s += self.ego_v * dt;
        let p = spec.route.pose_at(self.ego_s, self.ego_d);
        let heading = (dd / dt).atan2(self.ego_v.max(0.5));
        self.ego_pose = Pose::new(p.x, p.y, p.yaw + heading);
    }

    /// Hand the ego to the expert wherever it is (a closed-loop state): the expert keeps the
    /// lane the ego is nearest to and drives on from the ego's route position and speed.
    pub fn expert_takes_over(&mut self) {
        self.target_lane = if self.ego_d > LEFT_LANE / 2.0 { LEFT_LANE } else { 0.0 };
    }

    /// Advance one keyframe with the expert driving.
    pub fn step_expert(&mut self) {
        let dt = KEYFRAME_DT / SUBSTEPS as f64;
        for _ in 0..SUBSTEPS {
            self.step_agents(dt);
            self.expert_step(dt);
            self.t += dt;
        }
    }

    /// Advance one keyframe with the ego following `plan` (6 waypoints (x, y) in the ego frame,
    /// 0.5 s apart) through pure pursuit and a kinematic bicycle model.
    pub fn step_closed_loop(&mut self, plan: &[(f64, f64)]) {
        let dt = KEYFRAME_DT / SUBSTEPS as f64;
        // Target speed from the first waypoint's distance; steering toward a look-ahead point.
        let first = plan.first().copied().unwrap_or((0.0, 0.0));
        let v_target = (first.0.hypot(first.1) / KEYFRAME_DT).min(40.0);
        let start = self.ego_pose;
        for _ in 0..SUBSTEPS {
            self.step_agents(dt);
            let look = (self.ego_v * 1.0).max(3.0);
            let target = plan
                .iter()
                .map(|&(x, y)| start.to_world(x, y))
                .map(|(x, y)| self.ego_pose.to_local(x, y))
                .find(|&(x, y)| x > 0.5 && x.hypot(y) >= look)
                .or_else(|| plan.last().map(|&(x, y)| start.to_world(x, y)).map(|(x, y)| self.ego_pose.to_local(x, y)));
            let steer = match target {
                Some((x, y)) if x.hypot(y) > 0.5 => (2.0 * WHEELBASE * y / (x * x + y * y)).atan().clamp(-0.6, 0.6),
                _ => 0.0,
            };
            let acc = ((v_target - self.ego_v) * 2.0).clamp(-8.0, 3.0);
            self.ego_v = (self.ego_v + acc * dt).max(0.0);
            let p = &mut self.ego_pose;
            p.x += self.ego_v * p.yaw.cos() * dt;
            p.y += self.ego_v * p.yaw.sin() * dt;
            p.yaw += self.ego_v / WHEELBASE * steer.tan() * dt;
            let (s, d) = self.spec.route.project(p.x, p.y);
            self.ego_s = s;
            self.ego_d = d;
            self.t += dt;
        }
    }

    pub fn ego_box(&self) -> Box2 {
        let p = self.ego_pose;
        Box2 { x: p.x, y: p.y, yaw: p.yaw, length: EGO_LENGTH, width: EGO_WIDTH }
    }

    pub fn snapshot(&self) -> Snapshot {
        let route = &self.spec.route;
        let objects = self
            .agents
            .iter()
            .filter(|a| a.active)
            .map(|a| {
                let p = route.pose_at(a.s, a.d);
                let yaw = match a.class {
                    Class::Pedestrian => p.yaw + a.vd.signum() * std::f64::consts::FRAC_PI_2,
                    _ if a.v < 0.0 => p.yaw + std::f64::consts::PI,
                    _ => p.yaw,
                };
                let (c, s) = (p.yaw.cos(), p.yaw.sin());
                Object {
                    id: a.id,
                    class: a.class,
                    bbox: Box2 { x: p.x, y: p.y, yaw, length: a.length, width: a.width },
                    velocity: (a.v * c - a.vd * s, a.v * s + a.vd * c),
                }
            })
            .collect();
        Snapshot {
            t: self.t,
            ego: self.ego_pose,
            ego_v: self.ego_v,
            ego_s: self.ego_s,
            ego_d: self.ego_d,
            objects,
            light: self.light(),
        }
    }
}
