//! Whether the long-tail proposer's output carries the hazard: its first value (hazard in view)
//! on the long-tail slice's hazard frames vs the other frames.
use drivingagent_designer::*;
use drivingagent_world::scene::{Split, VAL_SCENES, scene_with_hazard};

fn main() {
    let stack = std::env::args().nth(1).unwrap_or(".cache/reference/stack.ron".into());
    let space = space::DesignSpace::read(std::path::Path::new(&stack)).unwrap();
    let needed = vec!["longtail_proposal".to_string()];
    let ev = eval::Evaluator::new(&space, &needed).unwrap();
    let scenes: Vec<_> = (0..40).map(|i| (i, scene_with_hazard(Split::Val, VAL_SCENES + i))).collect();
    let d = eval::collect(&space, &ev, &needed, &scenes, &indicatif::ProgressBar::hidden()).unwrap();
    let p = &d.fields["longtail_proposal"];
    let (mut h, mut nh, mut o, mut no) = (0.0, 0, 0.0, 0);
    let mut hit = 0;
    for (i, c) in d.ctx.iter().enumerate() {
        let v = p[i * 257] as f64;
        if c.hazard_visible {
            h += v;
            nh += 1;
            if v > 0.5 {
                hit += 1;
            }
        } else {
            o += v;
            no += 1;
        }
    }
    println!(
        "hazard frames {nh}: mean p0 {:.3}, >0.5 on {hit}; other frames {no}: mean p0 {:.3}",
        h / nh as f64,
        o / no as f64
    );
}
