//! Training frames off the expert's path (DART, DAgger) and the planners' DAgger training.

use drivingagent_nn::train::TrainConfig;
use drivingagent_stack::recovery::{Recovery, dagger_frames, dart_frames};
use drivingagent_stack::stack_b;
use drivingagent_world::scene::{Split, scene};
use drivingagent_world::scene_frames;

#[test]
fn dart_frames_leave_the_experts_path_and_are_labelled_and_deterministic() {
    let spec = scene(Split::Train, 3);
    let rec = Recovery::default();
    let a = dart_frames(&spec, &rec);
    assert_eq!(a.len(), 40);
    assert!(a.iter().all(|f| f.gt.ego_future.len() == 6 && f.gt.objects_future.len() == 6));
    let b = dart_frames(&spec, &rec);
    assert!(a.iter().zip(&b).all(|(x, y)| x.bev == y.bev && x.gt.ego_future == y.gt.ego_future));
    let expert = scene_frames(&spec);
    let off = a.iter().zip(&expert).filter(|(d, e)| d.gt.snapshot.ego != e.gt.snapshot.ego).count();
    assert!(off > 30, "the noise moved the ego off the expert's path on only {off} of 40 frames");
    // No noise: the expert drives its own labels, so every state is a reachable closed-loop one.
    let calm = dart_frames(&spec, &Recovery { speed_sigma: 0.0, lateral_sigma: 0.0, ..rec });
    assert_eq!(calm[0].gt.ego_future, expert[0].gt.ego_future);
}

#[test]
fn dagger_frames_follow_the_planner_and_carry_the_experts_labels() {
    let spec = scene(Split::Train, 5);
    // A planner that always stops: where it drives (share 0), the ego stands still and the
    // label says go; where the expert drives every frame (share 1), the path is the expert's.
    let mut calls = 0;
    let rec = Recovery { expert_share: 0.0, ..Recovery::default() };
    let stopped = dagger_frames(&spec, &rec, &mut |_| {
        calls += 1;
        vec![(0.0, 0.0); 6]
    });
    assert_eq!(calls, 40);
    let last = stopped.last().unwrap();
    assert!(last.ego_speed < 0.1, "the stopping planner drove at {} m/s", last.ego_speed);
    let moved = last.gt.ego_future.last().unwrap().0;
    assert!(moved > 1.0, "the expert's label from a standstill moves {moved} m in 3 s");
    let mut calls = 0;
    let all_expert = dagger_frames(&spec, &Recovery { expert_share: 1.0, ..rec }, &mut |_| {
        calls += 1;
        Vec::new()
    });
    assert_eq!(calls, 0);
    assert!(all_expert.last().unwrap().ego_speed > 0.5);
}

#[test]
fn dagger_training_adds_the_planners_rollouts_and_caches_every_round() {
    let dir = tempfile::tempdir().unwrap();
    let def = stack_b();
    let frames = scene_frames(&scene(Split::Train, 0));
    let cfg = TrainConfig { steps: 3, batch: 8, lr: 1e-3, seed: 1, held_out: 0.1, progress: false };
    let rec = Recovery::default();
    let (w1, rounds) = def.train_dagger(&frames, 1, &cfg, 1, &rec, dir.path()).unwrap();
    assert_eq!(rounds.len(), 2);
    assert_eq!(rounds[1].added_frames, Some(40), "one scene's rollout is 40 frames");
    assert!(rounds.iter().all(|r| r.report.is_some() && r.cache_file.is_file()));
    assert_ne!(rounds[0].cache_file, rounds[1].cache_file);
    // Again: both rounds from the cache, nothing rolled out, the same weights.
    let (w2, again) = def.train_dagger(&frames, 1, &cfg, 1, &rec, dir.path()).unwrap();
    assert!(again.iter().all(|r| r.report.is_none()));
    assert_eq!(again[1].added_frames, None);
    assert_eq!(w1, w2);
    // Other DAgger settings are another round 1 on the same round 0.
    let other = Recovery { expert_share: 0.9, ..rec };
    let (_, third) = def.train_dagger(&frames, 1, &cfg, 1, &other, dir.path()).unwrap();
    assert!(third[0].report.is_none());
    assert!(third[1].report.is_some());
    assert_ne!(third[1].cache_file, rounds[1].cache_file);
}
