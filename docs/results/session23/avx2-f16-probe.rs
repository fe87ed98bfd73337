// Throwaway: batch-1 actor forward (10-400-300-200-3) on AVX2+FMA, f32 vs f16 weights (F16C),
// blocked layout: blocks of 64 outputs padded to 8, each block `inp` runs of 64; with
// `--shared-layout`, session 22's AVX-512 layout (blocks of 128 padded to 16) read in 64-wide
// halves. rustc -O avx2-f16-probe.rs && ./avx2-f16-probe [--shared-layout]
use std::arch::x86_64::*;
use std::time::Instant;
const DIMS: [usize; 5] = [10, 400, 300, 200, 3];
struct L { inp: usize, out: usize, w32: Vec<f32>, w16: Vec<u16>, b: Vec<f32>, bw: usize, pad: usize }
fn blocked(w: &[f32], inp: usize, out: usize, bw: usize, pad: usize) -> Vec<f32> {
    let p = out.div_ceil(pad) * pad; let mut v = Vec::with_capacity(p * inp);
    for b0 in (0..p).step_by(bw) { let wd = (p - b0).min(bw);
        for k in 0..inp { for o in b0..b0 + wd { v.push(if o < out { w[o * inp + k] } else { 0.0 }); } } }
    v
}
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn to16(v: &[f32]) -> Vec<u16> { let mut o = vec![0u16; v.len()];
    for (c, d) in v.chunks_exact(8).zip(o.chunks_exact_mut(8)) {
        let h = _mm256_cvtps_ph::<{ _MM_FROUND_TO_NEAREST_INT }>(_mm256_loadu_ps(c.as_ptr()));
        _mm_storeu_si128(d.as_mut_ptr() as *mut __m128i, h); } o }
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn block<const H: bool, const V: usize>(l: &L, off: usize, rs: usize, b0: usize, x: &[f32], y: &mut [f32]) {
    let mut acc = [_mm256_setzero_ps(); V];
    for k in 0..l.inp { let xv = _mm256_set1_ps(*x.get_unchecked(k));
        for i in 0..V { let w = if H { _mm256_cvtph_ps(_mm_loadu_si128(l.w16.as_ptr().add(off + k * rs + 8 * i) as *const __m128i)) }
            else { _mm256_loadu_ps(l.w32.as_ptr().add(off + k * rs + 8 * i)) };
            acc[i] = _mm256_fmadd_ps(w, xv, acc[i]); } }
    for i in 0..V { _mm256_storeu_ps(y.as_mut_ptr().add(b0 + 8 * i), acc[i]); }
}
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn layer<const H: bool>(l: &L, x: &[f32], y: &mut [f32]) {
    let p = l.out.div_ceil(l.pad) * l.pad;
    for b0 in (0..p).step_by(l.bw) { let wd = (p - b0).min(l.bw); let off = b0 * l.inp;
        for s0 in (0..wd).step_by(64) { let sw = (wd - s0).min(64); let (o2, c) = (off + s0, b0 + s0);
        match sw / 8 { 8 => block::<H, 8>(l, o2, wd, c, x, y), 6 => block::<H, 6>(l, o2, wd, c, x, y), 5 => block::<H, 5>(l, o2, wd, c, x, y),
            4 => block::<H, 4>(l, o2, wd, c, x, y), 2 => block::<H, 2>(l, o2, wd, c, x, y), 1 => block::<H, 1>(l, o2, wd, c, x, y), v => panic!("{}", v) } } }
    for o in 0..l.out { y[o] += l.b[o]; }
}
fn fwd<const H: bool>(ls: &[L], x: &[f32]) -> Vec<f32> {
    let mut inp = x.to_vec();
    for (i, l) in ls.iter().enumerate() { let mut y = vec![0.0; l.out.div_ceil(l.pad) * l.pad]; unsafe { layer::<H>(l, &inp, &mut y) }; y.truncate(l.out);
        if i + 1 < ls.len() { y.iter_mut().for_each(|v| *v = v.max(0.0)) } else { y.iter_mut().for_each(|v| *v = v.tanh()) } inp = y; }
    inp
}
fn main() {
    let (bw, pad) = if std::env::args().any(|a| a == "--shared-layout") { (128, 16) } else { (64, 8) };
    let mut s = 0x1234u64; let mut r = || { s ^= s << 13; s ^= s >> 7; s ^= s << 17; (s >> 40) as f32 / (1u64 << 24) as f32 - 0.5 };
    let ls: Vec<L> = DIMS.windows(2).map(|d| { let (inp, out) = (d[0], d[1]); let w: Vec<f32> = (0..inp * out).map(|_| r() * 0.2).collect();
        let w32 = blocked(&w, inp, out, bw, pad); let w16 = unsafe { to16(&w32) }; L { inp, out, w32, w16, b: (0..out).map(|_| r() * 0.1).collect(), bw, pad } }).collect();
    let x: Vec<f32> = (0..10).map(|_| r()).collect();
    let (a, b) = (fwd::<false>(&ls, &x), fwd::<true>(&ls, &x));
    println!("max diff {:.2e}", a.iter().zip(&b).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max));
    for round in 0..5 { for h in [false, true] { let mut t = Vec::new();
        for _ in 0..2000 { let t0 = Instant::now(); std::hint::black_box(if h { fwd::<true>(&ls, std::hint::black_box(&x)) } else { fwd::<false>(&ls, std::hint::black_box(&x)) }); t.push(t0.elapsed().as_secs_f64() * 1e6); }
        t.sort_by(|p, q| p.partial_cmp(q).unwrap()); println!("round {round} {} median {:.2} us p10 {:.2}", if h { "f16" } else { "f32" }, t[t.len() / 2], t[t.len() / 10]); } }
}
