//! Prioritised replay (Schaul et al. 2016, proportional variant): a sum tree over per-slot
//! priorities, stratified sampling in proportion to them, and importance-sampling weights.
//!
//! A slot's priority is `(|error| + epsilon)^alpha`; a new transition gets the largest priority
//! seen so far, so it is sampled at least once soon. The leaves are f32 and every inner node is
//! recomputed as `left + right` (never updated by deltas), so the tree is a pure function of the
//! leaves: a checkpoint that stores the leaves restores bit-identical sampling.

use rand::Rng;

/// A complete binary tree of sums over `capacity` leaves.
#[derive(Debug, Clone)]
pub struct SumTree {
    /// Leaves in use (the rest are zero).
    capacity: usize,
    /// Leaf count rounded up to a power of two.
    width: usize,
    /// Inner nodes `1..width` (root at 1); index 0 unused.
    inner: Vec<f64>,
    leaves: Vec<f32>,
}

impl SumTree {
    /// All-zero tree over `capacity` leaves.
    pub fn new(capacity: usize) -> Self {
        let width = capacity.max(1).next_power_of_two();
        Self { capacity, width, inner: vec![0.0; width], leaves: vec![0.0; width] }
    }

    /// Sum of all leaves.
    pub fn total(&self) -> f64 {
        if self.width == 1 {
            self.leaves[0] as f64
        } else {
            self.inner[1]
        }
    }

    /// Leaf `i`.
    pub fn get(&self, i: usize) -> f32 {
        self.leaves[i]
    }

    /// The first `n` leaves.
    pub fn leaves(&self, n: usize) -> &[f32] {
        &self.leaves[..n]
    }

    fn node(&self, k: usize) -> f64 {
        if k >= self.width {
            self.leaves[k - self.width] as f64
        } else {
            self.inner[k]
        }
    }

    /// Sets leaf `i` (below the capacity) to `p >= 0` and recomputes its ancestors.
    pub fn set(&mut self, i: usize, p: f32) {
        debug_assert!(i < self.capacity && p >= 0.0);
        self.leaves[i] = p;
        let mut k = (i + self.width) / 2;
        while k >= 1 {
            self.inner[k] = self.node(2 * k) + self.node(2 * k + 1);
            k /= 2;
        }
    }

    /// The leaf where the running sum of leaves first exceeds `mass` (`0 <= mass < total`). A
    /// subtree whose sum is zero is never entered, so a zero leaf is never returned while any
    /// leaf is positive, whatever the rounding.
    pub fn find(&self, mut mass: f64) -> usize {
        let mut k = 1;
        while k < self.width {
            let (left, right) = (self.node(2 * k), self.node(2 * k + 1));
            if mass < left || right <= 0.0 {
                k *= 2;
            } else {
                mass -= left;
                k = 2 * k + 1;
            }
        }
        k - self.width
    }
}

/// The priorities of one buffer's slots and the sampling rule over them.
#[derive(Debug, Clone)]
pub struct Priorities {
    tree: SumTree,
    alpha: f64,
    epsilon: f64,
    /// Largest priority set so far: what a new slot starts with.
    max: f32,
}

impl Priorities {
    /// Priorities for `capacity` slots, all unset.
    pub fn new(capacity: usize, alpha: f64, epsilon: f64) -> Self {
        Self { tree: SumTree::new(capacity), alpha, epsilon, max: 1.0 }
    }

    /// A new transition went into `slot`: it gets the largest priority so far.
    pub fn on_insert(&mut self, slot: usize) {
        self.tree.set(slot, self.max);
    }

    /// The priority of `slot`.
    pub fn get(&self, slot: usize) -> f32 {
        self.tree.get(slot)
    }

    /// New priorities from the errors the update measured on the rows sampled from `slots`.
    /// A non-finite error leaves its slot's priority as it was.
    pub fn update(&mut self, slots: &[usize], errors: &[f32]) {
        for (&slot, &e) in slots.iter().zip(errors) {
            if !e.is_finite() {
                continue;
            }
            let p = ((e.abs() as f64 + self.epsilon).powf(self.alpha)) as f32;
            self.tree.set(slot, p);
            self.max = self.max.max(p);
        }
    }

    /// Draws `n` slots among the first `len`, one from each of `n` equal slices of the total
    /// priority (stratified), into `slots`, and their importance-sampling weights
    /// `(len P(i))^-beta`, divided by the batch's largest, into `weights`.
    pub fn sample(&self, rng: &mut impl Rng, n: usize, len: usize, beta: f64, slots: &mut Vec<usize>, weights: &mut Vec<f32>) {
        slots.clear();
        weights.clear();
        let total = self.tree.total();
        if len == 0 || total <= 0.0 {
            return;
        }
        let segment = total / n as f64;
        for j in 0..n {
            let mass = ((j as f64 + rng.random::<f64>()) * segment).min(total * (1.0 - 1e-12));
            let slot = self.tree.find(mass);
            debug_assert!(slot < len, "only filled slots have priority");
            slots.push(slot.min(len - 1));
        }
        let raw: Vec<f64> = slots.iter().map(|&i| (len as f64 * self.tree.get(i) as f64 / total).powf(-beta)).collect();
        let largest = raw.iter().cloned().fold(f64::MIN_POSITIVE, f64::max);
        weights.extend(raw.iter().map(|w| (w / largest) as f32));
    }

    /// The leaves of the first `len` slots and the running maximum, for a checkpoint.
    pub fn snapshot(&self, len: usize) -> (Vec<f32>, f32) {
        (self.tree.leaves(len).to_vec(), self.max)
    }

    /// Restores what [`Self::snapshot`] gave.
    pub fn restore(&mut self, leaves: &[f32], max: f32) -> Result<(), String> {
        if leaves.len() > self.tree.capacity {
            return Err(format!("{} priorities for {} slots", leaves.len(), self.tree.capacity));
        }
        // Live priorities are at least epsilon^alpha > 0; a zero one never comes from training.
        if let Some(bad) = leaves.iter().chain([&max]).find(|p| !(p.is_finite() && **p > 0.0)) {
            return Err(format!("priority {bad} is not a finite positive number"));
        }
        self.tree = SumTree::new(self.tree.capacity);
        for (i, &p) in leaves.iter().enumerate() {
            self.tree.set(i, p);
        }
        self.max = max;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn the_tree_sums_its_leaves_and_finds_by_running_sum() {
        let mut t = SumTree::new(5);
        for (i, p) in [1.0, 0.0, 2.0, 3.0, 4.0].into_iter().enumerate() {
            t.set(i, p);
        }
        assert_eq!(t.total(), 10.0);
        // Running sums 1, 1, 3, 6, 10: leaf 1 (zero) is never found.
        assert_eq!([0.0, 0.99, 1.0, 2.5, 3.0, 5.99, 6.0, 9.99].map(|m| t.find(m)), [0, 0, 2, 2, 3, 3, 4, 4]);
        t.set(4, 0.5);
        assert_eq!(t.total(), 6.5);
        assert_eq!(t.find(6.4), 4);
        let one = {
            let mut t = SumTree::new(1);
            t.set(0, 2.0);
            t
        };
        assert_eq!((one.total(), one.find(1.9)), (2.0, 0));
    }

    #[test]
    fn samples_follow_the_priorities_and_skip_zero_ones() {
        let mut p = Priorities::new(8, 1.0, 0.0);
        for slot in 0..6 {
            p.on_insert(slot);
        }
        // Priorities 1, 2, 3, 0, 4, 0 (slots 6, 7 never filled).
        p.update(&[0, 1, 2, 3, 4, 5], &[1.0, 2.0, 3.0, 0.0, 4.0, 0.0]);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (mut slots, mut weights) = (Vec::new(), Vec::new());
        let mut counts = [0usize; 8];
        for _ in 0..2000 {
            p.sample(&mut rng, 10, 6, 0.5, &mut slots, &mut weights);
            for &s in &slots {
                counts[s] += 1;
            }
        }
        assert_eq!((counts[3], counts[5], counts[6], counts[7]), (0, 0, 0, 0), "{counts:?}");
        for (slot, share) in [(0, 0.1), (1, 0.2), (2, 0.3), (4, 0.4)] {
            let seen = counts[slot] as f64 / 20_000.0;
            assert!((seen - share).abs() < 0.01, "slot {slot}: {seen} of the samples, expected {share}");
        }
    }

    #[test]
    fn weights_undo_the_sampling_bias_and_the_largest_is_one() {
        let mut p = Priorities::new(4, 1.0, 0.0);
        for slot in 0..4 {
            p.on_insert(slot);
        }
        p.update(&[0, 1, 2, 3], &[1.0, 1.0, 1.0, 4.0]);
        let (mut slots, mut weights) = (Vec::new(), Vec::new());
        p.sample(&mut ChaCha8Rng::seed_from_u64(0), 7, 4, 1.0, &mut slots, &mut weights);
        // P = 1/7 for slots 0-2 and 4/7 for slot 3: with beta 1 the weight is 1 / (4 P), scaled
        // so the rarest slot's is 1.
        for (s, w) in slots.iter().zip(&weights) {
            let expected = if *s == 3 { 0.25 } else { 1.0 };
            assert!((w - expected).abs() < 1e-6, "slot {s}: weight {w}");
        }
        assert!(slots.contains(&3) && slots.iter().any(|&s| s != 3));
    }

    #[test]
    fn new_slots_get_the_largest_priority_and_bad_errors_are_ignored() {
        let mut p = Priorities::new(4, 0.5, 0.01);
        p.on_insert(0);
        p.update(&[0], &[8.99]);
        assert!((p.get(0) - 3.0).abs() < 1e-6);
        p.on_insert(1);
        assert_eq!(p.get(1), p.get(0));
        p.update(&[1], &[f32::NAN]);
        assert_eq!(p.get(1), p.get(0), "a NaN error keeps the old priority");
        let (leaves, max) = p.snapshot(2);
        let mut q = Priorities::new(4, 0.5, 0.01);
        q.restore(&leaves, max).unwrap();
        assert_eq!((q.tree.total(), q.max), (p.tree.total(), p.max));
        assert!(q.restore(&[1.0, -1.0], 1.0).unwrap_err().contains("-1"));
        assert!(q.restore(&[1.0; 5], 1.0).unwrap_err().contains("5 priorities"));
    }
}
