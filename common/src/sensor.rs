//! What the encoders report. The simulated robot's are exact; for studies of robustness
//! (`rehab sweep`, `rehab sim --angle-noise-rad`) this stage adds zero-mean Gaussian noise of a
//! given standard deviation to the measured joint angles θ, as the estimator and the
//! controller then see them. The plant's true state, and the metrics computed from it, are
//! untouched. Seeded, so a study is reproducible; no allocation.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use rehab_wire::samples::JointState;

/// Gaussian encoder noise on the measured angles, seeded (reproducible).
#[derive(Debug, Clone)]
pub struct AngleNoise {
    rng: ChaCha8Rng,
    std_rad: f64,
}

impl AngleNoise {
    /// Noise of standard deviation `std_rad` per joint and tick; `None` for 0 (exact encoders,
    /// bit-identical to no noise stage at all).
    pub fn new(std_rad: f64, seed: u64) -> Option<AngleNoise> {
        (std_rad > 0.0).then(|| AngleNoise {
            rng: ChaCha8Rng::seed_from_u64(seed),
            std_rad,
        })
    }

    /// The sample as measured: θ plus noise.
    pub fn step(&mut self, js: &JointState) -> JointState {
        let mut measured = *js;
        for theta in measured.theta.iter_mut() {
            let z: f64 = self.rng.sample(StandardNormal);
            *theta += self.std_rad * z;
        }
        measured
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_noise_has_the_given_spread_and_repeats_with_its_seed() {
        assert!(AngleNoise::new(0.0, 1).is_none());
        let js = JointState {
            theta: [0.5, -0.25],
            ..JointState::default()
        };
        let draws = |seed| {
            let mut n = AngleNoise::new(0.01, seed).unwrap();
            (0..20_000)
                .map(|_| n.step(&js).theta[0] - 0.5)
                .collect::<Vec<f64>>()
        };
        let d = draws(3);
        let mean = d.iter().sum::<f64>() / d.len() as f64;
        let std = (d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / d.len() as f64).sqrt();
        assert!(
            mean.abs() < 3e-4 && (std - 0.01).abs() < 3e-4,
            "{mean} {std}"
        );
        assert_eq!(d, draws(3));
        assert_ne!(d, draws(4));
    }
}
