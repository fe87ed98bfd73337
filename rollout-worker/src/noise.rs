//! Exploration noise: the paper's Ornstein-Uhlenbeck process (eq. 29), Gaussian as an option.

use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// Which noise perturbs the actor's actions while training.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum NoiseConfig {
    /// `x += theta (mu - x) dt + sigma sqrt(dt) N(0, 1)`, reset to `mu` at each episode start.
    OrnsteinUhlenbeck {
        /// Mean reversion rate.
        theta: f64,
        /// Scale (the paper: 0.3).
        sigma: f64,
        /// Process time step (0.01, as the common DDPG implementations).
        dt: f64,
    },
    /// Independent `N(0, sigma^2)` per step.
    Gaussian {
        /// Standard deviation.
        sigma: f64,
    },
}

impl Default for NoiseConfig {
    fn default() -> Self {
        NoiseConfig::OrnsteinUhlenbeck { theta: 0.15, sigma: 0.3, dt: 0.01 }
    }
}

/// The noise state of one environment instance (one value per action component).
#[derive(Debug, Clone)]
pub struct ActionNoise {
    cfg: NoiseConfig,
    state: Vec<f64>,
}

impl ActionNoise {
    /// Noise for `dim` action components, at rest.
    pub fn new(cfg: NoiseConfig, dim: usize) -> Self {
        Self { cfg, state: vec![0.0; dim] }
    }

    /// The process state, one value per action component.
    pub fn state(&self) -> &[f64] {
        &self.state
    }

    /// Restores a checkpointed process state.
    pub fn set_state(&mut self, s: &[f64]) -> Result<(), String> {
        if s.len() != self.state.len() || s.iter().any(|x| !x.is_finite()) {
            return Err(format!("noise state must be {} finite values", self.state.len()));
        }
        self.state.copy_from_slice(s);
        Ok(())
    }

    /// Back to rest (episode start).
    pub fn reset(&mut self) {
        self.state.iter_mut().for_each(|x| *x = 0.0);
    }

    /// Advances the process and adds it to `action`, scaled by `scale` (1.0 = configured noise;
    /// a schedule may anneal it).
    pub fn perturb(&mut self, rng: &mut impl Rng, action: &mut [f32], scale: f64) {
        for (x, a) in self.state.iter_mut().zip(action.iter_mut()) {
            let n: f64 = rng.sample(StandardNormal);
            match self.cfg {
                NoiseConfig::OrnsteinUhlenbeck { theta, sigma, dt } => *x += theta * (0.0 - *x) * dt + sigma * dt.sqrt() * n,
                NoiseConfig::Gaussian { sigma } => *x = sigma * n,
            }
            *a += (scale * *x) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn ou_noise_is_correlated_and_has_its_stationary_spread() {
        let mut n = ActionNoise::new(NoiseConfig::default(), 1);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let xs: Vec<f64> = (0..200_000)
            .map(|_| {
                let mut a = [0.0f32];
                n.perturb(&mut rng, &mut a, 1.0);
                a[0] as f64
            })
            .collect();
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64;
        // Stationary variance sigma^2 / (2 theta) = 0.3.
        assert!((var - 0.3).abs() < 0.05, "variance {var}");
        let lag1 = xs.windows(2).map(|w| (w[0] - mean) * (w[1] - mean)).sum::<f64>() / (xs.len() - 1) as f64 / var;
        assert!(lag1 > 0.99, "lag-1 autocorrelation {lag1}");
        n.reset();
        let mut a = [0.0f32];
        let mut quiet = ActionNoise::new(NoiseConfig::OrnsteinUhlenbeck { theta: 0.15, sigma: 0.0, dt: 0.01 }, 1);
        quiet.perturb(&mut rng, &mut a, 1.0);
        assert_eq!(a[0], 0.0);
    }
}
