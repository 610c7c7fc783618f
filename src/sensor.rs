//! The sensor model: Gaussian noise on chosen observation dims, with its own seeded RNG per
//! environment so that results do not depend on how environments are batched.

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// Per-dimension noise standard deviations of the sensor model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SensorModel {
    /// sigma per observation dim (0 = clean).
    pub sigma: Vec<f32>,
}

impl SensorModel {
    /// The task's sensor perturbation: joint positions 0.05, joint velocities 0.1, cube
    /// position 0.05, everything else clean (36-dim layout).
    pub fn lift_task(scale: f32) -> Self {
        let mut sigma = vec![0.0; 36];
        sigma[0..9].iter_mut().for_each(|s| *s = 0.05 * scale);
        sigma[9..18].iter_mut().for_each(|s| *s = 0.1 * scale);
        sigma[18..21].iter_mut().for_each(|s| *s = 0.05 * scale);
        SensorModel { sigma }
    }

    /// No noise at all.
    pub fn clean(dim: usize) -> Self {
        SensorModel { sigma: vec![0.0; dim] }
    }

    pub fn is_clean(&self) -> bool {
        self.sigma.iter().all(|s| *s == 0.0)
    }
}

/// One RNG stream per environment.
pub struct SensorNoise {
    model: SensorModel,
    rngs: Vec<rand::rngs::StdRng>,
}

impl SensorNoise {
    /// Streams for `n` environments; stream i depends only on (seed, first + i).
    pub fn new(model: SensorModel, seed: u64, first: u64, n: usize) -> Self {
        let rngs = (0..n as u64)
            .map(|i| rand::rngs::StdRng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (first + i).wrapping_mul(0xD1B5_4A32_D192_ED03)))
            .collect();
        SensorNoise { model, rngs }
    }

    pub fn model(&self) -> &SensorModel {
        &self.model
    }

    /// `out = clean + eps`, row by row.
    pub fn corrupt(&mut self, clean: &[f32], out: &mut [f32]) {
        let d = self.model.sigma.len();
        out.copy_from_slice(clean);
        if self.model.is_clean() {
            return;
        }
        for (row, rng) in out.chunks_exact_mut(d).zip(self.rngs.iter_mut()) {
            for (v, s) in row.iter_mut().zip(&self.model.sigma) {
                if *s > 0.0 {
                    let z: f32 = StandardNormal.sample(rng);
                    *v += s * z;
                }
            }
        }
    }

    /// Oracle recovery: the mean of `k` fresh sensor samples of the clean observation.
    pub fn recover(&mut self, clean: &[f32], k: usize, out: &mut [f32]) {
        let d = self.model.sigma.len();
        out.copy_from_slice(clean);
        if self.model.is_clean() || k == 0 {
            return;
        }
        let inv = 1.0 / k as f32;
        for (row, rng) in out.chunks_exact_mut(d).zip(self.rngs.iter_mut()) {
            for (v, s) in row.iter_mut().zip(&self.model.sigma) {
                if *s > 0.0 {
                    let mut acc = 0.0f32;
                    for _ in 0..k {
                        let z: f32 = StandardNormal.sample(rng);
                        acc += z;
                    }
                    *v += s * acc * inv;
                }
            }
        }
    }
}

/// Wilson score interval for `k` successes in `n` trials at 95%.
pub fn wilson95(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = 1.959963984540054f64;
    let n = n as f64;
    let p = k as f64 / n;
    let den = 1.0 + z * z / n;
    let c = (p + z * z / (2.0 * n)) / den;
    let h = z * ((p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt()) / den;
    ((c - h).max(0.0), (c + h).min(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_known_values() {
        // 95 of 100: (0.8882, 0.9785) by the closed form.
        let (lo, hi) = wilson95(95, 100);
        assert!((lo - 0.8882).abs() < 1e-3 && (hi - 0.9785).abs() < 1e-3, "{lo} {hi}");
        let (lo, hi) = wilson95(0, 10);
        assert!(lo == 0.0 && (hi - 0.2775).abs() < 1e-3);
    }

    #[test]
    fn noise_has_the_model_sigma_and_recovery_divides_variance_by_k() {
        let m = SensorModel::lift_task(1.0);
        let n = 4000;
        let clean: Vec<f32> = (0..n * 36).map(|i| (i % 7) as f32 * 0.1).collect();
        let mut noise = SensorNoise::new(m.clone(), 5, 0, n);
        let mut raw = vec![0.0; n * 36];
        let mut rec = vec![0.0; n * 36];
        noise.corrupt(&clean, &mut raw);
        noise.recover(&clean, 5, &mut rec);
        for j in [0usize, 12, 19, 30] {
            let var = |x: &[f32]| (0..n).map(|i| ((x[i * 36 + j] - clean[i * 36 + j]) as f64).powi(2)).sum::<f64>() / n as f64;
            let s2 = (m.sigma[j] as f64).powi(2);
            let (vr, vc) = (var(&raw), var(&rec));
            if s2 == 0.0 {
                assert_eq!(vr, 0.0);
                assert_eq!(vc, 0.0);
            } else {
                // var estimate of n samples: relative sd sqrt(2/n) ~ 2.2%; allow 5 sd
                assert!((vr / s2 - 1.0).abs() < 0.12, "dim {j}: {vr} vs {s2}");
                assert!((vc * 5.0 / s2 - 1.0).abs() < 0.12, "dim {j}: recovered {vc} vs {}", s2 / 5.0);
            }
        }
    }

    #[test]
    fn streams_do_not_depend_on_batching() {
        let m = SensorModel::lift_task(1.0);
        let clean = vec![0.0f32; 6 * 36];
        let mut all = vec![0.0; 6 * 36];
        SensorNoise::new(m.clone(), 9, 10, 6).corrupt(&clean, &mut all);
        let mut tail = vec![0.0; 2 * 36];
        SensorNoise::new(m, 9, 14, 2).corrupt(&clean[..72], &mut tail);
        assert_eq!(&all[4 * 36..], &tail[..]);
    }
}
