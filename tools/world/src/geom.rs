//! Poses, oriented boxes and the route.

use nalgebra::{Rotation2, Vector2};

/// `a` in (−π, π]; an angle already there is returned unchanged (bit for bit).
pub fn wrap_angle(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    if a > -PI && a <= PI {
        return a;
    }
    let r = a.rem_euclid(TAU);
    if r > PI { r - TAU } else { r }
}

/// A planar pose: position (m) and heading (rad, counter-clockwise from +x).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

impl Pose {
    pub fn new(x: f64, y: f64, yaw: f64) -> Pose {
        Pose { x, y, yaw }
    }

    /// A world point in this pose's frame (x forward, y left).
    pub fn to_local(&self, x: f64, y: f64) -> (f64, f64) {
        let v = Rotation2::new(-self.yaw) * Vector2::new(x - self.x, y - self.y);
        (v.x, v.y)
    }

    /// A point in this pose's frame, in the world.
    pub fn to_world(&self, x: f64, y: f64) -> (f64, f64) {
        let v = Rotation2::new(self.yaw) * Vector2::new(x, y);
        (self.x + v.x, self.y + v.y)
    }
}

/// An oriented rectangle: centre, heading, length (along heading), width.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Box2 {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub length: f64,
    pub width: f64,
}

impl Box2 {
    pub fn corners(&self) -> [(f64, f64); 4] {
        let (c, s) = (self.yaw.cos(), self.yaw.sin());
        let (hl, hw) = (self.length / 2.0, self.width / 2.0);
        [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)].map(|(a, b)| (self.x + a * c - b * s, self.y + a * s + b * c))
    }

    /// Separating-axis overlap test of two oriented rectangles.
    pub fn overlaps(&self, other: &Box2) -> bool {
        let a = self.corners();
        let b = other.corners();
        for yaw in
            [self.yaw, self.yaw + std::f64::consts::FRAC_PI_2, other.yaw, other.yaw + std::f64::consts::FRAC_PI_2]
        {
            let (ax, ay) = (yaw.cos(), yaw.sin());
            let proj = |p: &(f64, f64)| p.0 * ax + p.1 * ay;
            let (amin, amax) = a.iter().map(proj).fold((f64::MAX, f64::MIN), |(lo, hi), v| (lo.min(v), hi.max(v)));
            let (bmin, bmax) = b.iter().map(proj).fold((f64::MAX, f64::MIN), |(lo, hi), v| (lo.min(v), hi.max(v)));
            if amax < bmin || bmax < amin {
                return false;
            }
        }
        true
    }

    /// Whether a point lies inside.
    pub fn contains(&self, x: f64, y: f64) -> bool {
        let (c, s) = (self.yaw.cos(), self.yaw.sin());
        let (dx, dy) = (x - self.x, y - self.y);
        let (u, v) = (dx * c + dy * s, -dx * s + dy * c);
        u.abs() <= self.length / 2.0 && v.abs() <= self.width / 2.0
    }

    /// The same box seen from `frame` (its centre and heading in that frame, the heading in
    /// (−π, π]).
    pub fn in_frame(&self, frame: &Pose) -> Box2 {
        let (x, y) = frame.to_local(self.x, self.y);
        Box2 { x, y, yaw: wrap_angle(self.yaw - frame.yaw), ..*self }
    }
}

/// The ego's route: a straight approach, an optional 90° turn of radius `radius`, a straight
/// exit, sampled every `STEP` metres so that poses along it are cheap.
#[derive(Clone, Debug)]
pub struct Route {
    samples: Vec<Pose>,
}

pub const ROUTE_STEP: f64 = 0.25;

impl Route {
    /// `turn`: −1 right, 0 straight, +1 left, taken at arc length `turn_at`.
    pub fn new(turn: i8, turn_at: f64, radius: f64, length: f64) -> Route {
        let mut samples = Vec::new();
        let n = (length / ROUTE_STEP).ceil() as usize + 1;
        let arc = radius * std::f64::consts::FRAC_PI_2;
        let (mut x, mut y, mut yaw) = (0.0f64, 0.0f64, 0.0f64);
        for i in 0..n {
            samples.push(Pose::new(x, y, yaw));
            let s = i as f64 * ROUTE_STEP;
            // The part of this step that lies on the arc turns the heading.
            let on_arc = if turn != 0 { ((s + ROUTE_STEP).min(turn_at + arc) - s.max(turn_at)).max(0.0) } else { 0.0 };
            let dyaw = turn as f64 / radius * on_arc;
            let mid = yaw + dyaw / 2.0;
            x += ROUTE_STEP * mid.cos();
            y += ROUTE_STEP * mid.sin();
            yaw += dyaw;
        }
        Route { samples }
    }

    pub fn length(&self) -> f64 {
        (self.samples.len() - 1) as f64 * ROUTE_STEP
    }

    /// Pose at arc length `s` (clamped), offset `d` metres to the left.
    pub fn pose_at(&self, s: f64, d: f64) -> Pose {
        let f = (s / ROUTE_STEP).clamp(0.0, (self.samples.len() - 1) as f64);
        let i = (f.floor() as usize).min(self.samples.len() - 2);
        let t = f - i as f64;
        let (a, b) = (self.samples[i], self.samples[i + 1]);
        let yaw = a.yaw + (b.yaw - a.yaw) * t;
        let (x, y) = (a.x + (b.x - a.x) * t, a.y + (b.y - a.y) * t);
        Pose::new(x - d * yaw.sin(), y + d * yaw.cos(), yaw)
    }

    /// Arc length and signed lateral offset of a world point (nearest sample).
    pub fn project(&self, x: f64, y: f64) -> (f64, f64) {
        let (mut best, mut bi) = (f64::MAX, 0);
        for (i, p) in self.samples.iter().enumerate() {
            let d = (p.x - x).powi(2) + (p.y - y).powi(2);
            if d < best {
                best = d;
                bi = i;
            }
        }
        let p = self.samples[bi];
        let (_, lat) = p.to_local(x, y);
        (bi as f64 * ROUTE_STEP, lat)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_and_boxes_overlap_by_sat() {
        let p = Pose::new(10.0, 5.0, 0.7);
        let (lx, ly) = p.to_local(12.0, 9.0);
        let (wx, wy) = p.to_world(lx, ly);
        assert!((wx - 12.0).abs() < 1e-9 && (wy - 9.0).abs() < 1e-9);
        let a = Box2 { x: 0.0, y: 0.0, yaw: 0.0, length: 4.0, width: 2.0 };
        assert!(a.overlaps(&Box2 { x: 3.9, y: 0.0, yaw: 0.0, length: 4.0, width: 2.0 }));
        assert!(!a.overlaps(&Box2 { x: 4.1, y: 0.0, yaw: 0.0, length: 4.0, width: 2.0 }));
        // A 45° box whose corner just misses.
        assert!(!a.overlaps(&Box2 { x: 3.5, y: 2.5, yaw: std::f64::consts::FRAC_PI_4, length: 1.0, width: 1.0 }));
        assert!(a.contains(1.9, 0.9) && !a.contains(2.1, 0.0));
    }

    #[test]
    fn a_left_turn_route_ends_heading_north() {
        let r = Route::new(1, 50.0, 12.0, 120.0);
        let end = r.pose_at(r.length(), 0.0);
        assert!((end.yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-6, "{end:?}");
        assert!((end.x - (50.0 + 12.0)).abs() < 0.1, "{end:?}");
        let (s, d) = r.project(20.0, 1.5);
        assert!((s - 20.0).abs() <= ROUTE_STEP && (d - 1.5).abs() < 1e-6);
        let p = r.pose_at(20.0, 3.5);
        assert!((p.y - 3.5).abs() < 1e-9);
    }
}
