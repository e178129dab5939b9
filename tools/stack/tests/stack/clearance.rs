//! The clearance target: records are the nearest vehicles and pedestrians along the expert's
//! path, and none asks for more room than the expert itself kept.

use drivingagent_stack::{CLEARANCE_AGENTS, CLEARANCE_MARGIN, clearance};
use drivingagent_world::frame::FUTURE_STEPS;
use drivingagent_world::metrics::EGO_SHIFT;
use drivingagent_world::scene::{Split, scene};
use drivingagent_world::scene_frames;

#[test]
fn clearance_records_never_ask_more_than_the_expert_kept() {
    let mut valid = 0usize;
    for i in 0..6 {
        for f in scene_frames(&scene(Split::Val, i)).iter().filter(|f| f.gt.ego_future.len() == FUTURE_STEPS) {
            let rec = clearance(f);
            assert_eq!(rec.len(), CLEARANCE_AGENTS * FUTURE_STEPS * 5);
            for (k, r) in rec.chunks(5).enumerate() {
                let t = k % FUTURE_STEPS;
                assert!(r[2] > 0.0 && r[3] > 0.0, "contact half-distances must be positive: {r:?}");
                let (gx, gy) = f.gt.ego_future[t];
                let d = ((gx + EGO_SHIFT - r[0] as f64) / r[2] as f64).hypot((gy - r[1] as f64) / r[3] as f64);
                if r[4] > 0.0 {
                    valid += 1;
                    assert!(d >= CLEARANCE_MARGIN as f64 - 1e-4, "valid record inside the expert's margin: d = {d}");
                }
            }
        }
    }
    assert!(valid > 100, "only {valid} valid agent records in 6 scenes");
}
