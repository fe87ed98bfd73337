//! The fused DDPG update: the same update as [`Ddpg::update`], computed with hand-written forward
//! and backward passes over the networks' candle CPU storage.
//!
//! Why: candle's generic path allocates a tensor per operation, computes weight gradients of the
//! critic during the actor step only to throw them away, and runs the transposed matrix products
//! through generic strided code. Here every product is one call of `gemm` (the kernel candle
//! itself uses) on the parameters in place, the activations live in reused buffers, and the
//! actor step backpropagates through the critic to its action input only.
//!
//! Per layer with `Z = H W^T + b`, `H' = act(Z)`: the backward pass computes
//! `dZ = dH' * act'(H')`, `dW = dZ^T H`, `db = colsum(dZ)` and `dH = dZ W`.
//! `tests::fused_update_matches_the_candle_autograd_update` pins it to the plain path.

use candle_core::{bail, CpuStorage, Result, Storage, StorageRef, Var};
use crl_shared::network::{Activation, Mlp, OutputActivation};

use crate::ddpg::{BcLoss, Ddpg, UpdateStats};
use crate::label_loss::{label_regression, Regression};
use crate::optim::Adam;
use crate::replay::Batch;
use crate::sgemm::{Matmul as Mm, Operand, Product};

/// Sets flush-to-zero and denormals-are-zero for this thread's SSE/AVX arithmetic.
///
/// Late in training many gradients and Adam second moments fall below f32's normal range
/// (about 1e-38); arithmetic on such denormal numbers takes a slow microcode path, which made
/// the Adam pass 20x slower (76% of a profiled run). Treating them as zero is what the common
/// frameworks offer (`torch.set_flush_denormal`) and changes results only below 1e-38.
pub fn flush_denormals() {
    #[cfg(target_arch = "x86_64")]
    {
        let mut csr: u32 = 0;
        // SAFETY: stmxcsr/ldmxcsr read and write only the MXCSR control register through a
        // valid pointer to a local; setting FTZ (bit 15) and DAZ (bit 6) is always allowed.
        unsafe {
            std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack));
            csr |= (1 << 15) | (1 << 6);
            std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack));
        }
    }
}

/// Read access to a network's parameters for the duration of a pass.
struct Params<'a> {
    guards: Vec<StorageRef<'a>>,
    offsets: Vec<(usize, usize)>,
}

impl<'a> Params<'a> {
    fn lock(vars: &'a [Var]) -> Result<Self> {
        let mut guards = Vec::with_capacity(vars.len());
        let mut offsets = Vec::with_capacity(vars.len());
        for v in vars {
            let (g, l) = v.storage_and_layout();
            let Some(range) = l.contiguous_offsets() else { bail!("fused update: parameter is not contiguous") };
            if !matches!(&*g, Storage::Cpu(CpuStorage::F32(_))) {
                bail!("fused update: parameters must be f32 on the CPU");
            }
            offsets.push(range);
            guards.push(g);
        }
        Ok(Self { guards, offsets })
    }

    fn get(&self, i: usize) -> &[f32] {
        match &*self.guards[i] {
            Storage::Cpu(CpuStorage::F32(v)) => &v[self.offsets[i].0..self.offsets[i].1],
            _ => unreachable!("checked in lock"),
        }
    }
    fn weight(&self, layer: usize) -> &[f32] {
        self.get(2 * layer)
    }
    fn bias(&self, layer: usize) -> &[f32] {
        self.get(2 * layer + 1)
    }
}

/// Post-activation outputs of every layer of one forward pass, reused across updates.
#[derive(Default)]
struct Activations {
    layers: Vec<Vec<f32>>,
}

fn forward(net: &Mlp, p: &Params<'_>, x: &[f32], n: usize, acts: &mut Activations, mm: &mut Mm) {
    let dims = net.spec().layer_dims();
    acts.layers.resize_with(dims.len(), Vec::new);
    let last = dims.len() - 1;
    for (l, &(inp, out)) in dims.iter().enumerate() {
        let (before, rest) = acts.layers.split_at_mut(l);
        let h = &mut rest[0];
        h.resize(n * out, 0.0);
        let input = if l == 0 { x } else { &before[l - 1][..] };
        let bias = p.bias(l);
        for row in h.chunks_exact_mut(out) {
            row.copy_from_slice(bias);
        }
        mm.run(h, Operand::row_major(input, n, inp), Operand::row_major(p.weight(l), out, inp).t(), true);
        let act = if l < last {
            Some(net.spec().activation)
        } else {
            match net.spec().output {
                OutputActivation::Tanh => Some(Activation::Tanh),
                OutputActivation::Linear => None,
            }
        };
        match act {
            Some(Activation::Relu) => h.iter_mut().for_each(|v| *v = v.max(0.0)),
            Some(Activation::LeakyRelu) => h.iter_mut().for_each(|v| *v = if *v > 0.0 { *v } else { 0.01 * *v }),
            Some(Activation::Tanh) => h.iter_mut().for_each(|v| *v = v.tanh()),
            None => {}
        }
    }
}

/// Multiplies `d` by the activation's derivative, expressed through its output `h`.
fn activation_backward(act: Option<Activation>, h: &[f32], d: &mut [f32]) {
    // Selects written as unconditional stores: as `if h <= 0 { d = 0 }` the compiler kept a
    // branch and a scalar store per value, 15% of the fused update (perf, session 21).
    match act {
        Some(Activation::Relu) => d.iter_mut().zip(h).for_each(|(d, h)| *d = if *h <= 0.0 { 0.0 } else { *d }),
        Some(Activation::LeakyRelu) => d.iter_mut().zip(h).for_each(|(d, h)| *d = if *h <= 0.0 { *d * 0.01 } else { *d }),
        Some(Activation::Tanh) => d.iter_mut().zip(h).for_each(|(d, h)| *d *= 1.0 - h * h),
        None => {}
    }
}

/// Scratch for the backward pass.
#[derive(Default)]
struct BackwardScratch {
    d_cur: Vec<f32>,
    d_prev: Vec<f32>,
}

/// Backpropagates `d_out` (gradient of the loss w.r.t. the network's output) through `net`.
/// Writes parameter gradients into `grads` (weight, bias per layer) when given, and the gradient
/// w.r.t. the input into `d_input` when given; skips the work neither needs.
#[allow(clippy::too_many_arguments)]
fn backward(
    net: &Mlp,
    p: &Params<'_>,
    x: &[f32],
    n: usize,
    acts: &Activations,
    d_out: &[f32],
    mut grads: Option<&mut [Vec<f32>]>,
    d_input: Option<&mut Vec<f32>>,
    s: &mut BackwardScratch,
    mm: &mut Mm,
) {
    let dims = net.spec().layer_dims();
    let last = dims.len() - 1;
    s.d_cur.clear();
    s.d_cur.extend_from_slice(d_out);
    let out_act = match net.spec().output {
        OutputActivation::Tanh => Some(Activation::Tanh),
        OutputActivation::Linear => None,
    };
    activation_backward(out_act, &acts.layers[last], &mut s.d_cur);
    let mut d_input = d_input;
    for l in (0..dims.len()).rev() {
        let (inp, out) = dims[l];
        let input = if l == 0 { x } else { &acts.layers[l - 1][..] };
        let need_input_grad = l > 0 || d_input.is_some();
        if need_input_grad {
            s.d_prev.resize(n * inp, 0.0);
        }
        // The input's gradient `d W` and the weight's `d^T x` are independent products of equal
        // size: with a second thread each runs whole on one (`Matmul::run_pair`).
        let input_grad = need_input_grad.then(|| Product {
            dst: &mut s.d_prev[..],
            a: Operand::row_major(&s.d_cur, n, out),
            b: Operand::row_major(p.weight(l), out, inp),
            accumulate: false,
        });
        let mut bias_grad = None;
        let weight_grad = grads.as_deref_mut().map(|g| {
            let (gw, gb) = g.split_at_mut(2 * l + 1);
            let gw = &mut gw[2 * l];
            gw.resize(out * inp, 0.0);
            bias_grad = Some(&mut gb[0]);
            Product {
                dst: &mut gw[..],
                a: Operand::row_major(&s.d_cur, n, out).t(),
                b: Operand::row_major(input, n, inp),
                accumulate: false,
            }
        });
        match (input_grad, weight_grad) {
            (Some(here), Some(helper)) => mm.run_pair(here, helper),
            (Some(one), None) | (None, Some(one)) => mm.run(one.dst, one.a, one.b, one.accumulate),
            (None, None) => {}
        }
        if let Some(gb) = bias_grad {
            gb.clear();
            gb.resize(out, 0.0);
            for row in s.d_cur.chunks_exact(out) {
                gb.iter_mut().zip(row).for_each(|(b, d)| *b += d);
            }
        }
        if !need_input_grad {
            break;
        }
        if l > 0 {
            activation_backward(Some(net.spec().activation), &acts.layers[l - 1], &mut s.d_prev);
            std::mem::swap(&mut s.d_cur, &mut s.d_prev);
        } else if let Some(d) = d_input.as_deref_mut() {
            std::mem::swap(d, &mut s.d_prev);
        }
    }
}

/// Reused buffers of the fused update.
#[derive(Default)]
pub struct FusedScratch {
    sa: Vec<f32>,
    next_action: Vec<f32>,
    actor_acts: Activations,
    critic_acts: Activations,
    target_actor_acts: Activations,
    target_critic_acts: Activations,
    y: Vec<f32>,
    d_q: Vec<f32>,
    d_input: Vec<f32>,
    d_mu: Vec<f32>,
    critic_grads: Vec<Vec<f32>>,
    actor_grads: Vec<Vec<f32>>,
    bc_grads: Vec<Vec<f32>>,
    back: BackwardScratch,
    /// Per-row TD error `Q(s, a) - y` of the last critic step (the replay's priorities).
    pub(crate) td_errors: Vec<f32>,
    /// Per-row label error `|mu(s) - a|` of the last behaviour-cloning step.
    pub(crate) label_errors: Vec<f32>,
}

/// Eq. 20 for one critic: one Adam step on `mean w (Q(s, a) - y)^2` (gradient `2 w (Q - y) / n`;
/// `w` the row's importance-sampling weight, 1 when uniform), `s.sa` holding the batch's
/// `[s, a]` rows and `s.y` the targets. Returns the loss and the mean Q before the step; the rows'
/// TD errors stay in `s.td_errors`.
fn critic_step(critic: &Mlp, opt: &mut Adam, b: &Batch, s: &mut FusedScratch, mm: &mut Mm) -> Result<(f32, f32)> {
    let n = b.len;
    let out = {
        let c_vars = critic.vars();
        let c = Params::lock(&c_vars)?;
        forward(critic, &c, &s.sa, n, &mut s.critic_acts, mm);
        let q = s.critic_acts.layers.last().expect("layers");
        s.td_errors.clear();
        s.td_errors.extend(q.iter().zip(&s.y).map(|(q, y)| q - y));
        let loss = s.td_errors.iter().enumerate().map(|(i, e)| row_weight(b, i) * e * e).sum::<f32>() / n as f32;
        let q_mean = q.iter().sum::<f32>() / n as f32;
        s.d_q.clear();
        s.d_q.extend(s.td_errors.iter().enumerate().map(|(i, e)| 2.0 * row_weight(b, i) * e / n as f32));
        s.critic_grads.resize_with(c_vars.len(), Vec::new);
        backward(critic, &c, &s.sa, n, &s.critic_acts, &s.d_q, Some(&mut s.critic_grads), None, &mut s.back, mm);
        (loss, q_mean)
    };
    opt.step_with_grads(&s.critic_grads, mm.second_thread())?;
    Ok(out)
}

/// The weight of row `i`: its importance-sampling weight, or 1 for a uniform batch.
fn row_weight(b: &Batch, i: usize) -> f32 {
    b.weights.get(i).copied().unwrap_or(1.0)
}

/// Writes rows `[obs | act]` into `out`.
fn concat_rows(obs: &[f32], act: &[f32], n: usize, d: usize, a: usize, out: &mut Vec<f32>) {
    out.clear();
    out.reserve(n * (d + a));
    for i in 0..n {
        out.extend_from_slice(&obs[i * d..(i + 1) * d]);
        out.extend_from_slice(&act[i * a..(i + 1) * a]);
    }
}

impl Ddpg {
    /// One DDPG update with the fused kernels: the same equations in the same order as
    /// [`Ddpg::update`] (target eq. 21, critic eq. 20, actor eq. 19 through the updated critic,
    /// soft update eq. 22).
    pub fn update_fused(&mut self, b: &Batch, s: &mut FusedScratch, mm: &mut Mm) -> Result<UpdateStats> {
        self.update_fused_with_demos(b, None, s, mm)
    }

    /// [`Self::update_fused`] with an optional behaviour-cloning term on demonstrations (as in
    /// TD3+BC, Fujimoto & Gu 2021): with `bc_weight > 0` and a demo batch, the actor minimises
    /// `-mean Q(s, mu(s)) / mean |Q| + bc_weight * mean (mu(s_d) - a_d)^2`.
    pub fn update_fused_with_demos(&mut self, b: &Batch, demos: Option<&Batch>, s: &mut FusedScratch, mm: &mut Mm) -> Result<UpdateStats> {
        flush_denormals();
        self.fused_targets(b, s, mm)?;
        let (n, d, a) = (b.len, self.actor.spec().in_dim, self.actor.spec().out_dim);
        concat_rows(&b.obs, &b.actions, n, d, a, &mut s.sa);
        if let Some(twin) = self.twin.as_mut() {
            // TD3's second critic first, so the TD errors left for the priorities are the first's.
            critic_step(&twin.critic, &mut twin.opt, b, s, mm)?;
        }
        let (critic_loss, q_mean) = critic_step(&self.critic, &mut self.critic_opt, b, s, mm)?;
        let mut actor_loss = 0.0;
        if self.is_policy_update() {
            // Critic warm-up after behaviour cloning: the actor waits for a calibrated critic.
            if self.updates >= self.actor_frozen_until {
                actor_loss = self.fused_actor_step(b, demos.filter(|_| self.cfg.bc_weight > 0.0), s, mm)?;
            }
            self.soft_update_targets(mm.second_thread())?;
        }
        self.updates += 1;
        Ok(UpdateStats { critic_loss, actor_loss, q_mean })
    }

    /// Eq. 21: `y = r + discount Q'(s', mu'(s'))`, `discount = gamma^k (1 - terminal)`, into `s.y`;
    /// for TD3 `y = r + discount min(Q1', Q2')(s', clip(mu'(s') + noise, -1, 1))`.
    fn fused_targets(&mut self, b: &Batch, s: &mut FusedScratch, mm: &mut Mm) -> Result<()> {
        let (n, d, a) = (b.len, self.actor.spec().in_dim, self.actor.spec().out_dim);
        let (at_vars, ct_vars) = (self.actor_target.vars(), self.critic_target.vars());
        let (at, ct) = (Params::lock(&at_vars)?, Params::lock(&ct_vars)?);
        forward(&self.actor_target, &at, &b.next_obs, n, &mut s.target_actor_acts, mm);
        s.next_action.clear();
        s.next_action.extend_from_slice(s.target_actor_acts.layers.last().expect("layers"));
        if let Some(twin) = self.twin.as_mut() {
            for (v, e) in s.next_action.iter_mut().zip(twin.smoothing_noise(n * a)) {
                *v = (*v + e).clamp(-1.0, 1.0);
            }
        }
        concat_rows(&b.next_obs, &s.next_action, n, d, a, &mut s.sa);
        forward(&self.critic_target, &ct, &s.sa, n, &mut s.target_critic_acts, mm);
        s.y.clear();
        s.y.extend_from_slice(s.target_critic_acts.layers.last().expect("layers"));
        if let Some(twin) = &self.twin {
            let t_vars = twin.target.vars();
            let tp = Params::lock(&t_vars)?;
            forward(&twin.target, &tp, &s.sa, n, &mut s.target_critic_acts, mm);
            let q2 = s.target_critic_acts.layers.last().expect("layers");
            s.y.iter_mut().zip(q2).for_each(|(q, q2)| *q = q.min(*q2));
        }
        for (i, q) in s.y.iter_mut().enumerate() {
            *q = b.rewards[i] + b.discount[i] * *q;
        }
        Ok(())
    }

    /// Eq. 18-19: one Adam step on `-mean Q(s, mu(s))`, backpropagated through the (updated)
    /// critic to its action input only, then through the actor; plus the behaviour-cloning term
    /// when `demos` is given. Returns the Q term of the loss.
    fn fused_actor_step(&mut self, b: &Batch, demos: Option<&Batch>, s: &mut FusedScratch, mm: &mut Mm) -> Result<f32> {
        let (n, d, a) = (b.len, self.actor.spec().in_dim, self.actor.spec().out_dim);
        let loss = {
            let (a_vars, c_vars) = (self.actor.vars(), self.critic.vars());
            let (ap, cp) = (Params::lock(&a_vars)?, Params::lock(&c_vars)?);
            forward(&self.actor, &ap, &b.obs, n, &mut s.actor_acts, mm);
            let mu = s.actor_acts.layers.last().expect("layers");
            concat_rows(&b.obs, mu, n, d, a, &mut s.sa);
            forward(&self.critic, &cp, &s.sa, n, &mut s.critic_acts, mm);
            let q = s.critic_acts.layers.last().expect("layers");
            let loss = -q.iter().sum::<f32>() / n as f32;
            // With a BC term the Q term is normalised by the batch's mean |Q| (TD3+BC), so the
            // trade-off does not depend on the reward's scale.
            let q_scale = if demos.is_some() { 1.0 / (q.iter().map(|v| v.abs()).sum::<f32>() / n as f32).max(1e-6) } else { 1.0 };
            s.d_q.clear();
            s.d_q.resize(n, -1.0 / n as f32);
            backward(&self.critic, &cp, &s.sa, n, &s.critic_acts, &s.d_q, None, Some(&mut s.d_input), &mut s.back, mm);
            s.d_mu.clear();
            for i in 0..n {
                s.d_mu.extend(s.d_input[i * (d + a) + d..(i + 1) * (d + a)].iter().map(|g| g * q_scale));
            }
            s.actor_grads.resize_with(a_vars.len(), Vec::new);
            backward(&self.actor, &ap, &b.obs, n, &s.actor_acts, &s.d_mu, Some(&mut s.actor_grads), None, &mut s.back, mm);
            if let Some(demo) = demos {
                let mut bc_grads = std::mem::take(&mut s.bc_grads);
                self.clone_gradients(&ap, demo, self.cfg.bc_weight as f32, s, &mut bc_grads, mm);
                for (g, extra) in s.actor_grads.iter_mut().zip(&bc_grads) {
                    g.iter_mut().zip(extra).for_each(|(g, e)| *g += e);
                }
                s.bc_grads = bc_grads;
            }
            loss
        };
        self.actor_opt.step_with_grads(&s.actor_grads, mm.second_thread())?;
        Ok(loss)
    }

    /// Gradients of `weight * mean w (mu(s) - a)^2` over `demo` into `grads` (`w` the row's
    /// importance-sampling weight, 1 when uniform); returns the unweighted mean and leaves each
    /// row's `|mu(s) - a|` in `s.label_errors`.
    fn clone_gradients(
        &self,
        ap: &Params<'_>,
        demo: &Batch,
        weight: f32,
        s: &mut FusedScratch,
        grads: &mut Vec<Vec<f32>>,
        mm: &mut Mm,
    ) -> f32 {
        forward(&self.actor, ap, &demo.obs, demo.len, &mut s.actor_acts, mm);
        let regression = Regression {
            out: s.actor_acts.layers.last().expect("layers"),
            labels: &demo.actions,
            heads: self.cfg.action_heads,
            l1: self.cfg.bc_loss == BcLoss::L1,
        };
        let loss = label_regression(&regression, |i| row_weight(demo, i), weight, &mut s.label_errors, &mut s.d_mu);
        grads.resize_with(ap.guards.len(), Vec::new);
        backward(&self.actor, ap, &demo.obs, demo.len, &s.actor_acts, &s.d_mu, Some(grads), None, &mut s.back, mm);
        loss
    }

    /// One behaviour-cloning step: the actor regresses onto the batch's actions
    /// (`mean (mu(s) - a)^2`, or `mean |mu(s) - a|` with [`BcLoss::L1`]; a multiple-choice actor
    /// by `crate::label_loss`'s winner-takes-all), through the same fused backward pass. Returns
    /// the loss.
    pub fn behaviour_clone_fused(&mut self, b: &Batch, s: &mut FusedScratch, mm: &mut Mm) -> Result<f32> {
        flush_denormals();
        let mut grads = std::mem::take(&mut s.actor_grads);
        let loss = {
            let a_vars = self.actor.vars();
            let ap = Params::lock(&a_vars)?;
            self.clone_gradients(&ap, b, 1.0, s, &mut grads, mm)
        };
        self.actor_opt.step_with_grads(&grads, mm.second_thread())?;
        s.actor_grads = grads;
        Ok(loss)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ddpg::DdpgConfig;
    use crate::sgemm::{best_kernel, Kernel};
    use crl_shared::network::Architecture;

    fn batch(n: usize, d: usize, salt: f32) -> Batch {
        Batch {
            len: n,
            obs: (0..n * d).map(|i| (i as f32 * 0.37 + salt).sin()).collect(),
            actions: (0..n * 3).map(|i| (i as f32 * 0.11 + salt).cos()).collect(),
            rewards: (0..n).map(|i| (i as f32 * 0.7 + salt).sin() - 0.5).collect(),
            next_obs: (0..n * d).map(|i| (i as f32 * 0.41 + salt).cos()).collect(),
            discount: (0..n).map(|i| if i % 5 == 0 { 0.0 } else { 0.99 }).collect(),
            ..Batch::default()
        }
    }

    fn params(agent: &Ddpg) -> Vec<f32> {
        let (at, ct) = agent.targets();
        let mut nets = vec![agent.actor(), agent.critic(), at, ct];
        if let Some(t) = agent.twin() {
            nets.extend([&t.critic, &t.target]);
        }
        nets.iter().flat_map(|m| m.to_weights().unwrap().tensors.into_iter().flat_map(|(_, _, v)| v)).collect()
    }

    fn check(arch: Architecture, kernel: Kernel, threads: usize) {
        check_batches(arch, kernel, threads, |k| batch(32, 9, k as f32));
    }

    fn check_batches(arch: Architecture, kernel: Kernel, threads: usize, make: impl Fn(usize) -> Batch) {
        let cfg = DdpgConfig { actor_architecture: arch, critic_architecture: arch, tau: 0.05, ..DdpgConfig::default() };
        check_agents(arch, || Ddpg::new(cfg.clone(), 9, 3, 11).unwrap(), kernel, threads, make);
    }

    fn check_agents(arch: Architecture, agent: impl Fn() -> Ddpg, kernel: Kernel, threads: usize, make: impl Fn(usize) -> Batch) {
        let (mut plain, mut fused) = (agent(), agent());
        let mut scratch = FusedScratch::default();
        let mut mm = Mm::new(kernel, threads);
        for k in 0..8 {
            let b = make(k);
            let p = plain.update(&b).unwrap();
            let f = fused.update_fused(&b, &mut scratch, &mut mm).unwrap();
            if !b.weights.is_empty() {
                let worst = plain.td_errors().iter().zip(&scratch.td_errors).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
                assert!(worst < 1e-4 && scratch.td_errors.len() == b.len, "{arch:?} step {k}: TD errors differ by {worst}");
            }
            let close = |x: f32, y: f32| (x - y).abs() <= 1e-4 * (1.0 + x.abs().max(y.abs()));
            assert!(
                close(p.critic_loss, f.critic_loss) && close(p.actor_loss, f.actor_loss) && close(p.q_mean, f.q_mean),
                "{arch:?} step {k}: {p:?} vs {f:?}"
            );
        }
        let (pp, fp) = (params(&plain), params(&fused));
        let worst = pp.iter().zip(&fp).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "{arch:?}: largest parameter difference {worst}");
        assert_eq!(plain.optimiser_states().0.t, fused.optimiser_states().0.t);
    }

    #[test]
    fn fused_update_matches_the_candle_autograd_update() {
        for arch in [Architecture::A1, Architecture::A2, Architecture::A3, Architecture::A4] {
            check(arch, best_kernel(), 1);
        }
    }

    /// TD3 (second critic, smoothed targets, delayed actor): both kernels draw the same noise
    /// and agree on every network, including the second critic and its target.
    #[test]
    fn fused_td3_update_matches_the_candle_autograd_one() {
        for arch in [Architecture::A1, Architecture::A2] {
            let cfg = DdpgConfig { actor_architecture: arch, critic_architecture: arch, tau: 0.05, ..DdpgConfig::default() };
            let td3 = crate::ddpg::Td3Config { policy_noise: 0.3, ..Default::default() };
            let agent = || Ddpg::new(cfg.clone(), 9, 3, 11).unwrap().with_twin_critic(td3, 11).unwrap();
            check_agents(arch, agent, best_kernel(), 1, |k| batch(32, 9, k as f32));
        }
    }

    #[test]
    fn fused_update_with_the_gemm_crate_kernel_matches_too() {
        check(Architecture::A2, Kernel::Gemm, 1);
    }

    #[test]
    fn importance_weighted_fused_update_matches_the_candle_one() {
        check_batches(Architecture::A2, best_kernel(), 1, |k| {
            let mut b = batch(32, 9, k as f32);
            b.weights = (0..32).map(|i| 0.1 + (i as f32 * 0.3 + k as f32).sin().abs()).collect();
            b
        });
    }

    /// A row of weight 2 pulls like the same row twice: the weighted gradient over rows
    /// `[r0, r1]` with weights `[2, 1]` is 3/2 of the unweighted one over `[r0, r0, r1]` (the
    /// means divide by 2 and by 3 entries).
    #[test]
    fn a_weighted_label_row_counts_like_a_repeated_one() {
        let cfg = DdpgConfig { actor_architecture: Architecture::A1, critic_architecture: Architecture::A1, ..DdpgConfig::default() };
        let agent = Ddpg::new(cfg, 9, 3, 2).unwrap();
        let base = batch(2, 9, 0.3);
        let mut weighted = base.clone();
        weighted.weights = vec![2.0, 1.0];
        let mut repeated = batch(3, 9, 0.0);
        for (field, width) in [(0, 9), (1, 3)] {
            let (src, dst) = if field == 0 { (&base.obs, &mut repeated.obs) } else { (&base.actions, &mut repeated.actions) };
            dst.clear();
            dst.extend_from_slice(&src[..width]);
            dst.extend_from_slice(src);
        }
        let (mut s, mut mm) = (FusedScratch::default(), Mm::new(best_kernel(), 1));
        let vars = agent.actor.vars();
        let ap = Params::lock(&vars).unwrap();
        let (mut gw, mut gr) = (Vec::new(), Vec::new());
        agent.clone_gradients(&ap, &weighted, 1.0, &mut s, &mut gw, &mut mm);
        let errors = s.label_errors.clone();
        agent.clone_gradients(&ap, &repeated, 1.0, &mut s, &mut gr, &mut mm);
        let worst = gw.iter().flatten().zip(gr.iter().flatten()).map(|(w, r)| (w - 1.5 * r).abs()).fold(0.0f32, f32::max);
        let scale = gr.iter().flatten().fold(0.0f32, |m, g| m.max(g.abs()));
        assert!(scale > 0.0 && worst <= 1e-5 * scale, "largest difference {worst} against gradients up to {scale}");
        assert_eq!(errors.len(), 2);
        let same = |a: f32, b: f32| (a - b).abs() <= 1e-6 * (1.0 + a.abs());
        assert!(
            same(errors[0], s.label_errors[0]) && same(errors[1], s.label_errors[2]),
            "per-row errors are the rows' own: {errors:?} vs {:?}",
            s.label_errors
        );
    }

    /// The fused regression gradient, for both losses, is candle autograd's on the same actor
    /// and batch (weighted rows included).
    #[test]
    fn behaviour_cloning_gradients_match_candle_autograd() {
        use candle_core::{Device, Tensor};
        for (loss, weighted) in [(BcLoss::Mse, false), (BcLoss::L1, false), (BcLoss::L1, true)] {
            let cfg = DdpgConfig { actor_architecture: Architecture::A2, bc_loss: loss, ..DdpgConfig::default() };
            let agent = Ddpg::new(cfg, 9, 3, 4).unwrap();
            let mut b = batch(32, 9, 0.7);
            if weighted {
                b.weights = (0..32).map(|i| 0.2 + (i as f32 * 0.9).cos().abs()).collect();
            }
            let (mut s, mut mm) = (FusedScratch::default(), Mm::new(best_kernel(), 1));
            let mut fused = Vec::new();
            let fused_loss = {
                let vars = agent.actor.vars();
                let ap = Params::lock(&vars).unwrap();
                agent.clone_gradients(&ap, &b, 1.0, &mut s, &mut fused, &mut mm)
            };
            let obs = Tensor::from_slice(&b.obs, (32, 9), &Device::Cpu).unwrap();
            let target = Tensor::from_slice(&b.actions, (32, 3), &Device::Cpu).unwrap();
            let diff = (agent.actor.forward(&obs).unwrap() - target).unwrap();
            let per = match loss {
                BcLoss::Mse => diff.sqr().unwrap(),
                BcLoss::L1 => diff.abs().unwrap(),
            };
            let w = if weighted { b.weights.clone() } else { vec![1.0; 32] };
            let w = Tensor::from_slice(&w, (32, 1), &Device::Cpu).unwrap();
            let weighted_loss = per.broadcast_mul(&w).unwrap().mean_all().unwrap();
            let plain_loss = per.mean_all().unwrap().to_scalar::<f32>().unwrap();
            assert!((plain_loss - fused_loss).abs() <= 1e-5 * (1.0 + plain_loss), "{loss:?}: loss {plain_loss} vs {fused_loss}");
            let grads = weighted_loss.backward().unwrap();
            let mut worst = 0.0f32;
            let mut scale = 0.0f32;
            for (var, g) in agent.actor.vars().iter().zip(&fused) {
                let plain: Vec<f32> = grads.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
                assert_eq!(plain.len(), g.len());
                for (p, f) in plain.iter().zip(g) {
                    worst = worst.max((p - f).abs());
                    scale = scale.max(p.abs());
                }
            }
            assert!(scale > 0.0 && worst <= 1e-4 * scale, "{loss:?} weighted {weighted}: gradients differ by {worst} (largest {scale})");
        }
    }

    #[test]
    fn behaviour_cloning_fits_the_demonstrated_actions() {
        let cfg = DdpgConfig { actor_architecture: Architecture::A1, critic_architecture: Architecture::A1, ..DdpgConfig::default() };
        let mut agent = Ddpg::new(cfg, 9, 3, 5).unwrap();
        let mut b = batch(64, 9, 0.0);
        // A smooth target inside (-1, 1): the actor can fit it.
        b.actions = (0..64 * 3).map(|i| 0.5 * (b.obs[(i / 3) * 9 + i % 3]).sin()).collect();
        let (mut s, mut mm) = (FusedScratch::default(), Mm::new(best_kernel(), 1));
        let first = agent.behaviour_clone_fused(&b, &mut s, &mut mm).unwrap();
        let mut last = first;
        for _ in 0..300 {
            last = agent.behaviour_clone_fused(&b, &mut s, &mut mm).unwrap();
        }
        assert!(last < 0.05 * first, "loss {first} -> {last}");
    }

    /// Labels that disagree at the same states, half `+0.8` and half `-0.8` in every component:
    /// one head fits their mean, a standstill; two heads each take one side, and the actor acts
    /// with a full move.
    #[test]
    fn a_multiple_choice_actor_commits_where_one_head_averages_disagreeing_labels() {
        let mut b = batch(64, 9, 0.0);
        // Rows 2i and 2i + 1 are the same state with opposite labels.
        b.obs = (0..64 * 9).map(|i| b.obs[(i / 18) * 18 + i % 9]).collect();
        b.actions = (0..64 * 3).map(|i| if (i / 3) % 2 == 0 { 0.8 } else { -0.8 }).collect();
        let mean_move = |heads: usize| {
            let cfg = DdpgConfig { actor_architecture: Architecture::A1, action_heads: heads, ..DdpgConfig::default() };
            let mut agent = Ddpg::new(cfg, 9, 3, 6).unwrap();
            let (mut s, mut mm) = (FusedScratch::default(), Mm::new(best_kernel(), 1));
            for _ in 0..400 {
                agent.behaviour_clone_fused(&b, &mut s, &mut mm).unwrap();
            }
            let actor = crl_shared::inference::MlpInference::from_mlp(agent.actor()).unwrap();
            let actions = actor.act(&b.obs, 64).unwrap();
            assert_eq!(actions.len(), 64 * 3);
            actions.iter().map(|a| a.abs()).sum::<f32>() / actions.len() as f32
        };
        let (one, two) = (mean_move(1), mean_move(2));
        assert!(one < 0.1, "one head: mean |action| {one}");
        assert!(two > 0.7, "two heads: mean |action| {two}");
    }

    #[test]
    fn fused_update_on_two_threads_is_bit_identical_to_one_thread() {
        let cfg = DdpgConfig::default();
        let mut one = Ddpg::new(cfg.clone(), 9, 3, 5).unwrap();
        let mut two = Ddpg::new(cfg, 9, 3, 5).unwrap();
        let (mut s1, mut s2) = (FusedScratch::default(), FusedScratch::default());
        let (mut m1, mut m2) = (Mm::new(best_kernel(), 1), Mm::new(best_kernel(), 2));
        for k in 0..3 {
            let b = batch(128, 9, k as f32);
            one.update_fused(&b, &mut s1, &mut m1).unwrap();
            two.update_fused(&b, &mut s2, &mut m2).unwrap();
        }
        assert_eq!(params(&one), params(&two));
    }
}
