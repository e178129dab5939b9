//! Paired comparisons: per-frame differences of two configurations on the same frames, with
//! 95 % intervals from a bootstrap over whole scenes (frames of one scene are not independent).
//! Used by the benchmarks and by the design agent's validation gate, so that both judge with
//! the same statistic.

use crate::metrics::FrameScore;

/// The VAD protocol's average of a per-step quantity: the mean of its 1/2/3 s prefix averages
/// (steps 1–2, 1–4, 1–6), so that the mean over frames is the table's figure.
pub fn vad_avg(v: impl Fn(usize) -> f64) -> f64 {
    [2usize, 4, 6].iter().map(|&n| (0..n).map(&v).sum::<f64>() / n as f64).sum::<f64>() / 3.0
}

/// A frame's VAD-protocol averages: (L2 avg in m, collision avg as a fraction), the mean of the
/// 1/2/3 s prefix averages, so that the mean over frames is the table's figure.
pub fn frame_vad(s: &FrameScore) -> (f64, f64) {
    (vad_avg(|t| s.l2[t]), vad_avg(|t| s.collision[t] as u8 as f64))
}

/// A mean difference with a 95 % confidence interval.
#[derive(Clone, Copy, Debug)]
pub struct Diff {
    pub mean: f64,
    pub lo: f64,
    pub hi: f64,
}

impl Diff {
    /// Whether the interval excludes zero.
    pub fn significant(&self) -> bool {
        self.lo > 0.0 || self.hi < 0.0
    }
}

/// Mean of paired per-frame differences `(scene, value)` with a 95 % percentile bootstrap
/// interval that resamples whole scenes (frames of one scene are not independent), 2000
/// resamples from a fixed seed.
pub fn scene_bootstrap(diffs: &[(usize, f64)]) -> Diff {
    let mut scenes: Vec<(usize, f64, usize)> = Vec::new();
    for &(s, d) in diffs {
        match scenes.iter_mut().find(|x| x.0 == s) {
            Some(x) => {
                x.1 += d;
                x.2 += 1;
            }
            None => scenes.push((s, d, 1)),
        }
    }
    let mean_of = |idx: &mut dyn Iterator<Item = usize>| {
        let (sum, n) = idx.fold((0.0, 0usize), |(a, n), i| (a + scenes[i].1, n + scenes[i].2));
        if n == 0 { 0.0 } else { sum / n as f64 }
    };
    let mean = mean_of(&mut (0..scenes.len()));
    let mut rng = crate::rng::Rng::new(0x5eed);
    let mut boots: Vec<f64> =
        (0..2000).map(|_| mean_of(&mut (0..scenes.len()).map(|_| rng.int(0, scenes.len() as u64) as usize))).collect();
    boots.sort_by(f64::total_cmp);
    Diff { mean, lo: boots[50], hi: boots[1949] }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_constant_difference_has_a_point_interval_and_noise_straddles_zero() {
        let same: Vec<(usize, f64)> = (0..300).map(|i| (i / 20, 0.25)).collect();
        let d = scene_bootstrap(&same);
        assert!((d.mean - 0.25).abs() < 1e-12 && (d.lo - 0.25).abs() < 1e-12 && (d.hi - 0.25).abs() < 1e-12);
        assert!(d.significant());
        // Per-scene offsets of ±1 that cancel: the mean is 0 and the interval holds it.
        let noise: Vec<(usize, f64)> = (0..320).map(|i| (i / 20, if (i / 20) % 2 == 0 { 1.0 } else { -1.0 })).collect();
        let d = scene_bootstrap(&noise);
        assert!(d.mean.abs() < 1e-12 && d.lo < 0.0 && d.hi > 0.0, "{d:?}");
        assert!(!d.significant());
    }

    #[test]
    fn scenes_not_frames_are_resampled() {
        // One scene of 100 frames at +1, nine of 1 frame at 0: frame-level resampling would give
        // a tight interval near 0.92; scene resampling sees how much rests on that one scene.
        let mut v: Vec<(usize, f64)> = (0..100).map(|_| (0, 1.0)).collect();
        v.extend((1..10).map(|s| (s, 0.0)));
        let d = scene_bootstrap(&v);
        assert!((d.mean - 100.0 / 109.0).abs() < 1e-12);
        assert!(d.lo < 0.5, "the interval must reflect that one scene carries the mean: {d:?}");
    }
}
