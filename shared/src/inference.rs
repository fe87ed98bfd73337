//! The actor's forward pass on plain `f32` slices: what workers, evaluations and policy queries
//! run. candle's forward allocates a tensor per operation and goes through a general matrix
//! product, which at batch 1 costs more than the arithmetic (the paper's actor is 742 KB of
//! weights, streamed from L2 once per call). Here each dense layer is one register-blocked pass
//! (AVX-512 when the processor has it, else AVX2 with FMA, else plain Rust: [`DenseKernel`]) with
//! the bias and activation applied in place.
//!
//! Same function as [`Mlp::forward`]; only the order of the additions differs, so outputs agree
//! to float rounding (tested against it for every architecture and several batch sizes).

use crate::network::{Activation, Mlp, MlpSpec, MlpWeights, OutputActivation};

/// One dense layer, `weight` `(out, inp)` row-major as in the export.
#[derive(Debug, Clone)]
struct Dense {
    inp: usize,
    out: usize,
    weight: Vec<f32>,
    bias: Vec<f32>,
    /// The same weights with the outputs along the vector lanes, for AVX2 at one row and from
    /// [`GROUPED_ROWS`] rows (see [`Dense::groups`]). Built at the first such call, not per
    /// layer made: training makes an actor per published policy, and its workers step 8 rows.
    groups: std::sync::OnceLock<Vec<f32>>,
    /// The weights rounded to f16 in blocks of 16-wide vectors for [`DenseKernel::Avx512Half`]
    /// and of 8-wide ones for [`DenseKernel::Avx2Half`] (see [`Dense::half`]), or `None` where
    /// one is beyond f16's range. Each built at its kernel's first call.
    half_x16: std::sync::OnceLock<Option<Vec<u16>>>,
    half_x8: std::sync::OnceLock<Option<Vec<u16>>>,
}

/// The weights and bias are the layer; `groups` is derived from them.
impl PartialEq for Dense {
    fn eq(&self, other: &Self) -> bool {
        (self.inp, self.out, &self.weight, &self.bias) == (other.inp, other.out, &other.weight, &other.bias)
    }
}

impl Dense {
    fn new(inp: usize, out: usize, weight: Vec<f32>, bias: Vec<f32>) -> Self {
        use std::sync::OnceLock;
        Self { inp, out, weight, bias, groups: OnceLock::new(), half_x16: OnceLock::new(), half_x8: OnceLock::new() }
    }

    /// The f16 copy for vectors of `lanes` (16 or 8) outputs: the outputs, padded to a multiple
    /// of `lanes`, in blocks of up to [`HALF_BLOCK_VECTORS`] vectors; each block is `inp` runs of
    /// its width, one per input, so the kernel streams it front to back. `None` where a weight
    /// does not [fit](Dense::fits_half): rounded, it would be inf and make every action NaN.
    ///
    /// # Safety
    /// The processor must support f16c.
    #[cfg(target_arch = "x86_64")]
    unsafe fn half(&self, lanes: usize) -> Option<&[u16]> {
        debug_assert!(lanes == 16 || lanes == 8);
        let cell = if lanes == 16 { &self.half_x16 } else { &self.half_x8 };
        // SAFETY: forwarded from the caller's contract.
        cell.get_or_init(|| self.fits_half().then(|| unsafe { self.round_to_half(lanes) })).as_deref()
    }

    /// Whether f16 holds every weight: none beyond its largest finite value, and none NaN.
    fn fits_half(&self) -> bool {
        self.weight.iter().all(|w| w.abs() <= HALF_MAX)
    }

    /// [`Dense::half`]'s copy, made.
    ///
    /// # Safety
    /// The processor must support f16c.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "f16c")]
    unsafe fn round_to_half(&self, lanes: usize) -> Vec<u16> {
        use std::arch::x86_64::*;
        let padded = self.out.div_ceil(lanes) * lanes;
        let block = lanes * HALF_BLOCK_VECTORS;
        // Zeros, which stay in the padding outputs.
        let mut half = vec![0u16; padded * self.inp];
        for b0 in (0..padded).step_by(block) {
            let width = (padded - b0).min(block);
            // Every block before this one is full, so this one starts at `b0 * inp`, and output
            // `o`'s weight for input `k` is at `k * width + o - b0` in it.
            let runs = &mut half[b0 * self.inp..(b0 + width) * self.inp];
            // Four inputs of each of the block's outputs at a time: the reads (four values of
            // each of up to 128 rows) and the four runs written stay within L1.
            for k0 in (0..self.inp).step_by(4) {
                let n = (self.inp - k0).min(4);
                for o in b0..(b0 + width).min(self.out) {
                    let src = &self.weight[o * self.inp + k0..o * self.inp + k0 + n];
                    let four = match n {
                        4 => _mm_loadu_ps(src.as_ptr()),
                        _ => {
                            let mut staged = [0.0f32; 4];
                            staged[..n].copy_from_slice(src);
                            _mm_loadu_ps(staged.as_ptr())
                        }
                    };
                    // Round to nearest, ties to even; the four land in the low 64 bits.
                    let rounded = _mm_cvtsi128_si64(_mm_cvtps_ph::<_MM_FROUND_TO_NEAREST_INT>(four)) as u64;
                    for j in 0..n {
                        runs[(k0 + j) * width + o - b0] = (rounded >> (16 * j)) as u16;
                    }
                }
            }
        }
        half
    }

    /// Group `g` (outputs `8g .. 8g + 8`, zero past `out`) is `inp` runs of 8, one per input.
    fn groups(&self) -> &[f32] {
        self.groups.get_or_init(|| {
            let mut groups = vec![0.0; self.out.div_ceil(8) * 8 * self.inp];
            // Group by group, so its writes stay within one cache-sized block.
            for (dst, rows) in groups.chunks_exact_mut(8 * self.inp).zip(self.weight.chunks(8 * self.inp)) {
                for (lane, row) in rows.chunks_exact(self.inp).enumerate() {
                    for (d, &w) in dst[lane..].iter_mut().step_by(8).zip(row) {
                        *d = w;
                    }
                }
            }
            groups
        })
    }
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
            layers.push(Dense::new(inp, out, fetch(format!("l{i}.weight"), &[out, inp])?, fetch(format!("l{i}.bias"), &[out])?));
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
        self.forward_with(DenseKernel::best(), x, rows)
    }

    /// [`Self::forward`] on a chosen kernel (the tests and the bench compare them); a kernel
    /// the processor lacks is refused.
    pub fn forward_with(&self, kernel: DenseKernel, x: &[f32], rows: usize) -> Result<Vec<f32>, String> {
        if !kernel.is_available() {
            return Err(format!("this processor cannot run the {kernel:?} kernel"));
        }
        if x.len() != rows * self.spec.in_dim {
            return Err(format!("{} input values for {rows} rows of {}", x.len(), self.spec.in_dim));
        }
        let last = self.layers.len() - 1;
        let mut input = x.to_vec();
        let mut output = Vec::new();
        for (i, layer) in self.layers.iter().enumerate() {
            output.clear();
            output.resize(rows * layer.out, 0.0);
            dense(kernel, layer, &input, rows, &mut output);
            if i < last {
                activate(self.spec.activation, &mut output);
            } else if self.spec.output == OutputActivation::Tanh {
                output.iter_mut().for_each(|v| *v = v.tanh());
            }
            std::mem::swap(&mut input, &mut output);
        }
        Ok(input)
    }

    /// The actions of `rows` observations: the forward pass, then for a multiple-choice actor
    /// each row's chosen candidate (`crate::action_heads`). What everything that acts calls.
    pub fn act(&self, x: &[f32], rows: usize) -> Result<Vec<f32>, String> {
        self.act_with(DenseKernel::best(), x, rows)
    }

    /// [`Self::act`] on a chosen kernel.
    pub fn act_with(&self, kernel: DenseKernel, x: &[f32], rows: usize) -> Result<Vec<f32>, String> {
        let heads = crate::action_heads::heads_for_width(self.spec.out_dim)?;
        Ok(crate::action_heads::select_actions(self.forward_with(kernel, x, rows)?, rows, heads))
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
        let out = self.actor.act(obs, envs.len()).expect("actor forward on simulator observations");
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

/// The code that runs a dense layer. All compute the same sums in different orders.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DenseKernel {
    /// 16-wide FMA, 4 outputs x up to 4 rows per block.
    Avx512,
    /// 8-wide FMA (AMD Zen 1-3 and Intel parts without AVX-512), 2 outputs x up to 4 rows per
    /// block, so accumulators and inputs fit the 16 registers.
    Avx2,
    /// Plain Rust, one dot product at a time: any processor.
    Scalar,
    /// 16-wide FMA over the weights rounded to f16 and widened in registers (F16C), one row at
    /// a time: half the bytes of f32 to read, which is what bounds a batch-1 forward. The
    /// rounding moves the outputs by about 1e-3 of their size (a committed actor's actions by at
    /// most 6.5e-3, docs/learner.md), so it is not in [`DenseKernel::ALL`] and never the
    /// default; workers use it when `worker.half_weights` asks.
    Avx512Half,
    /// [`DenseKernel::Avx512Half`] in 8-wide vectors (AVX2, FMA and F16C: AMD Zen). On Zen 3 the
    /// paper's actor in f16 (371 KB) fits a core's 512 KB L2, where the f32 one does not.
    Avx2Half,
}

impl DenseKernel {
    /// Every kernel over f32 weights, widest first: what [`DenseKernel::best`] chooses from.
    pub const ALL: [DenseKernel; 3] = [DenseKernel::Avx512, DenseKernel::Avx2, DenseKernel::Scalar];

    /// The kernels over f16 copies of the weights, widest first.
    pub const HALF: [DenseKernel; 2] = [DenseKernel::Avx512Half, DenseKernel::Avx2Half];

    /// [`DenseKernel::ALL`] then [`DenseKernel::HALF`]: every kernel there is.
    pub const EVERY: [DenseKernel; 5] =
        [DenseKernel::Avx512, DenseKernel::Avx2, DenseKernel::Scalar, DenseKernel::Avx512Half, DenseKernel::Avx2Half];

    /// Whether this processor can run it.
    pub fn is_available(self) -> bool {
        match self {
            #[cfg(target_arch = "x86_64")]
            DenseKernel::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            DenseKernel::Avx2 => std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"),
            #[cfg(target_arch = "x86_64")]
            DenseKernel::Avx512Half => std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("f16c"),
            #[cfg(target_arch = "x86_64")]
            DenseKernel::Avx2Half => DenseKernel::Avx2.is_available() && std::arch::is_x86_feature_detected!("f16c"),
            DenseKernel::Scalar => true,
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The widest this processor runs (detected once; the check is cached by `std`).
    pub fn best() -> Self {
        Self::ALL.into_iter().find(|k| k.is_available()).unwrap_or(DenseKernel::Scalar)
    }

    /// The widest f16-weight kernel this processor runs, if any.
    pub fn best_half() -> Option<Self> {
        Self::HALF.into_iter().find(|k| k.is_available())
    }
}

/// Vectors of outputs that the f16-weight kernels accumulate at once: enough chains to keep two
/// FMA units busy through their latency, few enough for AVX2's 16 registers.
const HALF_BLOCK_VECTORS: usize = 8;

/// f16's largest finite value. A layer with a weight beyond it runs in f32 under the
/// [`DenseKernel::HALF`] kernels; trained actors' weights stay far inside (the largest committed
/// one is about 8).
const HALF_MAX: f32 = 65504.0;

/// From this many rows the AVX2 kernel builds and uses the grouped copy of the weights. For the
/// paper's actor the copy costs about 150 us once, and each row after it saves about 6 us
/// (`cargo bench -p crl-learner --bench update`, docs/learner.md).
const GROUPED_ROWS: usize = 16;

/// `y[r, o] = bias[o] + sum_k weight[o, k] x[r, k]` for every row `r` and output `o`.
fn dense(kernel: DenseKernel, l: &Dense, x: &[f32], rows: usize, y: &mut [f32]) {
    assert!(x.len() == rows * l.inp && y.len() == rows * l.out && l.weight.len() == l.out * l.inp);
    assert!(kernel.is_available(), "{kernel:?} kernel on a processor without it");
    match kernel {
        // SAFETY: the features are present (checked above), and so are the lengths.
        #[cfg(target_arch = "x86_64")]
        DenseKernel::Avx512 => unsafe { avx512::dense(l, x, rows, y) },
        // A weight f16 cannot hold: this layer's sums on the f32 kernel of the same width
        // rather than inf.
        #[cfg(target_arch = "x86_64")]
        DenseKernel::Avx512Half => match unsafe { l.half(16) } {
            Some(half) => unsafe { avx512::dense_half(l, half, x, rows, y) },
            None => dense(DenseKernel::Avx512, l, x, rows, y),
        },
        #[cfg(target_arch = "x86_64")]
        DenseKernel::Avx2Half => match unsafe { l.half(8) } {
            Some(half) => unsafe { avx2::dense_half(l, half, x, rows, y) },
            None => dense(DenseKernel::Avx2, l, x, rows, y),
        },
        // The outputs along the lanes (no lanes summed) from the layer's grouped copy: one row
        // streams each weight once; many rows share each weight load four at a time. Between
        // them the row blocks read the weights as they are, so a training worker (8 rows, a new
        // actor every step) does not rebuild the copy every step.
        #[cfg(target_arch = "x86_64")]
        DenseKernel::Avx2 if rows == 1 => unsafe { avx2::dense_one(l, x, y) },
        #[cfg(target_arch = "x86_64")]
        DenseKernel::Avx2 if rows >= GROUPED_ROWS => unsafe { avx2::dense_rows(l, x, rows, y) },
        #[cfg(target_arch = "x86_64")]
        DenseKernel::Avx2 => unsafe { avx2::dense(l, x, rows, y) },
        _ => scalar_dense(l, x, rows, y),
    }
}

fn scalar_dense(l: &Dense, x: &[f32], rows: usize, y: &mut [f32]) {
    for r in 0..rows {
        let xr = &x[r * l.inp..(r + 1) * l.inp];
        for o in 0..l.out {
            let w = &l.weight[o * l.inp..(o + 1) * l.inp];
            y[r * l.out + o] = l.bias[o] + w.iter().zip(xr).map(|(a, b)| a * b).sum::<f32>();
        }
    }
}

/// The blocking both SIMD kernels share, written once: `dense` takes the rows up to four at a
/// time (each weight load serves every row of the block) and `block_rows` takes the outputs `O`
/// at a time, the remainder one by one; the module's own `block` does the sums. The bracket
/// gives `O` for blocks of 1, 2, 3 and 4 rows: enough accumulators to keep the FMA units busy (eight
/// chains for a single row), few enough that they and the row inputs stay in registers. A
/// macro, not a generic: a `#[target_feature]` function inlines only callees built with its
/// features, so the scaffold has to be compiled inside each feature set.
#[cfg(target_arch = "x86_64")]
macro_rules! blocked_dense {
    ($features:literal, [$o1:literal, $o2:literal, $o3:literal, $o4:literal]) => {
        /// Rows per block.
        const RB: usize = 4;

        #[target_feature(enable = $features)]
        pub(super) unsafe fn dense(l: &Dense, x: &[f32], rows: usize, y: &mut [f32]) {
            let mut r = 0;
            while r < rows {
                match rows - r {
                    1 => block_rows::<1, $o1>(l, x, r, y),
                    2 => block_rows::<2, $o2>(l, x, r, y),
                    3 => block_rows::<3, $o3>(l, x, r, y),
                    _ => block_rows::<RB, $o4>(l, x, r, y),
                }
                r += RB.min(rows - r);
            }
        }

        /// Rows `r0 .. r0 + R` through every output, `O` outputs at a time.
        #[target_feature(enable = $features)]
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
    };
}

/// The f16-weight kernels' walk, written once: row by row, block by block of
/// [`HALF_BLOCK_VECTORS`] vectors of `$lanes` outputs; the module's own `half_block` does the
/// sums. A macro for the reason [`blocked_dense`] is one.
#[cfg(target_arch = "x86_64")]
macro_rules! half_dense {
    ($features:literal, $lanes:literal) => {
        /// `y = x W^T + b` from the f16 copy ([`Dense::half`]).
        #[target_feature(enable = $features)]
        pub(super) unsafe fn dense_half(l: &Dense, half: &[u16], x: &[f32], rows: usize, y: &mut [f32]) {
            let vectors = l.out.div_ceil($lanes);
            for r in 0..rows {
                let (xr, yr) = (x.as_ptr().add(r * l.inp), y.as_mut_ptr().add(r * l.out));
                let mut v0 = 0;
                while v0 < vectors {
                    let block = half.as_ptr().add(v0 * $lanes * l.inp);
                    match (vectors - v0).min(super::HALF_BLOCK_VECTORS) {
                        8 => half_block::<8>(l, block, xr, v0, yr),
                        7 => half_block::<7>(l, block, xr, v0, yr),
                        6 => half_block::<6>(l, block, xr, v0, yr),
                        5 => half_block::<5>(l, block, xr, v0, yr),
                        4 => half_block::<4>(l, block, xr, v0, yr),
                        3 => half_block::<3>(l, block, xr, v0, yr),
                        2 => half_block::<2>(l, block, xr, v0, yr),
                        _ => half_block::<1>(l, block, xr, v0, yr),
                    }
                    v0 += super::HALF_BLOCK_VECTORS;
                }
            }
        }
    };
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::Dense;
    use std::arch::x86_64::*;

    blocked_dense!("avx512f", [8, 4, 4, 4]);

    half_dense!("avx512f,f16c", 16);

    /// Outputs `16 v0 .. 16 (v0 + V)` of one row: `V` accumulators over the block's `inp` runs.
    #[target_feature(enable = "avx512f,f16c")]
    unsafe fn half_block<const V: usize>(l: &Dense, block: *const u16, x: *const f32, v0: usize, y: *mut f32) {
        let mut acc = [_mm512_setzero_ps(); V];
        for k in 0..l.inp {
            let xv = _mm512_set1_ps(*x.add(k));
            let run = block.add(k * V * 16);
            for (i, a) in acc.iter_mut().enumerate() {
                let w = _mm512_cvtph_ps(_mm256_loadu_si256(run.add(16 * i) as *const __m256i));
                *a = _mm512_fmadd_ps(w, xv, *a);
            }
        }
        for (i, a) in acc.iter().enumerate() {
            let o = 16 * (v0 + i);
            let len = (l.out - o).min(16);
            let mask: __mmask16 = if len == 16 { 0xffff } else { (1u16 << len) - 1 };
            let b = _mm512_maskz_loadu_ps(mask, l.bias.as_ptr().add(o));
            _mm512_mask_storeu_ps(y.add(o), mask, _mm512_add_ps(*a, b));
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

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::Dense;
    use std::arch::x86_64::*;

    // 16 registers: `O x R` accumulators plus `R` inputs and a weight must fit.
    blocked_dense!("avx2,fma", [8, 4, 2, 2]);
    half_dense!("avx2,fma,f16c", 8);

    /// Outputs `8 v0 .. 8 (v0 + V)` of one row: `V` accumulators over the block's `inp` runs.
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn half_block<const V: usize>(l: &Dense, block: *const u16, x: *const f32, v0: usize, y: *mut f32) {
        let mut acc = [_mm256_setzero_ps(); V];
        for k in 0..l.inp {
            let xv = _mm256_set1_ps(*x.add(k));
            let run = block.add(k * V * 8);
            for (i, a) in acc.iter_mut().enumerate() {
                let w = _mm256_cvtph_ps(_mm_loadu_si128(run.add(8 * i) as *const __m128i));
                *a = _mm256_fmadd_ps(w, xv, *a);
            }
        }
        for (i, a) in acc.iter().enumerate() {
            let o = 8 * (v0 + i);
            let mut sums = [0.0f32; 8];
            _mm256_storeu_ps(sums.as_mut_ptr(), *a);
            // The padding lanes past `out` are dropped.
            for (j, s) in sums.iter().enumerate().take(l.out - o) {
                *y.add(o + j) = s + l.bias[o + j];
            }
        }
    }

    /// Eight values from `p`, or under `mask` (the tail chunk) when not `full`.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn load(p: *const f32, full: bool, mask: __m256i) -> __m256 {
        match full {
            true => _mm256_loadu_ps(p),
            false => _mm256_maskload_ps(p, mask),
        }
    }

    /// One row through the layer from its output groups ([`Dense::groups`]), 12 groups (96
    /// outputs) at a time: 12 accumulators, one broadcast input per step. The last groups run
    /// with the inputs split over several accumulator sets, so that the FMA chains stay many.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn dense_one(l: &Dense, x: &[f32], y: &mut [f32]) {
        let w = l.groups();
        let groups = l.out.div_ceil(8);
        let mut g = 0;
        while groups - g >= 12 {
            group_block::<12, 1>(l, w, x, g, y);
            g += 12;
        }
        let mut left = groups - g;
        while left > 0 {
            let v = match left {
                1 => group_block::<1, 12>(l, w, x, g, y),
                2 => group_block::<2, 6>(l, w, x, g, y),
                3 => group_block::<3, 4>(l, w, x, g, y),
                4 => group_block::<4, 3>(l, w, x, g, y),
                5 => group_block::<5, 2>(l, w, x, g, y),
                _ => group_block::<6, 2>(l, w, x, g, y),
            };
            g += v;
            left -= v;
        }
    }

    /// Output groups `g0 .. g0 + V` of one row from the layer's `groups`, the inputs taken `S`
    /// at a time into `S` sets of `V` accumulators; returns `V`.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn group_block<const V: usize, const S: usize>(l: &Dense, groups: &[f32], x: &[f32], g0: usize, y: &mut [f32]) -> usize {
        let n = l.inp;
        let base = groups.as_ptr().add(g0 * n * 8);
        let mut acc = [[_mm256_setzero_ps(); V]; S];
        let mut k = 0;
        while k + S <= n {
            for (s, set) in acc.iter_mut().enumerate() {
                let xv = _mm256_set1_ps(*x.get_unchecked(k + s));
                for (v, a) in set.iter_mut().enumerate() {
                    *a = _mm256_fmadd_ps(_mm256_loadu_ps(base.add(v * n * 8 + (k + s) * 8)), xv, *a);
                }
            }
            k += S;
        }
        for k in k..n {
            let xv = _mm256_set1_ps(*x.get_unchecked(k));
            for (v, a) in acc[0].iter_mut().enumerate() {
                *a = _mm256_fmadd_ps(_mm256_loadu_ps(base.add(v * n * 8 + k * 8)), xv, *a);
            }
        }
        let mut sums = [_mm256_setzero_ps(); V];
        for (v, sum) in sums.iter_mut().enumerate() {
            *sum = acc[1..].iter().fold(acc[0][v], |t, set| _mm256_add_ps(t, set[v]));
        }
        store_groups(l, &sums, g0, y);
        V
    }

    /// Several rows through the layer from its output groups. The groups go `V` at a
    /// time in the outer loop, so a block's weights stay in cache while every row passes
    /// through them; inside, the rows go four at a time: `4 x V` accumulators, each weight load
    /// serving four rows, one broadcast input per row and step, and no lanes summed.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn dense_rows(l: &Dense, x: &[f32], rows: usize, y: &mut [f32]) {
        let w = l.groups();
        let groups = l.out.div_ceil(8);
        let mut g = 0;
        while g < groups {
            g += match groups - g {
                1 => row_blocks::<1>(l, w, x, rows, g, y),
                _ => row_blocks::<2>(l, w, x, rows, g, y),
            };
        }
    }

    /// Output groups `g0 .. g0 + V` of every row, four rows at a time; returns `V`.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn row_blocks<const V: usize>(l: &Dense, groups: &[f32], x: &[f32], rows: usize, g0: usize, y: &mut [f32]) -> usize {
        let mut r = 0;
        while rows - r >= 4 {
            rows_block::<4, V>(l, groups, x, r, g0, y);
            r += 4;
        }
        match rows - r {
            3 => rows_block::<3, V>(l, groups, x, r, g0, y),
            2 => rows_block::<2, V>(l, groups, x, r, g0, y),
            1 => rows_block::<1, V>(l, groups, x, r, g0, y),
            _ => {}
        }
        V
    }

    /// Output groups `g0 .. g0 + V` of rows `r0 .. r0 + R`.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn rows_block<const R: usize, const V: usize>(l: &Dense, groups: &[f32], x: &[f32], r0: usize, g0: usize, y: &mut [f32]) {
        let n = l.inp;
        let (base, xp) = (groups.as_ptr().add(g0 * n * 8), x.as_ptr().add(r0 * n));
        let mut acc = [[_mm256_setzero_ps(); V]; R];
        for k in 0..n {
            let mut ws = [_mm256_setzero_ps(); V];
            for (v, wv) in ws.iter_mut().enumerate() {
                *wv = _mm256_loadu_ps(base.add(v * n * 8 + k * 8));
            }
            for (r, row) in acc.iter_mut().enumerate() {
                let xv = _mm256_set1_ps(*xp.add(r * n + k));
                for (a, wv) in row.iter_mut().zip(&ws) {
                    *a = _mm256_fmadd_ps(*wv, xv, *a);
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            store_groups(l, row, g0, &mut y[(r0 + r) * l.out..(r0 + r + 1) * l.out]);
        }
    }

    /// Output groups `g0 ..` of one row, `sums` plus the bias, into `y` (that row's outputs):
    /// the lanes past the layer's last output are zero weights and are dropped.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn store_groups(l: &Dense, sums: &[__m256], g0: usize, y: &mut [f32]) {
        for (v, sum) in sums.iter().enumerate() {
            let mut lanes = [0.0f32; 8];
            _mm256_storeu_ps(lanes.as_mut_ptr(), *sum);
            let o0 = (g0 + v) * 8;
            for (j, lane) in lanes.iter().enumerate().take(l.out.saturating_sub(o0)) {
                *y.get_unchecked_mut(o0 + j) = l.bias[o0 + j] + lane;
            }
        }
    }

    /// The sum of the eight lanes.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn sum_lanes(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps(s, s, 1)))
    }

    /// Outputs `o0 .. o0 + O` of rows `r0 .. r0 + R` over 8-wide chunks of the input, the last
    /// chunk loaded under a mask (lanes past the end read as zero).
    #[target_feature(enable = "avx2,fma")]
    unsafe fn block<const R: usize, const O: usize>(l: &Dense, x: &[f32], r0: usize, o0: usize, y: &mut [f32]) {
        let n = l.inp;
        let (xp, wp) = (x.as_ptr().add(r0 * n), l.weight.as_ptr().add(o0 * n));
        let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let mut acc = [[_mm256_setzero_ps(); R]; O];
        let mut k = 0;
        while k < n {
            let full = n - k >= 8;
            let mask = _mm256_cmpgt_epi32(_mm256_set1_epi32((n - k).min(8) as i32), lanes);
            let mut xs = [_mm256_setzero_ps(); R];
            for (r, v) in xs.iter_mut().enumerate() {
                *v = load(xp.add(r * n + k), full, mask);
            }
            for (oo, row) in acc.iter_mut().enumerate() {
                let w = load(wp.add(oo * n + k), full, mask);
                for (a, xv) in row.iter_mut().zip(&xs) {
                    *a = _mm256_fmadd_ps(w, *xv, *a);
                }
            }
            k += 8;
        }
        for (oo, row) in acc.iter().enumerate() {
            for (r, a) in row.iter().enumerate() {
                *y.get_unchecked_mut((r0 + r) * l.out + o0 + oo) = l.bias[o0 + oo] + sum_lanes(*a);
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

    /// Every kernel this processor runs (on an AVX-512 machine all three, on AVX2 two), on
    /// input sizes that leave every kind of tail chunk.
    #[test]
    fn matches_the_candle_forward_for_every_kernel_architecture_and_batch_size() {
        let kernels: Vec<DenseKernel> = DenseKernel::ALL.into_iter().filter(|k| k.is_available()).collect();
        assert!(kernels.contains(&DenseKernel::Scalar) && kernels.contains(&DenseKernel::best()));
        for arch in [Architecture::A1, Architecture::A2, Architecture::A3, Architecture::A4] {
            for (in_dim, output) in
                [(10, OutputActivation::Tanh), (29, OutputActivation::Linear), (16, OutputActivation::Tanh), (7, OutputActivation::Tanh)]
            {
                let candle = net(arch, in_dim, output, 7);
                let fast = MlpInference::from_mlp(&candle).unwrap();
                for rows in [1, 2, 3, 4, 5, 17, 64] {
                    let x = inputs(rows * in_dim);
                    let want = act_batch(&candle, &x, rows).unwrap();
                    for &kernel in &kernels {
                        let got = fast.forward_with(kernel, &x, rows).unwrap();
                        assert_eq!(got.len(), want.len());
                        let scale = want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
                        for (g, w) in got.iter().zip(&want) {
                            assert!((g - w).abs() <= 2e-5 * scale, "{kernel:?} {arch:?} in {in_dim} rows {rows}: {g} vs {w}");
                        }
                    }
                }
            }
        }
    }

    /// Every width of layer, so the grouped AVX2 paths meet each way their output groups end
    /// (the one-row path: 1 to 11 groups after the blocks of 12; the many-row path: 1 or 2
    /// after the blocks of 2, and 1 to 3 rows after the blocks of 4; partial last groups) and
    /// short inputs.
    #[test]
    fn every_layer_width_gives_the_plain_sums_on_every_kernel() {
        for inp in [1, 2, 5, 13, 29] {
            for out in 1..=130 {
                let weight = inputs(out * inp).iter().map(|v| v * 0.1).collect();
                let l = Dense::new(inp, out, weight, inputs(out + 3)[3..].to_vec());
                for rows in [1, 2, 5, GROUPED_ROWS, GROUPED_ROWS + 1, GROUPED_ROWS + 2, GROUPED_ROWS + 3] {
                    let x = inputs(rows * inp + 1)[1..].to_vec();
                    let mut want = vec![0.0; rows * out];
                    scalar_dense(&l, &x, rows, &mut want);
                    for kernel in DenseKernel::ALL.into_iter().filter(|k| k.is_available()) {
                        let mut got = vec![f32::NAN; rows * out];
                        dense(kernel, &l, &x, rows, &mut got);
                        for (o, (g, w)) in got.iter().zip(&want).enumerate() {
                            assert!(
                                (g - w).abs() <= 1e-5 * (1.0 + w.abs()),
                                "{kernel:?} inp {inp} out {out} rows {rows} [{o}]: {g} vs {w}"
                            );
                        }
                    }
                }
            }
        }
    }

    /// The f16 kernels available here, each with the f32 kernel on the same vectors.
    fn half_kernels() -> Vec<(DenseKernel, DenseKernel)> {
        let twins = [(DenseKernel::Avx512Half, DenseKernel::Avx512), (DenseKernel::Avx2Half, DenseKernel::Avx2)];
        let here: Vec<_> = twins.into_iter().filter(|(half, _)| half.is_available()).collect();
        if here.is_empty() {
            eprintln!("no f16 kernel here: this processor lacks f16c or both avx512f and avx2 with fma");
        }
        here
    }

    /// The f16 copies' layouts on widths each side of their 8- and 16-output vectors and 64- and
    /// 128-output blocks: each output is the f32 sum within the bound the weights' rounding allows
    /// (half an f16 unit, 2^-11 relative, per weight), so a misplaced weight fails by far more.
    #[test]
    fn half_weights_give_the_f32_sums_within_their_rounding() {
        for (kernel, _) in half_kernels() {
            for inp in [1, 7, 16, 29, 300] {
                for out in [1, 3, 7, 8, 9, 15, 16, 17, 63, 64, 65, 100, 127, 128, 129, 200, 300, 400, 401] {
                    let weight: Vec<f32> = inputs(out * inp).iter().map(|v| v * 0.1).collect();
                    let l = Dense::new(inp, out, weight.clone(), inputs(out + 3)[3..].to_vec());
                    for rows in [1, 2, 5] {
                        let x = inputs(rows * inp + 1)[1..].to_vec();
                        let mut want = vec![0.0; rows * out];
                        scalar_dense(&l, &x, rows, &mut want);
                        let mut got = vec![f32::NAN; rows * out];
                        dense(kernel, &l, &x, rows, &mut got);
                        for (idx, (g, w)) in got.iter().zip(&want).enumerate() {
                            let (r, o) = (idx / out, idx % out);
                            let mass: f32 = (0..inp).map(|k| (weight[o * inp + k] * x[r * inp + k]).abs()).sum();
                            let bound = mass * 2f32.powi(-11) + 1e-5 * (1.0 + w.abs());
                            assert!(
                                (g - w).abs() <= bound,
                                "{kernel:?} inp {inp} out {out} rows {rows} [{idx}]: {g} vs {w} (bound {bound})"
                            );
                        }
                    }
                }
            }
        }
    }

    /// A weight beyond f16's range would round to inf and every action to NaN; such a layer
    /// stays in f32, so its sums are the f32 kernel's exactly.
    #[test]
    fn weights_beyond_half_range_keep_their_layer_in_f32() {
        let mut weight: Vec<f32> = inputs(40 * 29).iter().map(|v| v * 0.1).collect();
        let inside = Dense::new(29, 40, weight.clone(), vec![0.0; 40]);
        assert!(inside.fits_half());
        weight[7] = HALF_MAX;
        assert!(Dense::new(29, 40, weight.clone(), vec![0.0; 40]).fits_half(), "f16's largest value fits");
        for beyond in [-1.0e5, HALF_MAX * 1.001, f32::INFINITY, f32::NAN] {
            weight[7] = beyond;
            assert!(!Dense::new(29, 40, weight.clone(), vec![0.0; 40]).fits_half(), "{beyond} does not fit");
        }
        weight[7] = 1.0e5;
        let beyond = Dense::new(29, 40, weight, inputs(43)[3..].to_vec());
        let x = inputs(2 * 29 + 1)[1..].to_vec();
        for (half, full) in half_kernels() {
            let sums = |kernel, l: &Dense| {
                let mut y = vec![f32::NAN; 80];
                dense(kernel, l, &x, 2, &mut y);
                y
            };
            assert_eq!(sums(half, &beyond), sums(full, &beyond), "{half:?}");
            // The contrast: weights inside the range are rounded, so the sums move.
            assert_ne!(sums(half, &inside), sums(full, &inside), "{half:?}");
        }
    }

    /// What a worker on f16 weights does to the committed policies: along episodes that their
    /// f32 actor drives, every action on each f16 kernel is within 1e-2 of the f32 one (the
    /// largest seen was 5.0e-3, on hard; exploration noise is tens of times larger). A bound on
    /// use, not on the rounding: that is the layout test's (rounding toward zero here stays
    /// within it, at 9.2e-3).
    #[test]
    fn committed_policies_act_on_half_weights_within_1e_2_of_f32() {
        let here = half_kernels();
        if here.is_empty() {
            return;
        }
        let registry = crate::ScenarioRegistry::default();
        for file in ["easy", "medium", "hard", "easy-body", "medium-body", "hard-body"] {
            let path = format!("{}/../policies/{file}.safetensors", env!("CARGO_MANIFEST_DIR"));
            let exported = crate::export::ExportedActor::from_bytes(&std::fs::read(&path).unwrap()).unwrap();
            let actor = MlpInference::from_weights(&exported.weights).unwrap();
            let scenario = registry.get(&exported.scenario).unwrap().clone();
            let mut worst = 0.0f32;
            for seed in 0..4 {
                let mut env = crate::Env::new(exported.env.clone(), scenario.clone(), 7_000 + seed).unwrap();
                while !env.status().done() {
                    let obs = env.observation();
                    let action = actor.forward_with(DenseKernel::best(), &obs, 1).unwrap();
                    for &(half, _) in &here {
                        let rounded = actor.forward_with(half, &obs, 1).unwrap();
                        worst = action.iter().zip(&rounded).map(|(a, b)| (a - b).abs()).fold(worst, f32::max);
                    }
                    env.step(&action).unwrap();
                }
            }
            eprintln!("{file}: largest action difference {worst:.2e}");
            assert!(worst <= 1e-2, "{file}: f16 actions differ from f32 by {worst}");
        }
    }

    #[test]
    fn a_kernel_the_processor_lacks_is_refused() {
        let fast = MlpInference::from_mlp(&net(Architecture::A2, 10, OutputActivation::Tanh, 3)).unwrap();
        for kernel in DenseKernel::EVERY.into_iter().filter(|k| !k.is_available()) {
            let err = fast.forward_with(kernel, &[0.0; 10], 1).unwrap_err();
            assert!(err.contains("cannot run"), "{err}");
        }
        assert!(fast.forward_with(DenseKernel::Scalar, &[0.0; 10], 1).is_ok());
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
