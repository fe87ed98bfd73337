//! Learner speed: one full DDPG update (target, critic step, actor step, soft update) with the
//! paper's networks at batch 128, beside its arithmetic at this processor's peak FMA rate; actor
//! inference at batch 1, 8 and 64, beside a plain pass over the actor's weights (the load a
//! batch-1 forward cannot avoid) and the same FMAs from registers (the arithmetic it cannot
//! avoid); and what publishing an actor to a worker costs.
//! Env steps/s: `cargo bench -p crl-shared --bench sim`.
//! Prints medians and p90 over timed repetitions.
//!
//! Run: `cargo bench -p crl-learner --bench update` (add `-- --quick` for a short run, or
//! `-- --fused-only [--threads N]` for the fused update's line alone).

use std::hint::black_box;
use std::time::Instant;

use crl_learner::ddpg::{Ddpg, DdpgConfig, UpdateKernel};
use crl_learner::replay::Batch;
use crl_shared::inference::{DenseKernel, MlpInference};
use crl_shared::network::{act_batch, MlpSpec};

// The allocator `crl` runs on (candle allocates a tensor per operation, so it matters).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn percentiles(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    (v[v.len() / 2], v[(v.len() * 9) / 10])
}

fn time_each(reps: usize, mut f: impl FnMut()) -> Vec<f64> {
    for _ in 0..reps.min(20) {
        f();
    }
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect()
}

/// Reference costs timed beside the real work: what a batch-1 forward cannot avoid, and the
/// arithmetic of one update at the processor's peak rate.
#[derive(Clone, Copy)]
enum Floor {
    /// One pass of fused multiply-adds over the weights in eight independent chains: the same
    /// bytes the forward must load, with none of its structure.
    WeightLoads,
    /// One FMA of the widest vector this processor has (`fma_lanes`) per `fma_lanes` weights, in
    /// twelve independent chains from registers with no memory access: the arithmetic alone,
    /// at the peak FMA rate. Where the weight pass takes longer than this, batch 1 is bound by
    /// the loads, not the FMA units.
    Arithmetic,
}

/// Lanes of the widest FMA this processor has: 16 with AVX-512, 8 with AVX2 and FMA, 0 without
/// (then there is no floor to time).
fn fma_lanes() -> usize {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return 16;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            return 8;
        }
    }
    0
}

/// `floor` for the weights `w` (`None` without AVX2 and FMA).
fn floor(floor: Floor, w: &[f32]) -> Option<f32> {
    #[cfg(target_arch = "x86_64")]
    {
        let lanes = fma_lanes();
        // SAFETY: each function runs only where `fma_lanes` detected its features.
        match floor {
            Floor::WeightLoads if lanes >= 8 => return Some(unsafe { weight_stream_avx2(w) }),
            Floor::Arithmetic if lanes == 16 => return Some(unsafe { fma_peak_avx512(w.len() / 16) }),
            Floor::Arithmetic if lanes == 8 => return Some(unsafe { fma_peak_avx2(w.len() / 8) }),
            _ => {}
        }
    }
    let _ = (floor, w);
    None
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn weight_stream_avx2(w: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let x = _mm256_set1_ps(1.0);
    let mut acc = [_mm256_setzero_ps(); 8];
    let chunks = w.chunks_exact(64);
    let tail: f32 = chunks.remainder().iter().sum();
    for c in chunks {
        for (i, a) in acc.iter_mut().enumerate() {
            *a = _mm256_fmadd_ps(_mm256_loadu_ps(c.as_ptr().add(8 * i)), x, *a);
        }
    }
    let mut out = [0.0f32; 8];
    for a in acc {
        let mut lanes = [0.0f32; 8];
        _mm256_storeu_ps(lanes.as_mut_ptr(), a);
        for (o, l) in out.iter_mut().zip(lanes) {
            *o += l;
        }
    }
    out.iter().sum::<f32>() + tail
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_peak_avx2(fmas: usize) -> f32 {
    use std::arch::x86_64::*;
    let x = _mm256_set1_ps(black_box(0.999));
    let y = _mm256_set1_ps(black_box(1e-3));
    let mut acc = [_mm256_setzero_ps(); 12];
    for _ in 0..fmas.div_ceil(12) {
        for a in acc.iter_mut() {
            *a = _mm256_fmadd_ps(*a, x, y);
        }
    }
    let mut lanes = [0.0f32; 8];
    let total = acc.iter().fold(_mm256_setzero_ps(), |s, a| _mm256_add_ps(s, *a));
    _mm256_storeu_ps(lanes.as_mut_ptr(), total);
    lanes.iter().sum()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma_peak_avx512(fmas: usize) -> f32 {
    use std::arch::x86_64::*;
    let x = _mm512_set1_ps(black_box(0.999));
    let y = _mm512_set1_ps(black_box(1e-3));
    let mut acc = [_mm512_setzero_ps(); 12];
    for _ in 0..fmas.div_ceil(12) {
        for a in acc.iter_mut() {
            *a = _mm512_fmadd_ps(*a, x, y);
        }
    }
    _mm512_reduce_add_ps(acc.iter().fold(_mm512_setzero_ps(), |s, a| _mm512_add_ps(s, *a)))
}

/// `rows` observations of the bench's fixed inputs.
fn observations(rows: usize, obs_dim: usize) -> Vec<f32> {
    (0..rows * obs_dim).map(|i| (i as f32 * 0.3).cos()).collect()
}

/// Multiply-adds per batch row of one DDPG update, counted from the two networks' layers:
/// forwards of the target actor and critic, the critic's forward and backward (weight
/// gradients, and input gradients below its first layer), the actor's forward, the critic's
/// forward and input gradients at the actor's action (only the action's columns of its first
/// layer), and the actor's weight and input gradients (below its first layer). Adam and the
/// soft update are elementwise and left out. Each multiply-add is one lane of an FMA.
fn update_macs_per_row(actor: &MlpSpec, critic: &MlpSpec, act_dim: usize) -> usize {
    let macs = |s: &MlpSpec| s.layer_dims().iter().map(|(i, o)| i * o).sum::<usize>();
    let first = |s: &MlpSpec| s.layer_dims()[0].0 * s.layer_dims()[0].1;
    let (a, c) = (macs(actor), macs(critic));
    let action_columns = act_dim * critic.layer_dims()[0].1;
    // target: a + c; critic step: c + c + (c - first); actor step: a + c + (c - first +
    // action columns) + a + (a - first).
    4 * a - first(actor) + 6 * c - 2 * first(critic) + action_columns
}

fn main() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let quick = std::env::args().any(|a| a == "--quick");
    let reps = if quick { 50 } else { 300 };
    let (obs_dim, act_dim, n) = (10, 3, 128);
    let batch = Batch {
        len: n,
        obs: (0..n * obs_dim).map(|i| (i as f32 * 0.37).sin()).collect(),
        actions: (0..n * act_dim).map(|i| (i as f32 * 0.11).cos()).collect(),
        rewards: (0..n).map(|i| -(i as f32) / n as f32).collect(),
        next_obs: (0..n * obs_dim).map(|i| (i as f32 * 0.41).sin()).collect(),
        discount: (0..n).map(|i| if i % 50 == 0 { 0.0 } else { 0.99 }).collect(),
        ..Batch::default()
    };
    // `--fused-only [--threads N]`: the fused update alone, one line in a few seconds, for
    // timing two builds run alternately many times (docs/learner.md, session 22).
    if std::env::args().any(|a| a == "--fused-only") {
        let args: Vec<String> = std::env::args().collect();
        let threads = match args.iter().position(|a| a == "--threads").map(|i| args.get(i + 1).and_then(|v| v.parse::<usize>().ok())) {
            None => 1,
            Some(Some(t)) if t >= 1 => t,
            Some(_) => {
                eprintln!("--threads takes a whole number of threads, 1 or more");
                std::process::exit(2);
            }
        };
        let mut agent = Ddpg::new(DdpgConfig { threads, ..DdpgConfig::default() }, obs_dim, act_dim, 0).unwrap();
        let (med, p90) = percentiles(time_each(200, || {
            black_box(agent.step(&batch).unwrap());
        }));
        println!("update Fused, {threads} thread(s) (paper nets, b=128)  median {:.2} ms  p90 {:.2} ms", med * 1e3, p90 * 1e3);
        return;
    }
    // The three updates take turns, a tenth of the repetitions at a time, so a noisy neighbour
    // on a shared machine slows all three alike and the ratios stay fair.
    let setups = [(UpdateKernel::Candle, 1), (UpdateKernel::Fused, 1), (UpdateKernel::Fused, 2)];
    let mut agents: Vec<Ddpg> = setups
        .iter()
        .map(|&(kernel, threads)| Ddpg::new(DdpgConfig { kernel, threads, ..DdpgConfig::default() }, obs_dim, act_dim, 0).unwrap())
        .collect();
    let mut times = vec![Vec::new(); setups.len()];
    for _ in 0..10 {
        for (agent, t) in agents.iter_mut().zip(&mut times) {
            t.extend(time_each(reps / 10, || {
                black_box(agent.step(&batch).unwrap());
            }));
        }
    }
    let mut medians = Vec::new();
    for ((kernel, threads), t) in setups.into_iter().zip(times) {
        let (med, p90) = percentiles(t);
        medians.push(med);
        println!(
            "update {kernel:?}, {threads} thread(s) (paper nets, b=128)  median {:.2} ms  p90 {:.2} ms  ({:.0} updates/s)",
            med * 1e3,
            p90 * 1e3,
            1.0 / med
        );
    }
    println!(
        "speed-up over candle in this run: fused 1 thread {:.2}x, fused 2 threads {:.2}x",
        medians[0] / medians[1],
        medians[0] / medians[2]
    );
    let agent = Ddpg::new(DdpgConfig::default(), obs_dim, act_dim, 0).unwrap();
    let plain = MlpInference::from_mlp(agent.actor()).unwrap();
    let all_weights: Vec<f32> = plain.to_weights().tensors.into_iter().flat_map(|(_, _, v)| v).collect();
    // The update's arithmetic at this processor's peak FMA rate, measured here from registers.
    if floor(Floor::Arithmetic, &all_weights).is_some() {
        let macs = n * update_macs_per_row(agent.actor().spec(), agent.critic().spec(), act_dim);
        let (t, _) = percentiles(time_each(reps, || {
            black_box(floor(Floor::Arithmetic, black_box(&all_weights)));
        }));
        let lanes = fma_lanes();
        let fma_rate = (all_weights.len() / lanes) as f64 / t;
        let floor_s = macs as f64 / lanes as f64 / fma_rate;
        println!(
            "arithmetic floor of one update: {:.1} M multiply-adds at {:.2} G {lanes}-lane FMAs/s (one core, from registers) = {:.2} ms; fused 1 thread at {:.0}% of it",
            macs as f64 / 1e6,
            fma_rate / 1e9,
            floor_s * 1e3,
            100.0 * floor_s / medians[1]
        );
    }
    // DAgger's update: the actor's regression step alone, at the default batch and at twice it
    // (half the updates per env step at the same samples per env step).
    for rows in [n, 2 * n] {
        let labels = Batch {
            len: rows,
            obs: (0..rows * obs_dim).map(|i| (i as f32 * 0.37).sin()).collect(),
            actions: (0..rows * act_dim).map(|i| (i as f32 * 0.11).cos()).collect(),
            ..Batch::default()
        };
        let mut agent = Ddpg::new(DdpgConfig::default(), obs_dim, act_dim, 0).unwrap();
        let (med, p90) = percentiles(time_each(reps, || {
            black_box(agent.behaviour_clone(&labels).unwrap());
        }));
        println!(
            "DAgger regression step (paper actor, b={rows})  median {:.2} ms  p90 {:.2} ms  ({:.1} us per row)",
            med * 1e3,
            p90 * 1e3,
            med * 1e6 / rows as f64
        );
    }
    for b in [1usize, 8, 64] {
        let obs = observations(b, obs_dim);
        // Interleaved, so all see the same machine: candle's forward, then the inference path on
        // every kernel this processor has (the default is the first).
        // Then the f16-weight kernels the workers may choose (`worker.half_weights`).
        let kernels: Vec<DenseKernel> = DenseKernel::EVERY.into_iter().filter(|k| k.is_available()).collect();
        let mut candle_times = Vec::new();
        let mut kernel_times = vec![Vec::new(); kernels.len()];
        let mut stream_times = Vec::new();
        let mut peak_times = Vec::new();
        for _ in 0..10 {
            if b == 1 && floor(Floor::WeightLoads, &all_weights).is_some() {
                stream_times.extend(time_each(reps, || {
                    black_box(floor(Floor::WeightLoads, black_box(&all_weights)));
                }));
                peak_times.extend(time_each(reps, || {
                    black_box(floor(Floor::Arithmetic, black_box(&all_weights)));
                }));
            }
            candle_times.extend(time_each(reps, || {
                black_box(act_batch(agent.actor(), &obs, b).unwrap());
            }));
            for (k, times) in kernels.iter().zip(&mut kernel_times) {
                times.extend(time_each(reps, || {
                    black_box(plain.forward_with(*k, &obs, b).unwrap());
                }));
            }
        }
        let (cm, cp) = percentiles(candle_times);
        println!("actor inference, batch {b:<3}  candle forward median {:.1} us  p90 {:.1} us", cm * 1e6, cp * 1e6);
        if !stream_times.is_empty() {
            let (sm, sp) = percentiles(stream_times);
            println!(
                "reference, batch 1        one FMA pass over the actor's {} KB of weights  median {:.1} us  p90 {:.1} us",
                all_weights.len() * 4 / 1000,
                sm * 1e6,
                sp * 1e6
            );
            let (fm, fp) = percentiles(peak_times);
            println!(
                "reference, batch 1        the same multiply-adds as {} {}-lane FMAs from registers, no loads  median {:.1} us  p90 {:.1} us",
                all_weights.len() / fma_lanes(),
                fma_lanes(),
                fm * 1e6,
                fp * 1e6
            );
        }
        for (k, times) in kernels.iter().zip(kernel_times) {
            let (pm, pp) = percentiles(times);
            let default = if *k == DenseKernel::best() { ", the default" } else { "" };
            println!(
                "actor inference, batch {b:<3}  MlpInference {k:?}{default}  median {:.1} us  p90 {:.1} us  ({:.2}x candle)",
                pm * 1e6,
                pp * 1e6,
                cm / pm
            );
        }
    }
    // What a published actor costs before its first step: the copy out of candle, then the
    // first forward at 8 rows (what a training worker runs: no grouped copy) and at 1 row (which
    // builds the grouped copy of the weights, `crl_shared::inference`). On the f16 kernel
    // (`worker.half_weights`) both first forwards build the f16 copy.
    let (copy, _) = percentiles(time_each(reps, || {
        black_box(MlpInference::from_mlp(agent.actor()).unwrap());
    }));
    for kernel in [Some(DenseKernel::best()), DenseKernel::best_half()].into_iter().flatten() {
        let first = [8, 1].map(|rows| {
            let obs = observations(rows, obs_dim);
            percentiles(time_each(reps, || {
                let fresh = MlpInference::from_mlp(agent.actor()).unwrap();
                black_box(fresh.forward_with(kernel, &obs, rows).unwrap());
            }))
            .0
        });
        println!(
            "publishing an actor        copy out of candle median {:.1} us; with its first {kernel:?} forward: batch 8 {:.1} us, batch 1 {:.1} us",
            copy * 1e6,
            first[0] * 1e6,
            first[1] * 1e6
        );
    }
}
