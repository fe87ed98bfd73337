//! Episode seeds. Evaluation episodes use the seeds a user names (`S, S+1, ...`, all below
//! 2^63); training episodes use mixed seeds with the top bit set, so the two sets are disjoint by
//! construction, not by luck.

/// The position of a ChaCha8 stream, so a checkpoint can resume it exactly.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RngState {
    /// The 32-byte key.
    pub seed: [u8; 32],
    /// Stream id.
    pub stream: u64,
    /// Word position, as a decimal string (a u128).
    pub word_pos: String,
}

impl RngState {
    /// The state of `rng`.
    pub fn of(rng: &rand_chacha::ChaCha8Rng) -> Self {
        Self { seed: rng.get_seed(), stream: rng.get_stream(), word_pos: rng.get_word_pos().to_string() }
    }

    /// A generator at exactly this state.
    pub fn restore(&self) -> Result<rand_chacha::ChaCha8Rng, String> {
        use rand::SeedableRng;
        let pos: u128 = self.word_pos.parse().map_err(|e| format!("rng word position {:?}: {e}", self.word_pos))?;
        let mut rng = rand_chacha::ChaCha8Rng::from_seed(self.seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(pos);
        Ok(rng)
    }
}

/// Set in every training episode seed and in no evaluation seed.
pub const TRAINING_SEED_BIT: u64 = 1 << 63;

/// SplitMix64's finaliser: a bijective mix of 64 bits.
pub fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Seed of the `index`-th training episode of environment stream `stream` in run `run_seed`.
pub fn training_episode_seed(run_seed: u64, stream: u64, index: u64) -> u64 {
    mix(mix(run_seed ^ mix(stream)) ^ index) | TRAINING_SEED_BIT
}

/// The evaluation seeds `first .. first + count`, or an error if they reach the training range.
pub fn evaluation_seeds(first: u64, count: u64) -> Result<std::ops::Range<u64>, String> {
    match first.checked_add(count) {
        Some(end) if end <= TRAINING_SEED_BIT => Ok(first..end),
        _ => Err(format!("evaluation seeds {first}..{first}+{count} must stay below 2^63, where training seeds live")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn training_seeds_never_collide_with_evaluation_seeds() {
        for i in 0..1000 {
            assert!(training_episode_seed(0, 0, i) >= TRAINING_SEED_BIT);
        }
        assert!(evaluation_seeds(u64::MAX - 5, 3).is_err());
        assert_eq!(evaluation_seeds(10, 3).unwrap(), 10..13);
    }

    #[test]
    fn an_rng_state_resumes_the_stream_exactly() {
        use rand::{Rng, SeedableRng};
        let mut a = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let _: Vec<u32> = (0..13).map(|_| a.random()).collect();
        let mut b = RngState::of(&a).restore().unwrap();
        let (x, y): (Vec<u64>, Vec<u64>) = ((0..20).map(|_| a.random()).collect(), (0..20).map(|_| b.random()).collect());
        assert_eq!(x, y);
    }

    #[test]
    fn streams_and_runs_give_different_seeds() {
        assert_ne!(training_episode_seed(1, 0, 0), training_episode_seed(2, 0, 0));
        assert_ne!(training_episode_seed(1, 0, 0), training_episode_seed(1, 1, 0));
        assert_ne!(training_episode_seed(1, 0, 0), training_episode_seed(1, 0, 1));
    }
}
