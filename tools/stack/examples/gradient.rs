//! Experiment harness for the quality gradient (not part of the product): train stack A and B
//! with the configuration from the environment and score them on val in candle.
//! TRAIN=80 VAL=40 STEPS=1000 LR=3e-3 BATCH=32 CLEAR=3 cargo run --release -p drivingagent-stack --example gradient
use candle_core::{Device, Tensor};
use drivingagent_nn::train::{TrainConfig, Trainable, train};
use drivingagent_stack::{CLEARANCE_WEIGHT, StackDef, TargetKind, dataset, stack_a, stack_b};
use drivingagent_world::metrics::{OpenLoopAccumulator, Protocol, score_frame};
use drivingagent_world::scene::{Split, scene};
use drivingagent_world::{Frame, scene_frames};

fn env(k: &str, d: f64) -> f64 {
    std::env::var(k).ok().and_then(|v| v.parse().ok()).unwrap_or(d)
}

fn eval(name: &str, def: &StackDef, m: &Trainable, val: &[Frame]) {
    let data = dataset(def, val);
    let usable: Vec<&Frame> =
        val.iter().filter(|f| f.gt.ego_future.len() == 6 && f.gt.objects_future.len() == 6).collect();
    let (mut acc, mut cv) = (OpenLoopAccumulator::default(), OpenLoopAccumulator::default());
    let n = data.len();
    for start in (0..n).step_by(256) {
        let end = (start + 256).min(n);
        let inputs: Vec<Tensor> = data
            .inputs
            .iter()
            .map(|(d, v)| {
                let per: usize = d.iter().product();
                let mut shape = vec![end - start];
                shape.extend_from_slice(d);
                Tensor::from_slice(&v[start * per..end * per], shape, &Device::Cpu).unwrap()
            })
            .collect();
        let out = m.forward(&inputs).unwrap();
        let plans: Vec<Vec<f32>> = out[0].to_vec2().unwrap();
        for (i, p) in plans.iter().enumerate() {
            let f = usable[start + i];
            let plan = drivingagent_stack::waypoints(p);
            if let Some(s) = score_frame(&plan, &f.gt.ego_future, &f.gt.objects_future) {
                acc.add(s);
            }
            let v = f.ego_speed as f64;
            let c: Vec<(f64, f64)> = (1..=6).map(|t| (v * 0.5 * t as f64, 0.0)).collect();
            if let Some(s) = score_frame(&c, &f.gt.ego_future, &f.gt.objects_future) {
                cv.add(s);
            }
        }
    }
    let r = acc.result(Protocol::Vad);
    let c = cv.result(Protocol::Vad);
    println!(
        "{name}: L2 {:.3} (3s {:.3}) col {:.3} | CV L2 {:.3} col {:.3} | frames {}",
        r.l2_avg(),
        r.l2[2],
        r.collision_avg(),
        c.l2_avg(),
        c.collision_avg(),
        r.frames
    );
}

fn main() {
    let n_train = env("TRAIN", 80.0) as usize;
    let n_val = env("VAL", 40.0) as usize;
    let t0 = std::time::Instant::now();
    let train_frames: Vec<Frame> = (0..n_train).flat_map(|i| scene_frames(&scene(Split::Train, i))).collect();
    let val: Vec<Frame> = (0..n_val).flat_map(|i| scene_frames(&scene(Split::Val, i))).collect();
    eprintln!("rendered in {:.1} s", t0.elapsed().as_secs_f64());
    let cfg = TrainConfig {
        steps: env("STEPS", 1000.0) as usize,
        batch: env("BATCH", 32.0) as usize,
        lr: env("LR", 3e-3),
        seed: 7,
        held_out: 0.1,
        progress: false,
    };
    let which = std::env::var("STACKS").unwrap_or("ab".into());
    for (tag, mut def) in [("A", stack_a()), ("B", stack_b())] {
        if !which.contains(&tag.to_lowercase()) {
            continue;
        }
        // The clearance loss weight (0: imitation only).
        let clear = env("CLEAR", CLEARANCE_WEIGHT as f64) as f32;
        def.targets.retain(|t| t.1 != TargetKind::Clearance);
        if clear > 0.0 {
            def.targets.push((0, TargetKind::Clearance, clear));
        }
        let t = std::time::Instant::now();
        let data = dataset(&def, &train_frames);
        let mut m = Trainable::new(def.graph.clone(), &def.init_weights(cfg.seed)).unwrap();
        let rep = train(&mut m, &data, &cfg).unwrap();
        eprintln!(
            "{tag} trained in {:.1} s: held-out {:.3} -> {:.3}",
            t.elapsed().as_secs_f64(),
            rep.initial_held_out_loss,
            rep.held_out_loss
        );
        eval(&format!("{tag} train"), &def, &m, &train_frames[..train_frames.len().min(2000)]);
        eval(&format!("{tag} val"), &def, &m, &val);
    }
}
