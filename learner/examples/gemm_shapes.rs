//! Times the matrix kernels on the fused update's shapes, on one thread and split over two:
//! `cargo run --release -p crl-learner --example gemm_shapes`.
use std::time::Instant;

use crl_learner::sgemm::{best_kernel, Kernel, Matmul, Operand};

fn main() {
    let shapes = [(128usize, 400usize, 13usize), (128, 300, 400), (128, 200, 300), (300, 400, 128), (128, 400, 300)];
    let kernels = if best_kernel() == Kernel::Gemm { vec![Kernel::Gemm] } else { vec![Kernel::Gemm, best_kernel()] };
    for kernel in kernels {
        for threads in [1, 2] {
            let mut mm = Matmul::new(kernel, threads);
            let mut total = 0.0;
            for (m, n, k) in shapes {
                let a = vec![0.5f32; m * k];
                let b = vec![0.25f32; k * n];
                let mut c = vec![0.0f32; m * n];
                let reps = 2000;
                let t = Instant::now();
                for _ in 0..reps {
                    mm.run(&mut c, Operand::row_major(&a, m, k), Operand::row_major(&b, k, n), false);
                }
                let dt = t.elapsed().as_secs_f64() / reps as f64;
                total += dt;
                println!(
                    "{kernel:?} {threads} thread(s) {m}x{n}x{k}: {:.1} us  {:.1} GFLOP/s",
                    dt * 1e6,
                    2.0 * (m * n * k) as f64 / dt / 1e9
                );
            }
            println!("{kernel:?} {threads} thread(s) total {:.1} us", total * 1e6);
        }
    }
}
