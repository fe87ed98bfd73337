//! Samples-per-insert rate limiting (Reverb's `SampleToInsertRatio`, counted in updates per
//! inserted transition): workers may insert only while they are at most `tolerance` transitions
//! ahead of what the updates so far have consumed, and the learner may update only while it is
//! at most `tolerance` transitions' worth of updates ahead of the inserts. Before the learner is
//! warm (replay below `min_replay`, or demonstrations still arriving) inserts are not limited.
//! Credits granted but not yet used count as inserted, so memory stays bounded whatever the
//! worker count: at most `tolerance` + one grant per worker are ever in flight.

/// The limiter's counters and band.
#[derive(Debug, Clone)]
pub struct RateLimiter {
    /// Updates per inserted transition (`schedule.updates_per_env_step`; 0: never update).
    updates_per_insert: f64,
    /// Width of the band in transitions.
    tolerance: f64,
    warm: bool,
    /// Transitions received since the learner became warm.
    counted: u64,
    /// Rows granted and not yet received.
    outstanding: u64,
    updates: u64,
}

impl RateLimiter {
    /// A limiter for this replay ratio and band.
    pub fn new(updates_per_insert: f64, tolerance: u64) -> Self {
        Self { updates_per_insert, tolerance: tolerance as f64, warm: false, counted: 0, outstanding: 0, updates: 0 }
    }

    /// The learner is warm from now on: inserts start to count against updates.
    pub fn set_warm(&mut self) {
        self.warm = true;
    }

    /// Whether the learner is warm.
    pub fn is_warm(&self) -> bool {
        self.warm
    }

    /// Grants `rows` more inserts when the band allows; the caller then sends them as credits.
    pub fn try_grant(&mut self, rows: u64) -> bool {
        let allowed = !self.warm
            || self.updates_per_insert <= 0.0
            || ((self.counted + self.outstanding + rows) as f64) <= self.updates as f64 / self.updates_per_insert + self.tolerance;
        if allowed {
            self.outstanding += rows;
        }
        allowed
    }

    /// `rows` transitions arrived (granted earlier, or not: a worker that overdraws is still
    /// counted, never trusted).
    pub fn received(&mut self, rows: u64) {
        self.outstanding = self.outstanding.saturating_sub(rows);
        if self.warm {
            self.counted += rows;
        }
    }

    /// Grants to a worker that went away are returned.
    pub fn revoke(&mut self, rows: u64) {
        self.outstanding = self.outstanding.saturating_sub(rows);
    }

    /// Whether one more update keeps the learner inside the band.
    pub fn may_update(&self) -> bool {
        self.warm
            && self.updates_per_insert > 0.0
            && (self.updates as f64) < (self.counted as f64 + self.tolerance) * self.updates_per_insert
    }

    /// One update ran.
    pub fn updated(&mut self) {
        self.updates += 1;
    }

    /// Rows granted and not yet received.
    pub fn outstanding(&self) -> u64 {
        self.outstanding
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inserts_are_free_until_warm_then_held_to_the_ratio() {
        let mut rl = RateLimiter::new(1.0, 100);
        for _ in 0..50 {
            assert!(rl.try_grant(64), "cold: inserts are not limited");
            rl.received(64);
        }
        rl.set_warm();
        // Warm, no updates yet: at most `tolerance` rows may be outstanding or counted.
        assert!(rl.try_grant(64));
        assert!(!rl.try_grant(64), "64 + 64 > 100 with no updates");
        rl.received(64);
        assert!(!rl.try_grant(64));
        // Updates are allowed up to (counted + tolerance) * ratio.
        let mut n = 0;
        while rl.may_update() {
            rl.updated();
            n += 1;
        }
        assert_eq!(n, 164);
        assert!(rl.try_grant(64), "updates made room for more inserts");
    }

    #[test]
    fn the_ratio_holds_over_a_long_run_whatever_the_interleaving() {
        let (ratio, tol) = (0.5, 256u64);
        let mut rl = RateLimiter::new(ratio, tol);
        rl.set_warm();
        let mut inserted = 0u64;
        let mut updates = 0u64;
        for step in 0..10_000u64 {
            // Two eager workers and a learner that runs in bursts.
            for _ in 0..2 {
                if rl.try_grant(8) {
                    rl.received(8);
                    inserted += 8;
                }
            }
            if step % 3 == 0 {
                while rl.may_update() {
                    rl.updated();
                    updates += 1;
                }
            }
            let drift = inserted as f64 - updates as f64 / ratio;
            assert!(drift.abs() <= tol as f64 + 16.0, "step {step}: inserts {inserted}, updates {updates}");
        }
        assert!(updates > 1000);
    }

    #[test]
    fn a_zero_ratio_never_updates_and_never_blocks() {
        let mut rl = RateLimiter::new(0.0, 10);
        rl.set_warm();
        assert!(!rl.may_update());
        for _ in 0..100 {
            assert!(rl.try_grant(1000));
        }
    }

    #[test]
    fn revoked_grants_free_their_room() {
        let mut rl = RateLimiter::new(1.0, 100);
        rl.set_warm();
        assert!(rl.try_grant(100));
        assert!(!rl.try_grant(1));
        rl.revoke(100);
        assert_eq!(rl.outstanding(), 0);
        assert!(rl.try_grant(100));
    }
}
