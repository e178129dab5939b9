//! How sensitive the long-tail metric is: hazard collisions on the long-tail slice's hazard
//! frames of a constant-velocity plan (straight on at the current speed) — a planner that
//! ignores the hazard entirely.
use drivingagent_world::frame::FUTURE_STEPS;
use drivingagent_world::metrics::hazard_collisions;
use drivingagent_world::paired::vad_avg;
use drivingagent_world::scene::{Split, VAL_SCENES, scene_with_hazard};
use drivingagent_world::scene_frames;

fn main() {
    let (mut n, mut cv, mut stop) = (0usize, 0.0, 0.0);
    for i in 0..60 {
        for f in scene_frames(&scene_with_hazard(Split::Val, VAL_SCENES + i)) {
            if !f.gt.hazard_visible || f.gt.ego_future.len() < FUTURE_STEPS {
                continue;
            }
            let v = f.ego_speed as f64;
            let plan: Vec<(f64, f64)> = (1..=FUTURE_STEPS).map(|t| (v * 0.5 * t as f64, 0.0)).collect();
            let keep: Vec<(f64, f64)> = (1..=FUTURE_STEPS).map(|_| (0.0, 0.0)).collect();
            n += 1;
            cv += hazard_collisions(&plan, &f.gt.ego_future, &f.gt.objects_future)
                .map_or(0.0, |h| vad_avg(|t| h[t] as u8 as f64));
            stop += hazard_collisions(&keep, &f.gt.ego_future, &f.gt.objects_future)
                .map_or(0.0, |h| vad_avg(|t| h[t] as u8 as f64));
        }
    }
    println!(
        "{n} hazard frames: constant velocity {:.2} %, standing still {:.2} %",
        cv / n as f64 * 100.0,
        stop / n as f64 * 100.0
    );
}
