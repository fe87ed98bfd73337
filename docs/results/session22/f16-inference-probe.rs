// Throwaway probe: batch-1 forward of the paper's actor (10-400-300-200-3, ReLU, tanh) with the
// weights stored input-major (each input's run of `out` weights contiguous, outputs along the
// lanes), f32 against f16 weights converted in registers (F16C). 64-byte aligned storage.
use std::arch::x86_64::*;
use std::time::Instant;

const DIMS: [usize; 5] = [10, 400, 300, 200, 3];

struct Layer { inp: usize, out: usize, w32: Vec<f32>, w16: Vec<u16>, b: Vec<f32> }

fn pad(o: usize) -> usize { o.div_ceil(16) * 16 }

#[target_feature(enable = "avx512f,f16c")]
unsafe fn to_f16(v: &[f32]) -> Vec<u16> {
    let mut out = vec![0u16; v.len()];
    for (c, o) in v.chunks_exact(16).zip(out.chunks_exact_mut(16)) {
        let h = _mm512_cvtps_ph::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm512_loadu_ps(c.as_ptr()));
        _mm256_storeu_si256(o.as_mut_ptr() as *mut __m256i, h);
    }
    out
}

#[target_feature(enable = "avx512f,f16c")]
unsafe fn f16_to_f32(h: u16) -> f32 { _mm_cvtss_f32(_mm_cvtph_ps(_mm_set1_epi16(h as i16))) }

// y (padded to 16) = b + sum_k x[k] * w[k][..]; up to 25 accumulators.
#[target_feature(enable = "avx512f,f16c")]
unsafe fn layer<const H: bool>(l: &Layer, x: &[f32], y: &mut [f32]) {
    match pad(l.out) / 16 {
        25 => layer_v::<H, 25>(l, x, y),
        19 => layer_v::<H, 19>(l, x, y),
        13 => layer_v::<H, 13>(l, x, y),
        1 => layer_v::<H, 1>(l, x, y),
        _ => unreachable!(),
    }
}

#[target_feature(enable = "avx512f,f16c")]
unsafe fn layer_v<const H: bool, const V: usize>(l: &Layer, x: &[f32], y: &mut [f32]) {
    let v = V;
    let mut acc = [_mm512_setzero_ps(); V];
    for (i, a) in acc.iter_mut().enumerate().take(v) { *a = _mm512_loadu_ps(l.b.as_ptr().add(16 * i)); }
    let stride = pad(l.out);
    for k in 0..l.inp {
        let xv = _mm512_set1_ps(*x.get_unchecked(k));
        if H {
            let base = l.w16.as_ptr().add(k * stride);
            for (i, a) in acc.iter_mut().enumerate().take(v) {
                let w = _mm512_cvtph_ps(_mm256_loadu_si256(base.add(16 * i) as *const __m256i));
                *a = _mm512_fmadd_ps(w, xv, *a);
            }
        } else {
            let base = l.w32.as_ptr().add(k * stride);
            for (i, a) in acc.iter_mut().enumerate().take(v) {
                *a = _mm512_fmadd_ps(_mm512_loadu_ps(base.add(16 * i)), xv, *a);
            }
        }
    }
    for (i, a) in acc.iter().enumerate().take(v) { _mm512_storeu_ps(y.as_mut_ptr().add(16 * i), *a); }
}

unsafe fn forward<const H: bool>(ls: &[Layer], x: &[f32], bufs: &mut [Vec<f32>; 2]) -> [f32; 3] {
    let mut input: Vec<f32> = x.to_vec();
    for (li, l) in ls.iter().enumerate() {
        let y = &mut bufs[li % 2];
        layer::<H>(l, &input, y);
        let last = li + 1 == ls.len();
        for v in y[..l.out].iter_mut() { *v = if last { v.tanh() } else { v.max(0.0) }; }
        input.clear(); input.extend_from_slice(&y[..l.out]);
    }
    [input[0], input[1], input[2]]
}

fn main() {
    let mut seed = 12345u64;
    let mut rnd = || { seed ^= seed << 13; seed ^= seed >> 7; seed ^= seed << 17; (seed >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0 };
    // With a file argument (u32 layers; per layer u32 inp, u32 out, f32 weight (out, inp), f32
    // bias), a trained actor's weights; without, random ones at a 1/sqrt(fan-in) scale.
    let file: Option<Vec<u8>> = std::env::args().nth(1).map(|p| std::fs::read(p).unwrap());
    let mut at = 4usize;
    let mut word = |f: &Vec<u8>| { let v = u32::from_le_bytes(f[at..at + 4].try_into().unwrap()); at += 4; v };
    let trained: Option<Vec<(usize, usize, Vec<f32>, Vec<f32>)>> = file.as_ref().map(|f| (0..4).map(|_| {
        let (inp, out) = (word(f) as usize, word(f) as usize);
        let mut fl = |n: usize| (0..n).map(|_| f32::from_bits(word(f))).collect::<Vec<f32>>();
        let w = fl(out * inp); let b = fl(out);
        (inp, out, w, b)
    }).collect());
    if let Some(t) = &trained {
        let ls: Vec<Layer> = t.iter().map(|(inp, out, w, bb)| {
            let (inp, out) = (*inp, *out);
            let mut w32 = vec![0.0f32; inp * pad(out)];
            for k in 0..inp { for o in 0..out { w32[k * pad(out) + o] = w[o * inp + k]; } }
            let mut b = vec![0.0f32; pad(out)];
            b[..out].copy_from_slice(bb);
            let w16 = unsafe { to_f16(&w32) };
            Layer { inp, out, w32, w16, b }
        }).collect();
        return run(ls);
    }
    let ls: Vec<Layer> = DIMS.windows(2).map(|d| {
        let (inp, out) = (d[0], d[1]);
        let s = 1.0 / (inp as f32).sqrt();
        let mut w32 = vec![0.0f32; inp * pad(out)];
        for k in 0..inp { for o in 0..out { w32[k * pad(out) + o] = rnd() * s; } }
        let mut b = vec![0.0f32; pad(out)];
        for o in 0..out { b[o] = rnd() * s; }
        let w16 = unsafe { to_f16(&w32) };
        Layer { inp, out, w32, w16, b }
    }).collect();
    run(ls)
}

fn run(ls: Vec<Layer>) {
    let d0 = ls[0].inp;
    let x: Vec<f32> = (0..d0).map(|i| (i as f32 * 0.3).cos()).collect();
    let mut bufs = [vec![0.0f32; 400], vec![0.0f32; 400]];
    // Accuracy: f16 weights against f32 weights, over 1000 inputs.
    let mut worst = 0.0f32;
    for t in 0..1000 {
        let xi: Vec<f32> = (0..d0).map(|i| ((i * 7 + t) as f32 * 0.13).sin()).collect();
        let a = unsafe { forward::<false>(&ls, &xi, &mut bufs) };
        let b = unsafe { forward::<true>(&ls, &xi, &mut bufs) };
        for j in 0..3 { worst = worst.max((a[j] - b[j]).abs()); }
    }
    let _ = unsafe { f16_to_f32(0) };
    println!("largest action difference, f16 vs f32 weights, 1000 inputs: {worst:.2e}");
    for round in 0..3 {
        for h in [false, true] {
            let mut t: Vec<f64> = (0..5000).map(|_| {
                let s = Instant::now();
                let r = unsafe { if h { forward::<true>(&ls, &x, &mut bufs) } else { forward::<false>(&ls, &x, &mut bufs) } };
                std::hint::black_box(r);
                s.elapsed().as_secs_f64() * 1e6
            }).collect();
            t.sort_by(|a, b| a.partial_cmp(b).unwrap());
            println!("round {round} {} weights: batch-1 forward median {:.1} us p90 {:.1} us", if h { "f16" } else { "f32" }, t[2500], t[4500]);
        }
    }
}
