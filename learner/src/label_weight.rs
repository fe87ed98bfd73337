//! DAgger labels weighted by how close the robot is to an obstacle (`[ddpg]
//! label_proximity_gain`, `label_proximity_radius`).
//!
//! Under whole-body collision the students stall or graze at the obstacles, where a small error
//! of the regression costs the episode, while most labels come from open space, where it costs
//! little (docs/body-collision.md). A row whose observation puts the robot within `radius` of
//! an obstacle's collision distance weighs `1 + gain (1 - c / radius)` for its clearance `c`
//! (up to `1 + gain` at contact), the rest 1. The factors are scaled to a mean of 1 over each
//! batch, so the step size stays what it was and only the emphasis moves. The clearance is read
//! from the observation itself (`ObservationLayout::nearest_clearance`), so nothing new travels
//! from the workers.

use anyhow::{bail, Result};
use crl_shared::config::EnvConfig;
use crl_shared::observation::ObservationLayout;

use crate::replay::Batch;

/// What weights one run's labels by proximity.
#[derive(Debug, Clone)]
pub struct ProximityWeights {
    layout: ObservationLayout,
    gain: f64,
    radius: f64,
    factors: Vec<f64>,
}

impl ProximityWeights {
    /// The weighting for observations of `obs_dim` entries of `env`, or `None` with gain 0.
    pub fn new(env: &EnvConfig, obs_dim: usize, gain: f64, radius: f64) -> Result<Option<Self>> {
        if gain == 0.0 {
            return Ok(None);
        }
        let Some(layout) = ObservationLayout::for_dim(env, obs_dim) else {
            bail!("label proximity weights: no {:?} observation layout has {obs_dim} entries", env.observation);
        };
        Ok(Some(Self { layout, gain, radius, factors: Vec::new() }))
    }

    /// A row's weight before the batch's scaling, for clearance `c` metres beyond `d_col`.
    fn factor(&self, c: f64) -> f64 {
        1.0 + self.gain * (1.0 - c.max(0.0) / self.radius).max(0.0)
    }

    /// Multiplies `b`'s row weights (1 where it has none) by each row's factor, the factors
    /// scaled to a mean of 1 over the batch.
    pub fn apply(&mut self, b: &mut Batch) {
        if b.len == 0 {
            return;
        }
        let dim = b.obs.len() / b.len;
        let mut factors = std::mem::take(&mut self.factors);
        factors.clear();
        factors.extend(b.obs.chunks_exact(dim).map(|row| self.factor(self.layout.nearest_clearance(row))));
        let mean = factors.iter().sum::<f64>() / b.len as f64;
        if b.weights.is_empty() {
            b.weights.resize(b.len, 1.0);
        }
        for (w, f) in b.weights.iter_mut().zip(&factors) {
            *w = (*w as f64 * f / mean) as f32;
        }
        self.factors = factors;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crl_shared::config::{CollisionMode, ObservationPreset};

    /// Rows at contact, half the radius out, and far away, with and without prior weights: the
    /// far row's factor is 1, contact's `1 + gain`, half-way's `1 + gain / 2`, all scaled to a
    /// mean of 1 and multiplied into the weights already there.
    #[test]
    fn rows_near_an_obstacle_weigh_more_and_the_batch_keeps_a_mean_of_one() {
        let env = EnvConfig { observation: ObservationPreset::Body, collision: CollisionMode::Body, ..EnvConfig::default() };
        let layout = ObservationLayout::new(&env, 2);
        let dim = layout.dim();
        let clearance_field = |i: usize| 4 + 2 * 3 + 6 * 2 + 4 * i + 2;
        let row = |c: [f64; 2]| {
            let mut obs = vec![0.3f32; dim];
            for (i, c) in c.iter().enumerate() {
                obs[clearance_field(i)] = (c / layout.length_scale) as f32;
            }
            obs
        };
        let (gain, radius) = (3.0, 0.02);
        // Nearest clearances: 0 (contact, the second obstacle), 0.01 and 0.5.
        let obs: Vec<f32> = [row([0.2, -0.001]), row([0.01, 0.3]), row([0.5, 0.6])].concat();
        let mut w = ProximityWeights::new(&env, dim, gain, radius).unwrap().unwrap();
        let want = [1.0 + gain, 1.0 + gain / 2.0, 1.0];
        let mean = want.iter().sum::<f64>() / 3.0;
        for prior in [vec![], vec![0.5f32, 1.0, 2.0]] {
            let mut b = Batch { len: 3, obs: obs.clone(), weights: prior.clone(), ..Batch::default() };
            w.apply(&mut b);
            for i in 0..3 {
                let p = prior.get(i).copied().unwrap_or(1.0) as f64;
                assert!((b.weights[i] as f64 - p * want[i] / mean).abs() < 1e-4, "row {i}: {:?}", b.weights);
            }
        }
        assert!(ProximityWeights::new(&env, dim, 0.0, radius).unwrap().is_none(), "gain 0 weighs nothing");
        let err = ProximityWeights::new(&env, 3, gain, radius).unwrap_err().to_string();
        assert!(err.contains("3 entries"), "{err}");
    }
}
