//! Experiment harness for closed-loop training data (not part of the product): train stack A
//! and/or B on the expert's frames alone or with frames off the expert's path, then drive the
//! val routes closed-loop with the planner in candle and print the Bench2Drive summary.
//! MODE=expert|dart|dagger TRAIN=600 VAL=150 STEPS=3000 STACKS=ab \
//!   cargo run --release -p drivingagent-stack --example closed_loop
use drivingagent_nn::train::{TrainConfig, Trainable, train};
use drivingagent_stack::recovery::{Recovery, dagger_frames, dart_frames, plan_with};
use drivingagent_stack::{StackDef, dataset, has_future, stack_a, stack_b};
use drivingagent_world::closed::run_closed_loop;
use drivingagent_world::metrics::{Infractions, RouteResult, closed_loop_summary};
use drivingagent_world::scene::{Split, scene};
use drivingagent_world::{Frame, scene_frames};

fn env(k: &str, d: f64) -> f64 {
    std::env::var(k).ok().and_then(|v| v.parse().ok()).unwrap_or(d)
}

fn plan(def: &StackDef, m: &Trainable, f: &Frame) -> Vec<(f64, f64)> {
    plan_with(def, m, f).unwrap()
}

fn summary(name: &str, routes: &[RouteResult]) {
    let (ds, sr) = closed_loop_summary(routes);
    let s = Infractions::summed(routes.iter().map(|r| &r.infractions));
    let rc = routes.iter().map(|r| r.completion).sum::<f64>() / routes.len() as f64;
    println!(
        "{name}: DS {ds:.2} SR {sr:.1} RC {rc:.1} | ped {} veh {} static {} | red {} yield {} timeout {}",
        s.pedestrian, s.vehicle, s.layout, s.red_light, s.yield_, s.timeout
    );
}

fn main() {
    let n_train = env("TRAIN", 600.0) as usize;
    let n_val = env("VAL", 150.0) as usize;
    let mode = std::env::var("MODE").unwrap_or("dart".into());
    let cfg = TrainConfig {
        steps: env("STEPS", 3000.0) as usize,
        batch: 32,
        lr: 3e-3,
        seed: 7,
        held_out: 0.1,
        progress: false,
    };
    let d = Recovery::default();
    let rec = Recovery {
        speed_sigma: env("SPEED_SIGMA", d.speed_sigma),
        lateral_sigma: env("LAT_SIGMA", d.lateral_sigma),
        span: env("SPAN", d.span as f64) as usize,
        expert_share: env("EXPERT_SHARE", d.expert_share),
    };
    let t0 = std::time::Instant::now();
    let mut frames: Vec<Frame> = (0..n_train).flat_map(|i| scene_frames(&scene(Split::Train, i))).collect();
    if mode == "dart" {
        frames.extend((0..n_train).flat_map(|i| dart_frames(&scene(Split::Train, i), &rec)));
    }
    eprintln!("{} frames rendered in {:.1} s", frames.len(), t0.elapsed().as_secs_f64());
    if mode == "privileged" {
        // The expert's own plan from each closed-loop state: what a perfect planner scores
        // through this controller.
        let routes: Vec<RouteResult> = (0..n_val)
            .map(|i| {
                let spec = scene(Split::Val, i);
                let mut cl = drivingagent_world::closed::ClosedLoop::new(&spec);
                while !cl.done() {
                    let p = cl.labelled_frame().gt.ego_future;
                    cl.step(&p);
                }
                cl.result()
            })
            .collect();
        summary("privileged expert", &routes);
        return;
    }
    let which = std::env::var("STACKS").unwrap_or("ab".into());
    for (tag, def) in [("A", stack_a()), ("B", stack_b())] {
        if !which.contains(&tag.to_lowercase()) {
            continue;
        }
        let t = std::time::Instant::now();
        let mut m = Trainable::new(def.graph.clone(), &def.init_weights(cfg.seed)).unwrap();
        let rep = train(&mut m, &dataset(&def, &frames), &cfg).unwrap();
        eprintln!("{tag} trained in {:.1} s: held-out {:.3}", t.elapsed().as_secs_f64(), rep.held_out_loss);
        if mode == "dagger" {
            let eval = |m: &Trainable| {
                (0..n_val)
                    .map(|i| run_closed_loop(&scene(Split::Val, i), &mut |f| plan(&def, m, f)))
                    .collect::<Vec<_>>()
            };
            let mut more = frames.clone();
            for round in 0..env("ROUNDS", 1.0) as usize {
                summary(&format!("{tag} {mode} round {round}"), &eval(&m));
                for i in 0..n_train {
                    more.extend(dagger_frames(&scene(Split::Train, i), &rec, &mut |f| plan(&def, &m, f)));
                }
                let mut m2 = Trainable::new(def.graph.clone(), &def.init_weights(cfg.seed)).unwrap();
                let mut data = dataset(&def, &more);
                // WEIGHT: the rollout frames' sample weight beside the expert's (1).
                let w = env("WEIGHT", 1.0) as f32;
                if w != 1.0 {
                    let expert = frames.iter().filter(|f| has_future(f)).count();
                    data.weights = (0..data.len()).map(|i| if i < expert { 1.0 } else { w }).collect();
                }
                train(&mut m2, &data, &cfg).unwrap();
                m = m2;
            }
        }
        let routes: Vec<RouteResult> =
            (0..n_val).map(|i| run_closed_loop(&scene(Split::Val, i), &mut |f| plan(&def, &m, f))).collect();
        summary(&format!("{tag} {mode}"), &routes);
        let mut acc = drivingagent_world::OpenLoopAccumulator::default();
        for i in 0..n_val {
            for f in scene_frames(&scene(Split::Val, i)) {
                let p = plan(&def, &m, &f);
                if let Some(s) = drivingagent_world::score_frame(&p, &f.gt.ego_future, &f.gt.objects_future) {
                    acc.add(s);
                }
            }
        }
        let r = acc.result(drivingagent_world::Protocol::Vad);
        println!("{tag} {mode} open loop: L2 avg {:.3}, Col avg {:.3} %", r.l2_avg(), r.collision_avg() * 100.0);
    }
}
