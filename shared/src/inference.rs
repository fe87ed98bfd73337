//! The actor's forward pass on plain `f32` slices: what workers, evaluations and policy queries
//! run. candle's forward allocates a tensor per operation and goes through a general matrix
//! product, which at batch 1 costs more than the arithmetic (13 us against a memory floor of a
//! few: the paper's actor is 760 KB of weights streamed from L2 once per call). Here each dense
//! layer is one register-blocked pass (4 outputs x up to 4 rows per block, AVX-512 when the
//! processor has it) with the bias and activation applied in place.
//!
//! Same function as [`Mlp::forward`]; only the order of the additions differs, so outputs agree
//! to float rounding (tested against it for every architecture and several batch sizes).

use crate::network::{Activation, Mlp, MlpSpec, MlpWeights, OutputActivation};

/// One dense layer, `weight` `(out, inp)` row-major as in the export.
#[derive(Debug, Clone, PartialEq)]
struct Dense {
    inp: usize,
    out: usize,
    weight: Vec<f32>,
    bias: Vec<f32>,
}

/// An MLP ready for inference: its weights as plain vectors, no autograd.
#[derive(Debug, Clone, PartialEq)]
pub struct MlpInference {
    spec: MlpSpec,
    layers: Vec<Dense>,
}

impl MlpInference {
    /// From plain weights, checking every name and shape against `w.spec`.
    pub fn from_weights(w: &MlpWeights) -> Result<Self, String> {
        let mut layers = Vec::new();
        for (i, (inp, out)) in w.spec.layer_dims().into_iter().enumerate() {
            let fetch = |name: String, shape: &[usize]| -> Result<Vec<f32>, String> {
                let (_, dims, values) =
                    w.tensors.iter().find(|(n, _, _)| *n == name).ok_or_else(|| format!("tensor `{name}` is missing"))?;
                if dims != shape || values.len() != shape.iter().product::<usize>() {
                    return Err(format!("tensor `{name}` has shape {dims:?} ({} values), expected {shape:?}", values.len()));
                }
                Ok(values.clone())
            };
            layers.push(Dense {
                inp,
                out,
                weight: fetch(format!("l{i}.weight"), &[out, inp])?,
                bias: fetch(format!("l{i}.bias"), &[out])?,
            });
        }
        Ok(Self { spec: w.spec.clone(), layers })
    }

    /// A copy of a candle network's current parameters.
    pub fn from_mlp(net: &Mlp) -> candle_core::Result<Self> {
        Self::from_weights(&net.to_weights()?).map_err(candle_core::Error::msg)
    }

    /// The weights as plain data (for checkpoints and exports).
    pub fn to_weights(&self) -> MlpWeights {
        let tensors = self
            .layers
            .iter()
            .enumerate()
            .flat_map(|(i, l)| {
                [(format!("l{i}.weight"), vec![l.out, l.inp], l.weight.clone()), (format!("l{i}.bias"), vec![l.out], l.bias.clone())]
            })
            .collect();
        MlpWeights { spec: self.spec.clone(), tensors }
    }

    /// The network's shape.
    pub fn spec(&self) -> &MlpSpec {
        &self.spec
    }

    /// `rows` inputs of `in_dim` values each (flat, row-major) to `rows` outputs of `out_dim`.
    pub fn forward(&self, x: &[f32], rows: usize) -> Result<Vec<f32>, String> {
        if x.len() != rows * self.spec.in_dim {
            return Err(format!("{} input values for {rows} rows of {}", x.len(), self.spec.in_dim));
        }
        let last = self.layers.len() - 1;
        let mut input = x.to_vec();
        let mut output = Vec::new();
        for (i, layer) in self.layers.iter().enumerate() {
            output.clear();
            output.resize(rows * layer.out, 0.0);
            dense(layer, &input, rows, &mut output);
            if i < last {
                activate(self.spec.activation, &mut output);
            } else if self.spec.output == OutputActivation::Tanh {
                output.iter_mut().for_each(|v| *v = v.tanh());
            }
            std::mem::swap(&mut input, &mut output);
        }
        Ok(input)
    }
}

/// A trained actor as a [`crate::controller::Controller`]: deterministic, one forward per batch.
#[derive(Debug, Clone)]
pub struct ActorPolicy {
    actor: MlpInference,
}

impl ActorPolicy {
    /// Wraps an actor.
    pub fn new(actor: MlpInference) -> Self {
        Self { actor }
    }

    /// The current parameters of a candle actor.
    pub fn from_mlp(net: &Mlp) -> candle_core::Result<Self> {
        Ok(Self::new(MlpInference::from_mlp(net)?))
    }

    /// From exported weights (names and shapes checked).
    pub fn from_weights(w: &MlpWeights) -> Result<Self, String> {
        Ok(Self::new(MlpInference::from_weights(w)?))
    }
}

impl crate::controller::Controller for ActorPolicy {
    fn act_batch(&mut self, envs: &[&crate::env::Env], obs: &[f32], actions: &mut [f32]) {
        // Observations come from the simulator, so they are of the declared size; a size
        // mismatch here would be a bug in this crate, not bad input.
        let out = self.actor.forward(obs, envs.len()).expect("actor forward on simulator observations");
        actions.copy_from_slice(&out);
    }
}

fn activate(act: Activation, v: &mut [f32]) {
    match act {
        Activation::Relu => v.iter_mut().for_each(|x| *x = x.max(0.0)),
        Activation::LeakyRelu => v.iter_mut().for_each(|x| *x = x.max(0.0) + 0.01 * x.min(0.0)),
        Activation::Tanh => v.iter_mut().for_each(|x| *x = x.tanh()),
    }
}

/// `y[r, o] = bias[o] + sum_k weight[o, k] x[r, k]` for every row `r` and output `o`.
fn dense(l: &Dense, x: &[f32], rows: usize, y: &mut [f32]) {
    assert!(x.len() == rows * l.inp && y.len() == rows * l.out && l.weight.len() == l.out * l.inp);
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the feature is present, and the lengths were checked above.
        unsafe { avx512::dense(l, x, rows, y) };
        return;
    }
    for r in 0..rows {
        let xr = &x[r * l.inp..(r + 1) * l.inp];
        for o in 0..l.out {
            let w = &l.weight[o * l.inp..(o + 1) * l.inp];
            y[r * l.out + o] = l.bias[o] + w.iter().zip(xr).map(|(a, b)| a * b).sum::<f32>();
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::Dense;
    use std::arch::x86_64::*;

    /// Rows per block: each weight load serves up to four inputs.
    const RB: usize = 4;

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn dense(l: &Dense, x: &[f32], rows: usize, y: &mut [f32]) {
        let mut r = 0;
        while r < rows {
            // Outputs per block: enough accumulators to keep the FMA units busy (eight chains
            // for a single row), few enough to stay in registers.
            match rows - r {
                1 => block_rows::<1, 8>(l, x, r, y),
                2 => block_rows::<2, 4>(l, x, r, y),
                3 => block_rows::<3, 4>(l, x, r, y),
                _ => block_rows::<RB, 4>(l, x, r, y),
            }
            r += RB.min(rows - r);
        }
    }

    /// Rows `r0 .. r0 + R` through every output, `O` outputs at a time.
    #[target_feature(enable = "avx512f")]
    unsafe fn block_rows<const R: usize, const O: usize>(l: &Dense, x: &[f32], r0: usize, y: &mut [f32]) {
        let mut o = 0;
        while o + O <= l.out {
            block::<R, O>(l, x, r0, o, y);
            o += O;
        }
        while o < l.out {
            block::<R, 1>(l, x, r0, o, y);
            o += 1;
        }
    }

    /// Outputs `o0 .. o0 + O` of rows `r0 .. r0 + R`: `O x R` accumulators over 16-wide chunks
    /// of the input, the last chunk masked.
    #[target_feature(enable = "avx512f")]
    unsafe fn block<const R: usize, const O: usize>(l: &Dense, x: &[f32], r0: usize, o0: usize, y: &mut [f32]) {
        let n = l.inp;
        let (xp, wp) = (x.as_ptr().add(r0 * n), l.weight.as_ptr().add(o0 * n));
        let mut acc = [[_mm512_setzero_ps(); R]; O];
        let mut k = 0;
        while k < n {
            let mask: __mmask16 = if n - k >= 16 { 0xffff } else { (1u16 << (n - k)) - 1 };
            let mut xs = [_mm512_setzero_ps(); R];
            for (r, v) in xs.iter_mut().enumerate() {
                *v = _mm512_maskz_loadu_ps(mask, xp.add(r * n + k));
            }
            for (oo, row) in acc.iter_mut().enumerate() {
                let w = _mm512_maskz_loadu_ps(mask, wp.add(oo * n + k));
                for (a, xv) in row.iter_mut().zip(&xs) {
                    *a = _mm512_fmadd_ps(w, *xv, *a);
                }
            }
            k += 16;
        }
        for (oo, row) in acc.iter().enumerate() {
            for (r, a) in row.iter().enumerate() {
                *y.get_unchecked_mut((r0 + r) * l.out + o0 + oo) = l.bias[o0 + oo] + _mm512_reduce_add_ps(*a);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::{act_batch, Architecture};
    use candle_core::Device;

    fn net(arch: Architecture, in_dim: usize, output: OutputActivation, seed: u64) -> Mlp {
        let (hidden, activation) = arch.spec();
        // A large output init so the tanh is not near-linear and every layer matters.
        Mlp::new(MlpSpec { in_dim, hidden, out_dim: 3, activation, output }, 0.5, seed, &Device::Cpu).unwrap()
    }

    fn inputs(n: usize) -> Vec<f32> {
        (0..n).map(|i| (i as f32 * 0.731).sin() * 3.0).collect()
    }

    #[test]
    fn matches_the_candle_forward_for_every_architecture_and_batch_size() {
        for arch in [Architecture::A1, Architecture::A2, Architecture::A3, Architecture::A4] {
            for (in_dim, output) in [(10, OutputActivation::Tanh), (29, OutputActivation::Linear), (16, OutputActivation::Tanh)] {
                let candle = net(arch, in_dim, output, 7);
                let fast = MlpInference::from_mlp(&candle).unwrap();
                for rows in [1, 2, 3, 4, 5, 17, 64] {
                    let x = inputs(rows * in_dim);
                    let want = act_batch(&candle, &x, rows).unwrap();
                    let got = fast.forward(&x, rows).unwrap();
                    assert_eq!(got.len(), want.len());
                    let scale = want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
                    for (g, w) in got.iter().zip(&want) {
                        assert!((g - w).abs() <= 2e-5 * scale, "{arch:?} in {in_dim} rows {rows}: {g} vs {w}");
                    }
                }
            }
        }
    }

    #[test]
    fn weights_round_trip_and_bad_shapes_are_named() {
        let candle = net(Architecture::A2, 10, OutputActivation::Tanh, 3);
        let w = candle.to_weights().unwrap();
        let fast = MlpInference::from_weights(&w).unwrap();
        assert_eq!(fast.to_weights(), w);
        let mut broken = w.clone();
        broken.tensors[2].2.pop();
        let err = MlpInference::from_weights(&broken).unwrap_err();
        assert!(err.contains("l1.weight"), "{err}");
        broken.tensors.remove(2);
        assert!(MlpInference::from_weights(&broken).unwrap_err().contains("missing"));
        let err = fast.forward(&[0.0; 9], 1).unwrap_err();
        assert!(err.contains("9 input values"), "{err}");
    }
}
