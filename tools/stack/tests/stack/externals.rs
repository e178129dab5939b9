//! The analytic external components do what their profiles say: retrieval ranks the rule that
//! matches the zone first; the instruction encoder maps equal instructions to equal embeddings
//! and different ones apart.

use candle_core::{Device, Tensor};
use drivingagent_nn::train::Trainable;
use drivingagent_stack::externals::{BOW_LEN, RULES, bag_of_words, instruction_encoder, retrieval};
use drivingagent_world::frame::{BEV_CHANNELS, BEV_SIZE, channel, tokenize};

fn bev_with(zones: &[(usize, f32)]) -> Vec<f32> {
    let mut bev = vec![0.0f32; BEV_CHANNELS * BEV_SIZE * BEV_SIZE];
    let plane = BEV_SIZE * BEV_SIZE;
    // Road over half of the view; each zone channel over `fraction` of it.
    for v in &mut bev[channel::ROAD * plane..channel::ROAD * plane + plane / 2] {
        *v = 1.0;
    }
    for &(ch, fraction) in zones {
        let n = (plane as f32 * fraction) as usize;
        for v in &mut bev[ch * plane..ch * plane + n] {
            *v = 1.0;
        }
    }
    bev
}

fn best_rule(bev: Vec<f32>) -> usize {
    let (def, w) = retrieval();
    let m = Trainable::new(def.graph.clone(), &w).unwrap();
    let x = Tensor::from_vec(bev, (1, BEV_CHANNELS, BEV_SIZE, BEV_SIZE), &Device::Cpu).unwrap();
    let scores: Vec<f32> = m.forward(&[x]).unwrap()[0].flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(scores.len(), RULES.len());
    (0..scores.len()).max_by(|&a, &b| scores[a].total_cmp(&scores[b])).unwrap()
}

#[test]
fn retrieval_ranks_the_rule_of_the_zone_first() {
    assert_eq!(best_rule(bev_with(&[(channel::LIGHT, 0.03)])), 0, "a traffic light");
    assert_eq!(best_rule(bev_with(&[(channel::SPEED_LIMIT, 0.1)])), 1, "a speed limit");
    assert_eq!(best_rule(bev_with(&[(channel::NO_ENTRY, 0.1)])), 2, "a closed lane");
    assert_eq!(best_rule(bev_with(&[(channel::SPEED_LIMIT, 0.1), (channel::NO_ENTRY, 0.1)])), 3, "works zone");
    assert_eq!(best_rule(bev_with(&[])), 5, "open road");
}

#[test]
fn the_instruction_encoder_is_deterministic_and_tells_instructions_apart() {
    let (def, w) = instruction_encoder();
    let m = Trainable::new(def.graph.clone(), &w).unwrap();
    let embed = |text: &str| -> Vec<f32> {
        let mut bow = vec![0.0f32; BOW_LEN];
        bag_of_words(&tokenize(text), &mut bow);
        let x = Tensor::from_vec(bow, (1, BOW_LEN), &Device::Cpu).unwrap();
        m.forward(&[x]).unwrap()[0].flatten_all().unwrap().to_vec1().unwrap()
    };
    let (a, b, c) =
        (embed("turn left at the light"), embed("turn left at the light"), embed("keep right and slow down"));
    assert_eq!(a, b);
    let d: f32 = a.iter().zip(&c).map(|(x, y)| (x - y).abs()).sum();
    assert!(d > 0.5, "{d}");
}
