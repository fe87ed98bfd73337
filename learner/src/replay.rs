//! The replay buffer: a flat ring buffer, struct of arrays, sampled with replacement into one
//! contiguous buffer per field: uniformly, or in proportion to per-slot priorities
//! ([`crate::priority`]) when made [`ReplayBuffer::with_priorities`].
//!
//! Capacity is fixed at construction; once full, each insert overwrites the oldest transition
//! (cursor = inserts mod capacity). Memory is `capacity * (2 obs_dim + act_dim + 2) * 4` bytes,
//! allocated up front.

use rand::Rng;

use crate::priority::Priorities;

/// One transition as slices, for inserting.
#[derive(Debug, Clone, Copy)]
pub struct Transition<'a> {
    /// Observation the action was chosen on, `obs_dim` long.
    pub obs: &'a [f32],
    /// The action taken (after noise and clipping), `act_dim` long.
    pub action: &'a [f32],
    /// Reward received.
    pub reward: f32,
    /// Successor observation, `obs_dim` long.
    pub next_obs: &'a [f32],
    /// What multiplies the successor's value in the target: `gamma^k` for a `k`-step
    /// transition, 0 when the successor is terminal (success or collision). A truncation by the
    /// step cap is not terminal and keeps `gamma^k`.
    pub discount: f32,
}

/// A sampled batch, row-major `(batch, dim)` per field.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Batch {
    /// Rows in the batch.
    pub len: usize,
    /// `(len, obs_dim)`.
    pub obs: Vec<f32>,
    /// `(len, act_dim)`.
    pub actions: Vec<f32>,
    /// `(len,)`.
    pub rewards: Vec<f32>,
    /// `(len, obs_dim)`.
    pub next_obs: Vec<f32>,
    /// `(len,)`: the bootstrap discount (0 for terminal successors).
    pub discount: Vec<f32>,
    /// `(len,)`: the buffer slot each row came from (for priority updates).
    pub slots: Vec<usize>,
    /// `(len,)` importance-sampling weights of a prioritised sample; empty means every row
    /// weighs 1.
    pub weights: Vec<f32>,
}

/// Fixed-capacity FIFO replay of transitions.
#[derive(Debug, Clone)]
pub struct ReplayBuffer {
    capacity: usize,
    obs_dim: usize,
    act_dim: usize,
    obs: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    next_obs: Vec<f32>,
    discount: Vec<f32>,
    len: usize,
    inserts: u64,
    priorities: Option<Priorities>,
    /// Importance-sampling exponent of prioritised samples (annealed by the caller).
    beta: f64,
}

impl ReplayBuffer {
    /// An empty buffer. Panics only on a zero capacity or dimension, which validated
    /// configuration never passes.
    pub fn new(capacity: usize, obs_dim: usize, act_dim: usize) -> Self {
        assert!(capacity > 0 && obs_dim > 0 && act_dim > 0, "replay dimensions must be positive");
        Self {
            capacity,
            obs_dim,
            act_dim,
            obs: vec![0.0; capacity * obs_dim],
            actions: vec![0.0; capacity * act_dim],
            rewards: vec![0.0; capacity],
            next_obs: vec![0.0; capacity * obs_dim],
            discount: vec![0.0; capacity],
            len: 0,
            inserts: 0,
            priorities: None,
            beta: 0.0,
        }
    }

    /// The same buffer sampled in proportion to priorities `(|error| + epsilon)^alpha`.
    pub fn with_priorities(mut self, alpha: f64, epsilon: f64) -> Self {
        self.priorities = Some(Priorities::new(self.capacity, alpha, epsilon));
        self
    }

    /// Sets the importance-sampling exponent of prioritised samples (no effect when uniform).
    pub fn set_beta(&mut self, beta: f64) {
        self.beta = beta;
    }

    /// The priority of `slot` (`None` when sampled uniformly).
    pub fn priority(&self, slot: usize) -> Option<f32> {
        self.priorities.as_ref().map(|p| p.get(slot))
    }

    /// Sampled in proportion to priorities.
    pub fn is_prioritized(&self) -> bool {
        self.priorities.is_some()
    }

    /// New priorities for the rows of `batch` from the errors an update measured on them (no
    /// effect when uniform).
    pub fn update_priorities(&mut self, batch: &Batch, errors: &[f32]) {
        if let Some(p) = self.priorities.as_mut() {
            p.update(&batch.slots, errors);
        }
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.len
    }
    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Most transitions it holds.
    pub fn capacity(&self) -> usize {
        self.capacity
    }
    /// Transitions ever inserted.
    pub fn inserts(&self) -> u64 {
        self.inserts
    }
    /// Observation length.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    /// Action length.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// Inserts one transition, overwriting the oldest when full. The slices must have the
    /// buffer's dimensions (checked by the callers that take outside input).
    pub fn push(&mut self, t: Transition<'_>) {
        debug_assert_eq!(t.obs.len(), self.obs_dim);
        debug_assert_eq!(t.action.len(), self.act_dim);
        let i = (self.inserts % self.capacity as u64) as usize;
        let (d, a) = (self.obs_dim, self.act_dim);
        self.obs[i * d..(i + 1) * d].copy_from_slice(t.obs);
        self.next_obs[i * d..(i + 1) * d].copy_from_slice(t.next_obs);
        self.actions[i * a..(i + 1) * a].copy_from_slice(t.action);
        self.rewards[i] = t.reward;
        self.discount[i] = t.discount;
        if let Some(p) = self.priorities.as_mut() {
            p.on_insert(i);
        }
        self.inserts += 1;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// The filled part as `(name, shape, values)` tensors plus the insert count, for a checkpoint.
    pub fn snapshot(&self) -> (Vec<crl_shared::export::NamedTensor>, u64) {
        let (n, d, a) = (self.len, self.obs_dim, self.act_dim);
        let t = |name: &str, shape: Vec<usize>, v: &[f32]| (format!("replay.{name}"), shape, v.to_vec());
        let mut tensors = vec![
            t("obs", vec![n, d], &self.obs[..n * d]),
            t("actions", vec![n, a], &self.actions[..n * a]),
            t("rewards", vec![n], &self.rewards[..n]),
            t("next_obs", vec![n, d], &self.next_obs[..n * d]),
            t("discount", vec![n], &self.discount[..n]),
        ];
        if let Some(p) = &self.priorities {
            let (leaves, max) = p.snapshot(n);
            tensors.push(t("priority", vec![n], &leaves));
            tensors.push(t("max_priority", vec![1], &[max]));
        }
        (tensors, self.inserts)
    }

    /// Refills from a snapshot; `get` looks a tensor up by name. Shapes must fit this buffer.
    pub fn restore(&mut self, inserts: u64, get: impl Fn(&str) -> Option<(Vec<usize>, Vec<f32>)>) -> Result<(), String> {
        let n = (inserts.min(self.capacity as u64)) as usize;
        let (d, a) = (self.obs_dim, self.act_dim);
        let fields: [(&str, usize); 5] = [("obs", d), ("actions", a), ("rewards", 1), ("next_obs", d), ("discount", 1)];
        let mut loaded = Vec::new();
        for (name, width) in fields {
            let (shape, values) = get(&format!("replay.{name}")).ok_or_else(|| format!("replay tensor `replay.{name}` is missing"))?;
            if values.len() != n * width || shape.first().copied().unwrap_or(0) != n {
                return Err(format!("replay tensor `replay.{name}` has shape {shape:?}, expected {n} rows of {width}"));
            }
            loaded.push(values);
        }
        self.obs[..n * d].copy_from_slice(&loaded[0]);
        self.actions[..n * a].copy_from_slice(&loaded[1]);
        self.rewards[..n].copy_from_slice(&loaded[2]);
        self.next_obs[..n * d].copy_from_slice(&loaded[3]);
        self.discount[..n].copy_from_slice(&loaded[4]);
        if let Some(p) = self.priorities.as_mut() {
            let missing = || "replay tensor `replay.priority` is missing (the run samples by priority)".to_string();
            let (_, leaves) = get("replay.priority").ok_or_else(missing)?;
            let (_, max) = get("replay.max_priority").ok_or_else(missing)?;
            if leaves.len() != n || max.len() != 1 {
                return Err(format!("replay priorities: {} values for {n} rows", leaves.len()));
            }
            p.restore(&leaves, max[0]).map_err(|e| format!("replay priorities: {e}"))?;
        }
        self.len = n;
        self.inserts = inserts;
        Ok(())
    }

    /// Fills `out` with `batch` transitions drawn with replacement, uniformly or by priority (with
    /// their importance-sampling weights). Does nothing on an empty buffer.
    pub fn sample(&self, rng: &mut impl Rng, batch: usize, out: &mut Batch) {
        let (d, a) = (self.obs_dim, self.act_dim);
        out.len = batch;
        out.obs.resize(batch * d, 0.0);
        out.next_obs.resize(batch * d, 0.0);
        out.actions.resize(batch * a, 0.0);
        out.rewards.resize(batch, 0.0);
        out.discount.resize(batch, 0.0);
        out.weights.clear();
        out.slots.clear();
        if self.len == 0 {
            return;
        }
        match &self.priorities {
            Some(p) => p.sample(rng, batch, self.len, self.beta, &mut out.slots, &mut out.weights),
            None => out.slots.extend((0..batch).map(|_| rng.random_range(0..self.len))),
        }
        for (row, &i) in out.slots.iter().enumerate() {
            out.obs[row * d..(row + 1) * d].copy_from_slice(&self.obs[i * d..(i + 1) * d]);
            out.next_obs[row * d..(row + 1) * d].copy_from_slice(&self.next_obs[i * d..(i + 1) * d]);
            out.actions[row * a..(row + 1) * a].copy_from_slice(&self.actions[i * a..(i + 1) * a]);
            out.rewards[row] = self.rewards[i];
            out.discount[row] = self.discount[i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn push_marked(r: &mut ReplayBuffer, mark: f32) {
        r.push(Transition {
            obs: &[mark, mark],
            action: &[mark],
            reward: mark,
            next_obs: &[mark + 0.5, mark + 0.5],
            discount: if (mark as u32).is_multiple_of(2) { 0.0 } else { 0.99 },
        });
    }

    #[test]
    fn wraps_around_and_keeps_only_the_newest_capacity_transitions() {
        let mut r = ReplayBuffer::new(4, 2, 1);
        for i in 0..10 {
            push_marked(&mut r, i as f32);
        }
        assert_eq!((r.len(), r.inserts()), (4, 10));
        let mut held: Vec<f32> = r.rewards.clone();
        held.sort_by(f32::total_cmp);
        assert_eq!(held, vec![6.0, 7.0, 8.0, 9.0]);
    }

    #[test]
    fn samples_stay_inside_the_filled_part_and_keep_fields_aligned() {
        let mut r = ReplayBuffer::new(100, 2, 1);
        for i in 0..7 {
            push_marked(&mut r, i as f32);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut b = Batch::default();
        r.sample(&mut rng, 256, &mut b);
        assert_eq!(b.obs.len(), 512);
        for row in 0..256 {
            let m = b.rewards[row];
            assert!((0.0..7.0).contains(&m), "sampled an unfilled slot: {m}");
            assert_eq!(b.obs[2 * row], m);
            assert_eq!(b.next_obs[2 * row + 1], m + 0.5);
            assert_eq!(b.actions[row], m);
            assert_eq!(b.discount[row], if (m as u32).is_multiple_of(2) { 0.0 } else { 0.99 });
        }
        let distinct: std::collections::BTreeSet<u32> = b.rewards.iter().map(|v| *v as u32).collect();
        assert_eq!(distinct.len(), 7, "every filled slot gets sampled");
    }

    #[test]
    fn a_prioritised_buffer_samples_high_error_rows_more_and_restores_exactly() {
        let mut r = ReplayBuffer::new(8, 2, 1).with_priorities(1.0, 0.0);
        r.set_beta(0.5);
        for i in 0..6 {
            push_marked(&mut r, i as f32);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut b = Batch::default();
        r.sample(&mut rng, 6, &mut b);
        // Every slot starts at the same priority; row 4 (reward 4) gets a 9x larger error.
        let errors: Vec<f32> = b.rewards.iter().map(|&m| if m == 4.0 { 9.0 } else { 1.0 }).collect();
        r.update_priorities(&b, &errors);
        let mut fours = 0;
        for _ in 0..100 {
            r.sample(&mut rng, 10, &mut b);
            fours += b.rewards.iter().filter(|&&m| m == 4.0).count();
            for (row, &slot) in b.slots.iter().enumerate() {
                assert_eq!(b.rewards[row], slot as f32, "rows keep their slot's fields");
                let w = if slot == 4 { (6.0 * 9.0f64 / 14.0).powf(-0.5) } else { (6.0 / 14.0f64).powf(-0.5) };
                let rarest = (6.0 / 14.0f64).powf(-0.5);
                assert!((b.weights[row] as f64 - w / rarest).abs() < 1e-6);
            }
        }
        // Slot 4 holds 9 of the 14 units of priority.
        assert!((fours as f64 / 1000.0 - 9.0 / 14.0).abs() < 0.03, "{fours} of 1000");

        let (tensors, inserts) = r.snapshot();
        let mut copy = ReplayBuffer::new(8, 2, 1).with_priorities(1.0, 0.0);
        copy.set_beta(0.5);
        copy.restore(inserts, |name| tensors.iter().find(|t| t.0 == name).map(|t| (t.1.clone(), t.2.clone()))).unwrap();
        let (mut x, mut y) = (Batch::default(), Batch::default());
        r.sample(&mut ChaCha8Rng::seed_from_u64(5), 32, &mut x);
        copy.sample(&mut ChaCha8Rng::seed_from_u64(5), 32, &mut y);
        assert_eq!(x, y);
        let mut uniform = ReplayBuffer::new(8, 2, 1);
        let without: Vec<_> = tensors.into_iter().filter(|t| !t.0.contains("priority")).collect();
        uniform.restore(inserts, |name| without.iter().find(|t| t.0 == name).map(|t| (t.1.clone(), t.2.clone()))).unwrap();
        assert!(copy
            .restore(inserts, |name| without.iter().find(|t| t.0 == name).map(|t| (t.1.clone(), t.2.clone())))
            .unwrap_err()
            .contains("priority"));
    }
}
