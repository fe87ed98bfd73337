//! Single-precision matrix product for the fused update's shapes (batch 128, widths 200-400),
//! with an AVX-512 kernel where the processor has one and the `gemm` crate (candle's kernel)
//! elsewhere.
//!
//! Why: `gemm` reaches about 56 GFLOP/s on these shapes on the development machine, a third of
//! one core's AVX-512 peak. The kernel here packs the right operand into 48-column panels and
//! keeps an 8 x 48 block of the result in 24 vector registers while it streams over the inner
//! dimension: 24 fused multiply-adds per 3 loads and 8 broadcasts.
//! `tests::avx512_kernel_matches_gemm_on_every_shape_and_stride` pins it to `gemm`.

/// A matrix operand: element `(i, j)` is `data[i * row_stride + j * col_stride]`.
#[derive(Clone, Copy, Debug)]
pub struct Operand<'a> {
    /// Backing slice.
    pub data: &'a [f32],
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// Distance between rows.
    pub row_stride: usize,
    /// Distance between columns.
    pub col_stride: usize,
}

impl<'a> Operand<'a> {
    /// A row-major `rows x cols` matrix.
    pub fn row_major(data: &'a [f32], rows: usize, cols: usize) -> Self {
        assert!(data.len() >= rows * cols, "operand slice too short");
        Self { data, rows, cols, row_stride: cols, col_stride: 1 }
    }
    /// The transpose (a view, no copy).
    pub fn t(self) -> Self {
        Self { rows: self.cols, cols: self.rows, row_stride: self.col_stride, col_stride: self.row_stride, ..self }
    }
    #[inline(always)]
    fn at(&self, i: usize, j: usize) -> f32 {
        self.data[i * self.row_stride + j * self.col_stride]
    }
    fn last_index(&self) -> usize {
        if self.rows == 0 || self.cols == 0 {
            0
        } else {
            (self.rows - 1) * self.row_stride + (self.cols - 1) * self.col_stride
        }
    }
}

/// Columns of one packed panel of the right operand.
const NR: usize = 48;
/// Rows of the result computed together.
const MR: usize = 8;

/// Which implementation [`matmul`] uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// The AVX-512 kernel of this module.
    Avx512,
    /// The `gemm` crate.
    Gemm,
}

/// The fastest kernel this processor supports.
pub fn best_kernel() -> Kernel {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        return Kernel::Avx512;
    }
    Kernel::Gemm
}

/// Reused packing buffer.
#[derive(Default, Debug)]
pub struct PackBuffer {
    packed: Vec<f32>,
}

/// A matrix-product engine: kernel, packing buffer and, optionally, a second thread.
///
/// With a pool, a product big enough to pay for the hand-off is split by rows of the result
/// into two halves computed on two threads, with either kernel. Each element is computed by the
/// same code either way, so the split does not change a single bit of the result.
pub struct Matmul {
    /// The kernel.
    pub kernel: Kernel,
    pack: PackBuffer,
    /// The second thread's packing buffer.
    pack_second: PackBuffer,
    pool: Option<rayon::ThreadPool>,
}

/// Products below this many multiply-adds stay on one thread.
const SPLIT_MIN_MACS: usize = 100_000;

impl Matmul {
    /// An engine with `threads` threads (1: no pool).
    pub fn new(kernel: Kernel, threads: usize) -> Self {
        let pool = (threads > 1).then(|| rayon::ThreadPoolBuilder::new().num_threads(threads).build().ok()).flatten();
        Self { kernel, pack: PackBuffer::default(), pack_second: PackBuffer::default(), pool }
    }

    /// Whether an `m x k` by `k x n` product runs on two threads.
    pub fn splits(&self, m: usize, n: usize, k: usize) -> bool {
        m >= 2 * MR && m * n * k >= SPLIT_MIN_MACS && self.pool.is_some()
    }

    /// `dst = [dst +] a b`.
    pub fn run(&mut self, dst: &mut [f32], a: Operand<'_>, b: Operand<'_>, accumulate: bool) {
        let (m, n, k) = (a.rows, b.cols, a.cols);
        let split = self.splits(m, n, k);
        if split && n > 0 && k > 0 {
            assert!(dst.len() >= m * n, "destination too short");
            let (top, bottom, a_top, a_bottom) = split_rows(dst, a, m, n);
            let pool = self.pool.as_ref().expect("split implies a pool");
            let (kernel, pack, pack_second) = (self.kernel, &mut self.pack, &mut self.pack_second);
            // Each thread packs its own copy of `b`'s panels. With one packing shared, two
            // threads took 10% less time than one on the update's products; with a packing per
            // thread, 26-31% less (AVX-512 kernel, `examples/gemm_shapes.rs`). Likely each core
            // then reads panels from its own cache.
            pool.join(|| matmul(kernel, top, a_top, b, accumulate, pack), || matmul(kernel, bottom, a_bottom, b, accumulate, pack_second));
            return;
        }
        matmul(self.kernel, dst, a, b, accumulate, &mut self.pack);
    }
}

/// The result's rows in two halves (the first a multiple of `MR` rows), with the rows of `a`
/// that make each.
fn split_rows<'d, 'a>(dst: &'d mut [f32], a: Operand<'a>, m: usize, n: usize) -> (&'d mut [f32], &'d mut [f32], Operand<'a>, Operand<'a>) {
    let half = (m / 2).div_ceil(MR) * MR;
    let (top, bottom) = dst[..m * n].split_at_mut(half * n);
    let a_top = Operand { rows: half, ..a };
    let a_bottom = Operand { data: &a.data[half * a.row_stride..], rows: m - half, ..a };
    (top, bottom, a_top, a_bottom)
}

/// `dst (a.rows x b.cols, row-major) = [dst +] a b` with the given kernel.
pub fn matmul(kernel: Kernel, dst: &mut [f32], a: Operand<'_>, b: Operand<'_>, accumulate: bool, pack: &mut PackBuffer) {
    assert_eq!(a.cols, b.rows, "inner dimensions differ");
    let (m, n, k) = (a.rows, b.cols, a.cols);
    assert!(dst.len() >= m * n, "destination too short");
    assert!(m == 0 || k == 0 || a.last_index() < a.data.len(), "left operand out of bounds");
    assert!(n == 0 || k == 0 || b.last_index() < b.data.len(), "right operand out of bounds");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].iter_mut().for_each(|v| *v = 0.0);
        }
        return;
    }
    match kernel {
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 if std::arch::is_x86_feature_detected!("avx512f") => {
            pack_panels(b, pack);
            // SAFETY: avx512f was detected just above; bounds are asserted at the top and the
            // kernel reads only a's first m rows and k columns, the packed panels it was given
            // and dst's first m*n entries.
            unsafe { avx512::matmul_packed(dst, a, &pack.packed, n, accumulate) }
        }
        _ => gemm_crate(dst, a, b, accumulate),
    }
}

fn gemm_crate(dst: &mut [f32], a: Operand<'_>, b: Operand<'_>, accumulate: bool) {
    // SAFETY: bounds of both operands and of dst are asserted in `matmul`; dst is a distinct
    // &mut so it aliases neither operand.
    unsafe {
        gemm::gemm(
            a.rows,
            b.cols,
            a.cols,
            dst.as_mut_ptr(),
            1,
            b.cols as isize,
            accumulate,
            a.data.as_ptr(),
            a.col_stride as isize,
            a.row_stride as isize,
            b.data.as_ptr(),
            b.col_stride as isize,
            b.row_stride as isize,
            if accumulate { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Packs `b` (k x n) into panels of `NR` columns, `[panel][k][NR]`, zero-padding the last.
fn pack_panels(b: Operand<'_>, pack: &mut PackBuffer) {
    let (k, n) = (b.rows, b.cols);
    let panels = n.div_ceil(NR);
    // Every value is overwritten below except the last panel's padding columns, zeroed there.
    pack.packed.resize(panels * k * NR, 0.0);
    for p in 0..panels {
        let j0 = p * NR;
        let width = NR.min(n - j0);
        let panel = &mut pack.packed[p * k * NR..(p + 1) * k * NR];
        if width < NR {
            for kk in 0..k {
                panel[kk * NR + width..(kk + 1) * NR].iter_mut().for_each(|v| *v = 0.0);
            }
        }
        if b.col_stride == 1 {
            for kk in 0..k {
                let src = &b.data[kk * b.row_stride + j0..kk * b.row_stride + j0 + width];
                panel[kk * NR..kk * NR + width].copy_from_slice(src);
            }
        } else {
            for kk in 0..k {
                for j in 0..width {
                    panel[kk * NR + j] = b.at(kk, j0 + j);
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{Operand, MR, NR};

    /// `dst = [dst +] a * B` with B pre-packed into `NR`-column panels.
    ///
    /// # Safety
    /// The processor must support avx512f; `a` must have `k = a.cols` columns in bounds, `packed`
    /// must hold `ceil(n / NR) * k * NR` values, `dst` at least `a.rows * n`.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn matmul_packed(dst: &mut [f32], a: Operand<'_>, packed: &[f32], n: usize, accumulate: bool) {
        let (m, k) = (a.rows, a.cols);
        let panels = n.div_ceil(NR);
        let mut i = 0;
        while i < m {
            let rows = MR.min(m - i);
            for p in 0..panels {
                let j0 = p * NR;
                let width = NR.min(n - j0);
                let panel = &packed[p * k * NR..(p + 1) * k * NR];
                // SAFETY: forwarded from the caller's contract; `tile` stays within row i..i+rows
                // and columns j0..j0+width of dst.
                unsafe { tile(dst, a, i, rows, panel, k, j0, width, n, accumulate) };
            }
            i += rows;
        }
    }

    /// One `rows x width` tile (rows <= 8, width <= 48) of the result.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile(
        dst: &mut [f32],
        a: Operand<'_>,
        i0: usize,
        rows: usize,
        panel: &[f32],
        k: usize,
        j0: usize,
        width: usize,
        n: usize,
        accumulate: bool,
    ) {
        let mut acc = [[_mm512_setzero_ps(); 3]; MR];
        let bp = panel.as_ptr();
        let ap = a.data.as_ptr();
        let (rs, cs) = (a.row_stride, a.col_stride);
        // The full tile gets its own copy of the loop: with the constant row count the compiler
        // unrolls it and keeps all 24 accumulators in registers; the partial-tile copy below
        // runs only on the last rows of a product.
        if rows == MR {
            for kk in 0..k {
                // SAFETY: kk < k and the panel holds k rows of NR values.
                let (b0, b1, b2) = unsafe {
                    let row = bp.add(kk * NR);
                    (_mm512_loadu_ps(row), _mm512_loadu_ps(row.add(16)), _mm512_loadu_ps(row.add(32)))
                };
                for r in 0..MR {
                    // SAFETY: row i0 + r < a.rows and kk < a.cols, in bounds by the caller.
                    let av = _mm512_set1_ps(unsafe { *ap.add((i0 + r) * rs + kk * cs) });
                    acc[r][0] = _mm512_fmadd_ps(av, b0, acc[r][0]);
                    acc[r][1] = _mm512_fmadd_ps(av, b1, acc[r][1]);
                    acc[r][2] = _mm512_fmadd_ps(av, b2, acc[r][2]);
                }
            }
        } else {
            for kk in 0..k {
                // SAFETY: as above.
                let (b0, b1, b2) = unsafe {
                    let row = bp.add(kk * NR);
                    (_mm512_loadu_ps(row), _mm512_loadu_ps(row.add(16)), _mm512_loadu_ps(row.add(32)))
                };
                for r in 0..rows {
                    // SAFETY: as above.
                    let av = _mm512_set1_ps(unsafe { *ap.add((i0 + r) * rs + kk * cs) });
                    acc[r][0] = _mm512_fmadd_ps(av, b0, acc[r][0]);
                    acc[r][1] = _mm512_fmadd_ps(av, b1, acc[r][1]);
                    acc[r][2] = _mm512_fmadd_ps(av, b2, acc[r][2]);
                }
            }
        }
        for r in 0..rows {
            let out = &mut dst[(i0 + r) * n + j0..(i0 + r) * n + j0 + width];
            for (c, v) in acc[r].iter().enumerate() {
                let start = c * 16;
                if start >= width {
                    break;
                }
                let len = (width - start).min(16);
                let mask: __mmask16 = if len == 16 { 0xFFFF } else { (1u16 << len) - 1 };
                // SAFETY: the mask limits the access to `len` values starting at `start`, all
                // inside `out`.
                unsafe {
                    let p = out.as_mut_ptr().add(start);
                    let val = if accumulate { _mm512_add_ps(_mm512_maskz_loadu_ps(mask, p), *v) } else { *v };
                    _mm512_mask_storeu_ps(p, mask, val);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(a: Operand<'_>, b: Operand<'_>) -> Vec<f64> {
        let mut out = vec![0.0f64; a.rows * b.cols];
        for i in 0..a.rows {
            for j in 0..b.cols {
                out[i * b.cols + j] = (0..a.cols).map(|k| a.at(i, k) as f64 * b.at(k, j) as f64).sum();
            }
        }
        out
    }

    #[test]
    fn a_product_split_over_two_threads_has_the_bits_of_one_thread() {
        let mut pack = PackBuffer::default();
        for kernel in [Kernel::Gemm, best_kernel()] {
            let mut two = Matmul::new(kernel, 2);
            // The update's shapes, and row counts that are not a multiple of MR.
            for &(m, n, k) in &[(128, 400, 13), (128, 300, 403), (400, 128, 300), (137, 300, 41), (17, 400, 300)] {
                assert!(two.splits(m, n, k), "{m}x{n}x{k} should split");
                let av: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
                let bv: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
                for (ta, tb) in [(false, false), (true, false), (false, true)] {
                    let a = if ta { Operand::row_major(&av, k, m).t() } else { Operand::row_major(&av, m, k) };
                    let b = if tb { Operand::row_major(&bv, n, k).t() } else { Operand::row_major(&bv, k, n) };
                    for accumulate in [false, true] {
                        let start: Vec<f32> = (0..m * n).map(|i| (i % 7) as f32).collect();
                        let (mut one_dst, mut two_dst) = (start.clone(), start);
                        matmul(kernel, &mut one_dst, a, b, accumulate, &mut pack);
                        two.run(&mut two_dst, a, b, accumulate);
                        assert!(one_dst == two_dst, "{kernel:?} {m}x{n}x{k} t=({ta},{tb}) acc={accumulate}");
                    }
                }
            }
        }
    }

    #[test]
    fn avx512_kernel_matches_gemm_on_every_shape_and_stride() {
        let mut pack = PackBuffer::default();
        for &(m, n, k) in &[(1, 1, 1), (8, 48, 5), (13, 50, 7), (128, 400, 13), (9, 97, 33), (400, 13, 128), (3, 300, 200), (128, 1, 200)] {
            let av: Vec<f32> = (0..m * k).map(|i| ((i * 7 % 13) as f32 - 6.0) * 0.1).collect();
            let bv: Vec<f32> = (0..k * n).map(|i| ((i * 5 % 11) as f32 - 5.0) * 0.1).collect();
            for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                let a = if ta { Operand::row_major(&av, k, m).t() } else { Operand::row_major(&av, m, k) };
                let b = if tb { Operand::row_major(&bv, n, k).t() } else { Operand::row_major(&bv, k, n) };
                let want = reference(a, b);
                let mut two = Matmul::new(best_kernel(), 2);
                for kernel in [Kernel::Gemm, best_kernel(), best_kernel()] {
                    for accumulate in [false, true] {
                        let mut dst = vec![1.0f32; m * n];
                        if kernel == Kernel::Gemm || !accumulate {
                            matmul(kernel, &mut dst, a, b, accumulate, &mut pack);
                        } else {
                            two.run(&mut dst, a, b, accumulate);
                        }
                        for (idx, (d, w)) in dst.iter().zip(&want).enumerate() {
                            let w = *w as f32 + if accumulate { 1.0 } else { 0.0 };
                            assert!(
                                (d - w).abs() < 1e-3 * (1.0 + w.abs()),
                                "{kernel:?} {m}x{n}x{k} t=({ta},{tb}) acc={accumulate} [{idx}]: {d} vs {w}"
                            );
                        }
                    }
                }
            }
        }
    }
}
