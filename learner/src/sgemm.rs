//! Single-precision matrix product for the fused update's shapes (batch 128, widths 200-400),
//! with an AVX-512 kernel where the processor has one and the `gemm` crate (candle's kernel)
//! elsewhere.
//!
//! Why: `gemm` reaches about 56 GFLOP/s on these shapes on the development machine, a third of
//! one core's AVX-512 peak. The kernel here packs the right operand into 48-column panels and
//! keeps an 8 x 48 block of the result in 24 vector registers while it streams over the inner
//! dimension: 24 fused multiply-adds per 3 loads and 8 broadcasts.
//! `tests::avx512_kernel_matches_gemm_on_every_shape_and_stride` pins it to `gemm`.

use crate::second_thread::SecondThread;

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

/// Proof that this processor has AVX-512F: only [`Avx512::detect`] makes one, so code that
/// holds one may run AVX-512 instructions without detecting again.
#[derive(Clone, Copy, Debug)]
struct Avx512(());

impl Avx512 {
    fn detect() -> Option<Self> {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f") {
            return Some(Self(()));
        }
        None
    }
}

/// Reused packing buffer whose panels start on a 64-byte boundary.
///
/// Why: a panel row is 48 floats, three 64-byte cache lines. In a plain `Vec<f32>` the rows sit
/// wherever the allocator puts them, and a row that does not start on a line boundary costs the
/// kernel a split load per vector (docs/results/session21/align-probe.log).
#[derive(Default, Debug)]
pub struct PackBuffer {
    storage: Vec<f32>,
    /// Where the panels start in `storage`: its first 64-byte boundary.
    offset: usize,
    /// Values of the last packing.
    len: usize,
}

/// Floats in one 64-byte cache line.
const LINE_FLOATS: usize = 16;

impl PackBuffer {
    /// The packed panels, `len` values from the first 64-byte boundary; values beyond what the
    /// last packing wrote are left as they were.
    fn resize(&mut self, len: usize) -> &mut [f32] {
        self.storage.resize(len + LINE_FLOATS - 1, 0.0);
        // Computed after the resize, which may have moved the storage. An f32 pointer is 4-byte
        // aligned, so the boundary is at most 15 floats in; should `align_offset` give up, the
        // panels start at 0, unaligned but still correct.
        let offset = self.storage.as_ptr().align_offset(64);
        self.offset = if offset < LINE_FLOATS { offset } else { 0 };
        self.len = len;
        &mut self.storage[self.offset..self.offset + len]
    }

    /// The panels of the last packing.
    fn panels(&self) -> &[f32] {
        &self.storage[self.offset..self.offset + self.len]
    }
}

/// A matrix-product engine: kernel, packing buffer and, optionally, a second thread.
///
/// With a second thread, a product big enough to pay for the hand-off is split by rows of the
/// result into two halves computed on two threads, with either kernel. Each element is computed
/// by the same code either way, so the split does not change a single bit of the result.
pub struct Matmul {
    /// The kernel.
    pub kernel: Kernel,
    pack: PackBuffer,
    /// The second thread's packing buffer.
    pack_second: PackBuffer,
    second: Option<SecondThread>,
}

/// Products below this many multiply-adds stay on one thread.
const SPLIT_MIN_MACS: usize = 100_000;

/// One product for [`Matmul::run_pair`]: `dst = [dst +] a b`.
pub struct Product<'d, 'a> {
    /// The result, `a.rows x b.cols` row-major.
    pub dst: &'d mut [f32],
    /// Left operand.
    pub a: Operand<'a>,
    /// Right operand.
    pub b: Operand<'a>,
    /// Add to `dst` instead of overwriting it.
    pub accumulate: bool,
}

impl Product<'_, '_> {
    fn macs(&self) -> usize {
        self.a.rows * self.b.cols * self.a.cols
    }
}

impl Matmul {
    /// An engine on `threads` threads: 1, or 2 and more for a second thread (a split uses two).
    pub fn new(kernel: Kernel, threads: usize) -> Self {
        let second = if threads > 1 { SecondThread::spawn() } else { None };
        Self { kernel, pack: PackBuffer::default(), pack_second: PackBuffer::default(), second }
    }

    /// Whether an `m x k` by `k x n` product runs on two threads.
    pub fn splits(&self, m: usize, n: usize, k: usize) -> bool {
        m >= 2 * MR && m * n * k >= SPLIT_MIN_MACS && self.second.is_some()
    }

    /// The second thread, lent to the update's elementwise passes (Adam, the soft update).
    pub fn second_thread(&mut self) -> Option<&mut SecondThread> {
        self.second.as_mut()
    }

    /// Two independent products. With a second thread and both big enough to be split, each
    /// runs whole on its own thread: one hand-off in place of two, and each right operand packed
    /// once in place of once per half. Otherwise they run one after the other, as [`Self::run`]
    /// runs each. Either way each product has the bits it has alone.
    pub fn run_pair(&mut self, here: Product<'_, '_>, helper: Product<'_, '_>) {
        let pairs = here.macs() >= SPLIT_MIN_MACS && helper.macs() >= SPLIT_MIN_MACS;
        match self.second.as_mut().filter(|_| pairs) {
            Some(second) => {
                let (kernel, pack, pack_second) = (self.kernel, &mut self.pack, &mut self.pack_second);
                second.join(
                    || matmul(kernel, helper.dst, helper.a, helper.b, helper.accumulate, pack_second),
                    || matmul(kernel, here.dst, here.a, here.b, here.accumulate, pack),
                );
            }
            None => {
                self.run(here.dst, here.a, here.b, here.accumulate);
                self.run(helper.dst, helper.a, helper.b, helper.accumulate);
            }
        }
    }

    /// `dst = [dst +] a b`.
    pub fn run(&mut self, dst: &mut [f32], a: Operand<'_>, b: Operand<'_>, accumulate: bool) {
        let (m, n, k) = (a.rows, b.cols, a.cols);
        if self.splits(m, n, k) {
            assert!(dst.len() >= m * n, "destination too short");
            // The top half is a whole number of `MR`-row tiles, so both halves tile exactly as
            // the undivided product does.
            let half = (m / 2).div_ceil(MR) * MR;
            let (top, bottom) = dst[..m * n].split_at_mut(half * n);
            let a_top = Operand { rows: half, ..a };
            let a_bottom = Operand { data: &a.data[half * a.row_stride..], rows: m - half, ..a };
            let second = self.second.as_mut().expect("a split implies a second thread");
            let (kernel, pack, pack_second) = (self.kernel, &mut self.pack, &mut self.pack_second);
            // Each thread packs its own copy of `b`'s panels. With one packing shared, two
            // threads took 10% less time than one on the update's products; with a packing per
            // thread, 26-31% less (AVX-512 kernel, `examples/gemm_shapes.rs`). Likely each core
            // then reads panels from its own cache.
            second
                .join(|| matmul(kernel, bottom, a_bottom, b, accumulate, pack_second), || matmul(kernel, top, a_top, b, accumulate, pack));
            return;
        }
        matmul(self.kernel, dst, a, b, accumulate, &mut self.pack);
    }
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
    let avx512 = if kernel == Kernel::Avx512 { Avx512::detect() } else { None };
    match avx512 {
        #[cfg(target_arch = "x86_64")]
        Some(cpu) => {
            pack_panels(b, pack, Some(cpu));
            // SAFETY: `cpu` proves avx512f; bounds are asserted at the top and the kernel reads
            // only a's first m rows and k columns, the packed panels it was given and dst's
            // first m*n entries.
            unsafe { avx512::matmul_packed(dst, a, pack.panels(), n, accumulate) }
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
///
/// With `avx512`, a transposed `b` is copied in AVX-512 register transposes; without, one value
/// at a time (the tests compare the two). Only x86-64 has that copy, hence the allow.
#[cfg_attr(not(target_arch = "x86_64"), allow(unused_variables))]
fn pack_panels(b: Operand<'_>, pack: &mut PackBuffer, avx512: Option<Avx512>) {
    let (k, n) = (b.rows, b.cols);
    let panels = n.div_ceil(NR);
    // Every value is overwritten below except the last panel's padding columns, zeroed there.
    let packed = pack.resize(panels * k * NR);
    for p in 0..panels {
        let j0 = p * NR;
        let width = NR.min(n - j0);
        let panel = &mut packed[p * k * NR..(p + 1) * k * NR];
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
            #[cfg(target_arch = "x86_64")]
            if let (1, Some(_)) = (b.row_stride, avx512) {
                // SAFETY: the `Avx512` proves avx512f; `matmul` asserted that b's last element
                // is in bounds, and the panel holds k rows of NR values.
                unsafe { avx512::pack_transposed(b, j0, width, panel) };
                continue;
            }
            pack_strided(b, 0, k, 0, width, j0, panel);
        }
    }
}

/// Rows `k0..k1` and panel columns `c0..width` of a panel, one value at a time.
fn pack_strided(b: Operand<'_>, k0: usize, k1: usize, c0: usize, width: usize, j0: usize, panel: &mut [f32]) {
    for kk in k0..k1 {
        for j in c0..width {
            panel[kk * NR + j] = b.at(kk, j0 + j);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{pack_strided, Operand, MR, NR};

    /// Packs columns `j0..j0 + width` of a `b` whose columns are contiguous (`row_stride == 1`,
    /// the forward's `W^T`) into `panel`, in 8 x 8 blocks transposed in registers.
    ///
    /// Why: read one value at a time with a row-length stride, this packing was 26% of the fused
    /// update on an AVX-512 machine (docs/results/session20/perf-fused.txt).
    ///
    /// # Safety
    /// The processor must support avx512f; b's last element must be in bounds, and `panel` must
    /// hold `b.rows * NR` values.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn pack_transposed(b: Operand<'_>, j0: usize, width: usize, panel: &mut [f32]) {
        debug_assert!(b.row_stride == 1 && width <= NR && panel.len() >= b.rows * NR);
        let (k, cs) = (b.rows, b.col_stride);
        let (k8, w8) = (k / 8 * 8, width / 8 * 8);
        let src = b.data.as_ptr();
        let out = panel.as_mut_ptr();
        for kb in (0..k8).step_by(8) {
            for jb in (0..w8).step_by(8) {
                // SAFETY: column j0 + jb + c < b.cols and rows kb..kb + 8 <= k, so each load
                // stays inside b; each store writes 8 of the panel's k * NR values.
                unsafe {
                    let col = |c: usize| _mm256_loadu_ps(src.add((j0 + jb + c) * cs + kb));
                    let rows = transpose8([col(0), col(1), col(2), col(3), col(4), col(5), col(6), col(7)]);
                    for (r, v) in rows.iter().enumerate() {
                        _mm256_storeu_ps(out.add((kb + r) * NR + jb), *v);
                    }
                }
            }
        }
        // The columns and rows left over from whole 8 x 8 blocks.
        pack_strided(b, 0, k8, w8, width, j0, panel);
        pack_strided(b, k8, k, 0, width, j0, panel);
    }

    /// The transpose of an 8 x 8 block held as 8 rows.
    #[target_feature(enable = "avx512f")]
    fn transpose8(r: [__m256; 8]) -> [__m256; 8] {
        // Interleave pairs of rows, then pairs of pairs, then swap 128-bit halves.
        let t = [
            _mm256_unpacklo_ps(r[0], r[1]),
            _mm256_unpackhi_ps(r[0], r[1]),
            _mm256_unpacklo_ps(r[2], r[3]),
            _mm256_unpackhi_ps(r[2], r[3]),
            _mm256_unpacklo_ps(r[4], r[5]),
            _mm256_unpackhi_ps(r[4], r[5]),
            _mm256_unpacklo_ps(r[6], r[7]),
            _mm256_unpackhi_ps(r[6], r[7]),
        ];
        let u = [
            _mm256_shuffle_ps::<0x44>(t[0], t[2]),
            _mm256_shuffle_ps::<0xEE>(t[0], t[2]),
            _mm256_shuffle_ps::<0x44>(t[1], t[3]),
            _mm256_shuffle_ps::<0xEE>(t[1], t[3]),
            _mm256_shuffle_ps::<0x44>(t[4], t[6]),
            _mm256_shuffle_ps::<0xEE>(t[4], t[6]),
            _mm256_shuffle_ps::<0x44>(t[5], t[7]),
            _mm256_shuffle_ps::<0xEE>(t[5], t[7]),
        ];
        [
            _mm256_permute2f128_ps::<0x20>(u[0], u[4]),
            _mm256_permute2f128_ps::<0x20>(u[1], u[5]),
            _mm256_permute2f128_ps::<0x20>(u[2], u[6]),
            _mm256_permute2f128_ps::<0x20>(u[3], u[7]),
            _mm256_permute2f128_ps::<0x31>(u[0], u[4]),
            _mm256_permute2f128_ps::<0x31>(u[1], u[5]),
            _mm256_permute2f128_ps::<0x31>(u[2], u[6]),
            _mm256_permute2f128_ps::<0x31>(u[3], u[7]),
        ]
    }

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
        let kernels = if best_kernel() == Kernel::Gemm { vec![Kernel::Gemm] } else { vec![Kernel::Gemm, best_kernel()] };
        for kernel in kernels {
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

    #[test]
    fn packing_a_transposed_operand_in_blocks_gives_the_values_one_at_a_time() {
        // Sizes on both sides of the 8 x 8 blocks and of the 48-column panels.
        // On a processor without AVX-512 only the one-at-a-time copy runs.
        for (&(k, n), avx512) in [(1, 1), (7, 9), (8, 8), (13, 50), (16, 48), (300, 400), (403, 300), (17, 3)]
            .iter()
            .flat_map(|shape| [(shape, None), (shape, Avx512::detect())])
        {
            let data: Vec<f32> = (0..k * n).map(|i| i as f32).collect();
            let b = Operand::row_major(&data, n, k).t();
            // A used buffer: whatever the packing does not overwrite stays NaN and fails below.
            let mut pack = PackBuffer { storage: vec![f32::NAN; 2 * k * NR + LINE_FLOATS], ..Default::default() };
            pack_panels(b, &mut pack, avx512);
            // Panel p, row kk, column j holds b(kk, p * NR + j), or zero past the last column.
            let panels = n.div_ceil(NR);
            assert_eq!(pack.panels().len(), panels * k * NR);
            assert_eq!(pack.panels().as_ptr() as usize % 64, 0, "{k}x{n}: panels not on a cache line");
            for (idx, v) in pack.panels().iter().enumerate() {
                let (p, kk, j) = (idx / (k * NR), idx / NR % k, idx % NR);
                let want = if p * NR + j < n { b.at(kk, p * NR + j) } else { 0.0 };
                assert!(*v == want, "{k}x{n} {avx512:?} panel {p} row {kk} col {j}: {v} vs {want}");
            }
        }
    }
}
