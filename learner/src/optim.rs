//! Adam and the soft target update as in-place kernels on candle's CPU storage.
//!
//! candle-nn's `AdamW` builds a new tensor for every elementwise operation (about 1.7 ms per
//! paper-sized network per step) and keeps its moments private, so they cannot be checkpointed.
//! [`Adam`] keeps the moments as plain `f32` vectors it owns and updates each parameter in one
//! pass through an [`InplaceOp2`]; `tests::matches_candle_adamw_without_weight_decay` pins it to
//! the plain candle optimiser.
//!
//! Update (Kingma & Ba; `torch.optim.Adam` with no weight decay):
//! `m = b1 m + (1-b1) g`, `v = b2 v + (1-b2) g^2`, `p -= lr (m / (1-b1^t)) / (sqrt(v / (1-b2^t)) + eps)`.
//!
//! Given a [`SecondThread`], both passes split a long parameter in two halves, one per thread.
//! Every element is computed by the same code either way, so the split changes no bit.

use std::cell::RefCell;

use candle_core::backprop::GradStore;
use candle_core::{bail, CpuStorage, InplaceOp2, Layout, Result, Var};
use serde::{Deserialize, Serialize};

use crate::second_thread::SecondThread;

/// Parameters at least this long are split over a second thread where one is lent: the paper
/// nets' 400x300 and 300x200 weights are, their biases and the thin first and last layers not.
const SPLIT_MIN_LEN: usize = 16 * 1024;

/// Where a split pass cuts `len` elements: near the middle, on a 64-byte (16-float) boundary, so
/// both halves start their vector loops aligned alike.
fn split_point(len: usize) -> usize {
    (len / 2) & !15
}

/// Adam's hyperparameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamConfig {
    /// Learning rate (the paper's Table 3: 1e-3).
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator guard.
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }
}

/// Adam over a fixed list of parameters, with moments it owns (and checkpoints).
#[derive(Debug, Clone)]
pub struct Adam {
    cfg: AdamConfig,
    params: Vec<Var>,
    /// First moments, one vector per parameter, same length as the parameter.
    m: Vec<Vec<f32>>,
    /// Second moments.
    v: Vec<Vec<f32>>,
    /// Steps taken.
    t: u64,
}

/// Adam's resumable state.
#[derive(Debug, Clone, PartialEq)]
pub struct AdamState {
    /// First moments per parameter.
    pub m: Vec<Vec<f32>>,
    /// Second moments per parameter.
    pub v: Vec<Vec<f32>>,
    /// Steps taken.
    pub t: u64,
}

impl Adam {
    /// Adam over `params`, moments at zero.
    pub fn new(params: Vec<Var>, cfg: AdamConfig) -> Self {
        let m: Vec<Vec<f32>> = params.iter().map(|p| vec![0.0; p.elem_count()]).collect();
        Self { cfg, v: m.clone(), m, params, t: 0 }
    }

    /// Sets the learning rate of the next steps.
    pub fn set_lr(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }

    /// One step on the gradients of `grads`; a parameter without a gradient is left alone.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.t += 1;
        let c = &self.cfg;
        let t = self.t as i32;
        let kernel_base =
            (c.lr as f32, c.beta1 as f32, c.beta2 as f32, c.eps as f32, 1.0 - c.beta1.powi(t) as f32, 1.0 - c.beta2.powi(t) as f32);
        for (i, p) in self.params.iter().enumerate() {
            let Some(g) = grads.get(p.as_tensor()) else { continue };
            let (lr, b1, b2, eps, bc1, bc2) = kernel_base;
            let op = AdamKernel {
                m: RefCell::new(&mut self.m[i]),
                v: RefCell::new(&mut self.v[i]),
                second: RefCell::new(None),
                lr,
                b1,
                b2,
                eps,
                bc1,
                bc2,
            };
            p.as_tensor().inplace_op2(g, &op)?;
        }
        Ok(())
    }

    /// One step with gradients given as plain buffers, one per parameter in order; long
    /// parameters are split over `second` when it is given.
    pub fn step_with_grads(&mut self, grads: &[Vec<f32>], mut second: Option<&mut SecondThread>) -> Result<()> {
        if grads.len() != self.params.len() {
            bail!("adam: {} gradients for {} parameters", grads.len(), self.params.len());
        }
        self.t += 1;
        let c = &self.cfg;
        let t = self.t as i32;
        for (i, p) in self.params.iter().enumerate() {
            let adam = AdamKernel {
                m: RefCell::new(&mut self.m[i]),
                v: RefCell::new(&mut self.v[i]),
                second: RefCell::new(second.as_deref_mut()),
                lr: c.lr as f32,
                b1: c.beta1 as f32,
                b2: c.beta2 as f32,
                eps: c.eps as f32,
                bc1: 1.0 - c.beta1.powi(t) as f32,
                bc2: 1.0 - c.beta2.powi(t) as f32,
            };
            p.as_tensor().inplace_op1(&AdamBufferKernel { adam, grad: &grads[i] })?;
        }
        Ok(())
    }

    /// The moments and step count, for a checkpoint.
    pub fn state(&self) -> AdamState {
        AdamState { m: self.m.clone(), v: self.v.clone(), t: self.t }
    }

    /// Restores moments and step count; shapes must match the parameters.
    pub fn restore(&mut self, s: AdamState) -> std::result::Result<(), String> {
        if s.m.len() != self.params.len() || s.v.len() != self.params.len() {
            return Err(format!("optimiser state has {} moment tensors, expected {}", s.m.len(), self.params.len()));
        }
        for (i, p) in self.params.iter().enumerate() {
            if s.m[i].len() != p.elem_count() || s.v[i].len() != p.elem_count() {
                return Err(format!("optimiser moment {i} has {} values, expected {}", s.m[i].len(), p.elem_count()));
            }
        }
        self.m = s.m;
        self.v = s.v;
        self.t = s.t;
        Ok(())
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.t
    }
}

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => bail!("{what}: expected a contiguous f32 tensor"),
    }
}

fn contiguous_mut<'a>(s: &'a mut CpuStorage, l: &Layout, what: &str) -> Result<&'a mut [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&mut v[a..b]),
        _ => bail!("{what}: expected a contiguous f32 tensor"),
    }
}

struct AdamKernel<'a> {
    m: RefCell<&'a mut [f32]>,
    v: RefCell<&'a mut [f32]>,
    second: RefCell<Option<&'a mut SecondThread>>,
    lr: f32,
    b1: f32,
    b2: f32,
    eps: f32,
    bc1: f32,
    bc2: f32,
}

impl InplaceOp2 for AdamKernel<'_> {
    fn name(&self) -> &'static str {
        "adam-step"
    }

    fn cpu_fwd(&self, dst: &mut CpuStorage, dst_l: &Layout, src: &CpuStorage, src_l: &Layout) -> Result<()> {
        let p = contiguous_mut(dst, dst_l, "adam parameter")?;
        let g = contiguous(src, src_l, "adam gradient")?;
        self.apply(p, g)
    }
}

impl AdamKernel<'_> {
    /// The Adam update of one parameter from its gradient, in one pass.
    fn apply(&self, p: &mut [f32], g: &[f32]) -> Result<()> {
        let (mut m, mut v) = (self.m.borrow_mut(), self.v.borrow_mut());
        if g.len() != p.len() || m.len() != p.len() {
            bail!("adam: parameter, gradient and moment sizes differ");
        }
        let c = AdamConsts { b1: self.b1, b2: self.b2, lr: self.lr, eps: self.eps, inv_bc1: 1.0 / self.bc1, inv_bc2: 1.0 / self.bc2 };
        adam_pass(p, g, &mut m, &mut v, &c, self.second.borrow_mut().as_deref_mut());
        Ok(())
    }
}

/// The Adam step over one parameter, its two halves on two threads where `second` is given and
/// the parameter is long enough.
fn adam_pass(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: &AdamConsts, second: Option<&mut SecondThread>) {
    if let Some(helper) = second.filter(|_| p.len() >= SPLIT_MIN_LEN) {
        let mid = split_point(p.len());
        let (p0, p1) = p.split_at_mut(mid);
        let (g0, g1) = g.split_at(mid);
        let (m0, m1) = m.split_at_mut(mid);
        let (v0, v1) = v.split_at_mut(mid);
        helper.join(|| adam_pass(p1, g1, m1, v1, c, None), || adam_pass(p0, g0, m0, v0, c, None));
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the feature was detected just above.
        unsafe { adam_loop_avx512(p, g, m, v, c) };
        return;
    }
    adam_loop(p, g, m, v, c);
}

#[derive(Clone, Copy)]
struct AdamConsts {
    b1: f32,
    b2: f32,
    lr: f32,
    eps: f32,
    inv_bc1: f32,
    inv_bc2: f32,
}

/// The elementwise Adam step; written once, compiled for the baseline target and, through
/// [`adam_loop_avx512`], for AVX-512 (16 lanes instead of SSE's 4).
#[inline(always)]
fn adam_loop(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: &AdamConsts) {
    for (((p, g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
        let mi = c.b1 * *m + (1.0 - c.b1) * g;
        let vi = c.b2 * *v + (1.0 - c.b2) * g * g;
        *m = mi;
        *v = vi;
        *p -= c.lr * (mi * c.inv_bc1) / ((vi * c.inv_bc2).sqrt() + c.eps);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn adam_loop_avx512(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: &AdamConsts) {
    adam_loop(p, g, m, v, c)
}

/// [`AdamKernel`] with the gradient in a plain buffer (the fused update's backward pass).
struct AdamBufferKernel<'a, 'g> {
    adam: AdamKernel<'a>,
    grad: &'g [f32],
}

impl candle_core::InplaceOp1 for AdamBufferKernel<'_, '_> {
    fn name(&self) -> &'static str {
        "adam-step-buffer"
    }

    fn cpu_fwd(&self, dst: &mut CpuStorage, dst_l: &Layout) -> Result<()> {
        let p = contiguous_mut(dst, dst_l, "adam parameter")?;
        self.adam.apply(p, self.grad)
    }
}

struct SoftUpdateKernel<'a> {
    tau: f32,
    second: RefCell<Option<&'a mut SecondThread>>,
}

impl InplaceOp2 for SoftUpdateKernel<'_> {
    fn name(&self) -> &'static str {
        "soft-update"
    }

    fn cpu_fwd(&self, dst: &mut CpuStorage, dst_l: &Layout, src: &CpuStorage, src_l: &Layout) -> Result<()> {
        let target = contiguous_mut(dst, dst_l, "target parameter")?;
        let online = contiguous(src, src_l, "online parameter")?;
        if target.len() != online.len() {
            bail!("soft update: target and online sizes differ");
        }
        soft_update_pass(target, online, self.tau, self.second.borrow_mut().as_deref_mut());
        Ok(())
    }
}

/// The soft update of one parameter, split as [`adam_pass`] splits.
fn soft_update_pass(target: &mut [f32], online: &[f32], tau: f32, second: Option<&mut SecondThread>) {
    if let Some(helper) = second.filter(|_| target.len() >= SPLIT_MIN_LEN) {
        let mid = split_point(target.len());
        let (t0, t1) = target.split_at_mut(mid);
        let (o0, o1) = online.split_at(mid);
        helper.join(|| soft_update_pass(t1, o1, tau, None), || soft_update_pass(t0, o0, tau, None));
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the feature was detected just above.
        unsafe { soft_update_avx512(target, online, tau) };
        return;
    }
    soft_update_loop(target, online, tau);
}

#[inline(always)]
fn soft_update_loop(target: &mut [f32], online: &[f32], tau: f32) {
    for (t, o) in target.iter_mut().zip(online) {
        *t += tau * (o - *t);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn soft_update_avx512(target: &mut [f32], online: &[f32], tau: f32) {
    soft_update_loop(target, online, tau)
}

/// `target <- tau online + (1 - tau) target` for each pair of parameters (paper eq. 22); long
/// parameters are split over `second` when it is given.
pub fn soft_update(target: &[Var], online: &[Var], tau: f64, second: Option<&mut SecondThread>) -> Result<()> {
    let op = SoftUpdateKernel { tau: tau as f32, second: RefCell::new(second) };
    for (t, o) in target.iter().zip(online) {
        t.as_tensor().inplace_op2(o.as_tensor(), &op)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};
    use candle_nn::{AdamW, Optimizer, ParamsAdamW};

    fn quadratic_loss(vars: &[Var], target: &Tensor) -> Result<Tensor> {
        // Sum of squared distances of a matrix and a bias to fixed values, plus a product term
        // so the gradients differ between entries.
        let w = vars[0].as_tensor();
        let b = vars[1].as_tensor();
        let y = w.matmul(&b.unsqueeze(1)?)?.squeeze(1)?;
        (y - target)?.sqr()?.sum_all()? + (w.sqr()?.sum_all()? * 0.1)?
    }

    fn fresh() -> Vec<Var> {
        let w = Tensor::from_vec((0..12).map(|i| (i as f32 * 0.7).sin()).collect::<Vec<_>>(), (3, 4), &Device::Cpu).unwrap();
        let b = Tensor::from_vec(vec![0.5f32, -0.25, 1.0, 0.1], 4, &Device::Cpu).unwrap();
        vec![Var::from_tensor(&w).unwrap(), Var::from_tensor(&b).unwrap()]
    }

    #[test]
    fn matches_candle_adamw_without_weight_decay() {
        let target = Tensor::new(&[1.0f32, -2.0, 0.5], &Device::Cpu).unwrap();
        let ours = fresh();
        let theirs = fresh();
        let cfg = AdamConfig::default();
        let mut adam = Adam::new(ours.clone(), cfg);
        let params = ParamsAdamW { lr: cfg.lr, beta1: cfg.beta1, beta2: cfg.beta2, eps: cfg.eps, weight_decay: 0.0 };
        let mut reference = AdamW::new(theirs.clone(), params).unwrap();
        for _ in 0..50 {
            adam.step(&quadratic_loss(&ours, &target).unwrap().backward().unwrap()).unwrap();
            reference.backward_step(&quadratic_loss(&theirs, &target).unwrap()).unwrap();
        }
        for (a, b) in ours.iter().zip(&theirs) {
            let (a, b) = (
                a.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                b.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            );
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() < 1e-5, "{a:?} vs {b:?}");
            }
        }
        assert_eq!(adam.steps(), 50);
    }

    #[test]
    fn soft_update_moves_targets_by_tau_and_matches_plain_tensor_ops() {
        let online = fresh();
        let target: Vec<Var> = fresh().iter().map(|v| Var::from_tensor(&(v.as_tensor() * 2.0).unwrap()).unwrap()).collect();
        let expected: Vec<Vec<f32>> = target
            .iter()
            .zip(&online)
            .map(|(t, o)| {
                ((o.as_tensor() * 0.01).unwrap() + (t.as_tensor() * 0.99).unwrap()).unwrap().flatten_all().unwrap().to_vec1().unwrap()
            })
            .collect();
        soft_update(&target, &online, 0.01, None).unwrap();
        for (t, e) in target.iter().zip(&expected) {
            let got: Vec<f32> = t.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            for (g, w) in got.iter().zip(e) {
                assert!((g - w).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn adam_and_the_soft_update_split_over_a_second_thread_have_the_bits_of_one_thread() {
        // One parameter long enough to split (odd, so the halves' tails differ), one too short.
        let make = |salt: f32| -> Vec<Var> {
            [40_003usize, 300]
                .iter()
                .map(|&len| {
                    let values: Vec<f32> = (0..len).map(|i| (i as f32 * 0.013 + salt).sin()).collect();
                    Var::from_tensor(&Tensor::from_vec(values, len, &Device::Cpu).unwrap()).unwrap()
                })
                .collect()
        };
        let bits = |vars: &[Var]| -> Vec<Vec<u32>> {
            vars.iter().map(|v| v.as_tensor().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect()).collect()
        };
        let (one, two) = (make(0.0), make(0.0));
        let (target_one, target_two) = (make(1.0), make(1.0));
        let mut helper = SecondThread::spawn().expect("a second thread");
        let (mut adam_one, mut adam_two) = (Adam::new(one.clone(), AdamConfig::default()), Adam::new(two.clone(), AdamConfig::default()));
        for step in 0..3 {
            let grads: Vec<Vec<f32>> =
                [40_003usize, 300].iter().map(|&len| (0..len).map(|i| ((i * 7 + step) as f32 * 0.1).cos()).collect()).collect();
            adam_one.step_with_grads(&grads, None).unwrap();
            adam_two.step_with_grads(&grads, Some(&mut helper)).unwrap();
            soft_update(&target_one, &one, 0.01, None).unwrap();
            soft_update(&target_two, &two, 0.01, Some(&mut helper)).unwrap();
        }
        assert_ne!(bits(&one), bits(&make(0.0)), "the steps moved the parameters");
        assert_eq!(bits(&one), bits(&two));
        assert_eq!(bits(&target_one), bits(&target_two));
        assert_eq!(adam_one.state().m, adam_two.state().m);
        assert_eq!(adam_one.state().v, adam_two.state().v);
    }

    #[test]
    fn restore_refuses_moments_of_the_wrong_shape() {
        let mut adam = Adam::new(fresh(), AdamConfig::default());
        let mut s = adam.state();
        s.m[0].pop();
        assert!(adam.restore(s).unwrap_err().contains("moment 0"));
    }
}
