//! Engine overheads and memory-bound kernel throughput: `cargo bench --bench engine`.
//! Prints one line per case; names the adapter first.
use std::time::Instant;

use qemesh::gpu::Gpu;
use qemesh::ops::{self, elementwise as ew};
use qemesh::tensor::{no_grad, Tensor};
use qemesh::testing::random_vec;

fn time(gpu: &Gpu, reps: usize, mut f: impl FnMut()) -> f64 {
    f(); // warm-up: pipelines, pool
    gpu.sync().unwrap();
    let t = Instant::now();
    for _ in 0..reps {
        f();
    }
    gpu.sync().unwrap();
    t.elapsed().as_secs_f64() / reps as f64
}

fn main() {
    let gpu = Gpu::new().unwrap_or_else(|e| panic!("{e}"));
    println!(
        "adapter: {} ({:?}, {:?})",
        gpu.info().name,
        gpu.info().backend,
        gpu.info().device_type
    );
    let _g = no_grad();
    let small = Tensor::from_slice(&gpu, &[256], &random_vec(1, 256, -1.0, 1.0)).unwrap();
    let n_chain = 2000;
    let s = time(&gpu, 1, || {
        let mut x = small.clone();
        for _ in 0..n_chain {
            x = ew::add_scalar(&x, 1.0).unwrap();
        }
    });
    println!(
        "dispatch, batched: {:.1} us per dispatch",
        s / n_chain as f64 * 1e6
    );
    let s = time(&gpu, 1, || {
        let mut x = small.clone();
        for _ in 0..200 {
            x = ew::add_scalar(&x, 1.0).unwrap();
            gpu.flush().unwrap();
        }
    });
    println!(
        "dispatch, one submit each: {:.1} us per dispatch",
        s / 200.0 * 1e6
    );

    let n = 1 << 22;
    let a = Tensor::from_slice(&gpu, &[n], &random_vec(2, n, -1.0, 1.0)).unwrap();
    let b = Tensor::from_slice(&gpu, &[n], &random_vec(3, n, -1.0, 1.0)).unwrap();
    let gb = |bytes: usize, s: f64| bytes as f64 / s / 1e9;
    let s = time(&gpu, 5, || drop(ops::add(&a, &b).unwrap()));
    println!(
        "add 4M floats: {:.2} GB/s ({:.2} ms)",
        gb(12 * n, s),
        s * 1e3
    );
    let row = Tensor::from_slice(&gpu, &[2048], &random_vec(4, 2048, -1.0, 1.0)).unwrap();
    let a2 = ops::reshape(&a, &[2048, 2048]).unwrap();
    let s = time(&gpu, 5, || drop(ops::add(&a2, &row).unwrap()));
    println!(
        "add broadcast [2048,2048]+[2048]: {:.2} GB/s ({:.2} ms)",
        gb(8 * n, s),
        s * 1e3
    );
    let s = time(&gpu, 5, || drop(ew::silu(&a).unwrap()));
    println!(
        "silu 4M floats: {:.2} GB/s ({:.2} ms)",
        gb(8 * n, s),
        s * 1e3
    );
    let s = time(&gpu, 5, || drop(ops::sum_all(&a).unwrap()));
    println!(
        "sum_all 4M floats: {:.2} GB/s ({:.2} ms)",
        gb(4 * n, s),
        s * 1e3
    );
    let s = time(&gpu, 5, || drop(ops::sum(&a2, &[0], false).unwrap()));
    println!(
        "sum axis 0 of [2048,2048]: {:.2} GB/s ({:.2} ms)",
        gb(4 * n, s),
        s * 1e3
    );
    let a3 = ops::reshape(&a, &[64, 256, 256]).unwrap();
    let s = time(&gpu, 5, || drop(ops::permute(&a3, &[2, 1, 0]).unwrap()));
    println!(
        "permute [64,256,256] -> [256,256,64]: {:.2} GB/s ({:.2} ms)",
        gb(8 * n, s),
        s * 1e3
    );
}
