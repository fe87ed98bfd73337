//! Times the matrix kernels on the fused update's shapes: `cargo run --release -p crl-learner --example gemm_shapes`.
use std::time::Instant;

use crl_learner::sgemm::{matmul, Kernel, Operand, PackBuffer};

fn main() {
    let shapes = [(128usize, 400usize, 13usize), (128, 300, 400), (128, 200, 300), (300, 400, 128), (128, 400, 300)];
    let mut pack = PackBuffer::default();
    for kernel in [Kernel::Gemm, Kernel::Avx512] {
        let mut total = 0.0;
        for (m, n, k) in shapes {
            let a = vec![0.5f32; m * k];
            let b = vec![0.25f32; k * n];
            let mut c = vec![0.0f32; m * n];
            let reps = 2000;
            let t = Instant::now();
            for _ in 0..reps {
                matmul(kernel, &mut c, Operand::row_major(&a, m, k), Operand::row_major(&b, k, n), false, &mut pack);
            }
            let dt = t.elapsed().as_secs_f64() / reps as f64;
            total += dt;
            println!("{kernel:?} {m}x{n}x{k}: {:.1} us  {:.1} GFLOP/s", dt * 1e6, 2.0 * (m * n * k) as f64 / dt / 1e9);
        }
        println!("{kernel:?} total {:.1} us", total * 1e6);
    }
}
