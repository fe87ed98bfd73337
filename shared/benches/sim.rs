//! Simulator throughput on one core: forward kinematics alone, one environment instance, and a
//! vectorised batch. Prints medians over repeated timed blocks.
//!
//! Run: `cargo bench -p crl-shared --bench sim` (add `-- --quick` for a short run).

use std::hint::black_box;
use std::time::Instant;

use crl_shared::config::CollisionMode;
use crl_shared::kinematics::forward;
use crl_shared::vec_env::{VecEnv, VecStep};
use crl_shared::{Env, EnvConfig, ScenarioRegistry};

/// Median of `reps` timings of `f`, which performs `per_rep` operations; returns ops/s.
fn rate(reps: usize, per_rep: u64, mut f: impl FnMut()) -> f64 {
    f(); // warm-up
    let mut v: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            per_rep as f64 / t.elapsed().as_secs_f64()
        })
        .collect();
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// A fixed, cheap action sequence, so the policy costs nothing next to the simulator.
fn action(t: u64) -> [f32; 3] {
    let s = ((t % 64) as f32 / 32.0) - 1.0;
    [s, -s, 0.5 * s]
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let (reps, n) = if quick { (5, 200_000u64) } else { (15, 2_000_000u64) };
    let reg = ScenarioRegistry::default();
    let lengths = [0.1; 3];

    let fk = rate(reps, n, || {
        let mut acc = 0.0;
        for i in 0..n {
            let k = (i % 2000) as f64 * 0.01 - 4.0;
            acc += forward(black_box(&[k, 0.5 * k, -k]), &lengths).x;
        }
        black_box(acc);
    });
    println!("forward kinematics            {:>8.2} M calls/s  ({:.1} ns/call)", fk / 1e6, 1e9 / fk);

    for (scenario, collision) in [("easy", CollisionMode::Tip), ("hard", CollisionMode::Tip), ("easy", CollisionMode::Body)] {
        let cfg = EnvConfig { collision, observation: crl_shared::ObservationPreset::Rich, ..EnvConfig::default() };
        let s = reg.get(scenario).unwrap().clone();
        let mut env = Env::new(cfg.clone(), s.clone(), 1).unwrap();
        let mut obs = vec![0.0f32; env.obs_dim()];
        let mut seed = 1;
        let single = rate(reps, n, || {
            for t in 0..n {
                let out = env.step(&action(t)).unwrap();
                env.observe(&mut obs);
                if out.status.done() {
                    seed += 1;
                    env.reset(seed).unwrap();
                }
            }
            black_box(&obs);
        });
        let batch = 64;
        let mut v = VecEnv::new(&cfg, &s, batch, 1, 0).unwrap();
        let actions: Vec<f32> = (0..batch as u64).flat_map(action).collect();
        let mut out = VecStep::default();
        let steps = n / batch as u64;
        let vec_rate = rate(reps, steps * batch as u64, || {
            for _ in 0..steps {
                v.step(&actions, &mut out).unwrap();
            }
            black_box(&out);
        });
        let mode = format!("{scenario}, {collision:?} collision").to_lowercase();
        println!("env step, 1 instance ({mode:<22}) {:>6.2} M steps/s  ({:.0} ns/step)", single / 1e6, 1e9 / single);
        println!("env step, 64-batch  ({mode:<22}) {:>6.2} M steps/s  ({:.0} ns/step)", vec_rate / 1e6, 1e9 / vec_rate);
    }

    // The oracle's cost per episode: one grid solve (what a labelling worker pays per episode).
    let easy = reg.get("easy").unwrap().clone();
    let cfg = EnvConfig::default();
    for grid_step in [0.1, 0.2] {
        let oc = crl_shared::oracle::OracleConfig { grid_step, ..Default::default() };
        let mut seed = 0;
        let solves = if quick { 2 } else { 5 };
        let per_s = rate(3, solves, || {
            for _ in 0..solves {
                seed += 1;
                let env = Env::new(cfg.clone(), easy.clone(), seed).unwrap();
                black_box(crl_shared::oracle::GridOracle::solve(&cfg, env.episode(), oc));
            }
        });
        println!("oracle grid solve, step {grid_step:.1}    {:>8.1} ms/episode", 1e3 / per_s);
    }
}
