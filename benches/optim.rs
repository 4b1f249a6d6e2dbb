//! Optimizer, random fills and checkpoint I/O: `cargo bench --bench optim`.
//! Prints one line per case; names the adapter first.
use std::collections::BTreeMap;
use std::time::Instant;

use qemesh::gpu::Gpu;
use qemesh::nn::{checkpoint, AdamW, Ema};
use qemesh::ops::{self, random};
use qemesh::tensor::{Parameter, Tensor};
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

/// `count` parameters of `each` elements, each with a gradient (from Σ p ⊙ c).
fn params_with_grads(gpu: &Gpu, count: usize, each: usize) -> Vec<Parameter> {
    let params: Vec<Parameter> = (0..count)
        .map(|i| {
            Parameter::new(
                gpu,
                format!("p{i}"),
                &[each],
                &random_vec(i as u64, each, -1.0, 1.0),
            )
            .unwrap()
        })
        .collect();
    let mut loss: Option<Tensor> = None;
    for (i, p) in params.iter().enumerate() {
        let c = Tensor::from_slice(gpu, &[each], &random_vec(1000 + i as u64, each, -1.0, 1.0))
            .unwrap();
        let term = ops::sum_all(&ops::mul(&p.tensor(), &c).unwrap()).unwrap();
        loss = Some(match loss {
            Some(l) => ops::add(&l, &term).unwrap(),
            None => term,
        });
    }
    let grads = loss.unwrap().backward().unwrap();
    for p in &params {
        p.accumulate_grad(&grads).unwrap();
    }
    params
}

fn main() {
    let gpu = Gpu::new().unwrap_or_else(|e| panic!("{e}"));
    println!(
        "adapter: {} ({:?}, {:?})",
        gpu.info().name,
        gpu.info().backend,
        gpu.info().device_type
    );
    for (count, each, reps) in [(16usize, 1usize << 18, 5usize), (200, 1000, 20)] {
        let params = params_with_grads(&gpu, count, each);
        let refs: Vec<&Parameter> = params.iter().collect();
        let mut opt = AdamW::new(&refs).unwrap();
        let s = time(&gpu, reps, || opt.step(&refs).unwrap());
        // Per element: param, m, v read + written, grad read twice (norm, update).
        let bytes = (count * each * 32) as f64;
        println!(
            "AdamW step + clip, {count} params x {each}: {:.2} ms ({:.2} GB/s)",
            s * 1e3,
            bytes / s / 1e9
        );
        let mut ema = Ema::new(&refs, 0.999).unwrap();
        let s = time(&gpu, reps, || ema.update(&refs).unwrap());
        println!("EMA update, {count} params x {each}: {:.2} ms", s * 1e3);
    }
    let n = 1 << 22;
    let t = Tensor::empty(&gpu, &[n]).unwrap();
    let s = time(&gpu, 5, || random::normal_(&t, 7, 0).unwrap());
    println!(
        "normal fill 4M: {:.2} ms ({:.0} M values/s)",
        s * 1e3,
        n as f64 / s / 1e6
    );
    let s = time(&gpu, 5, || random::uniform_(&t, 7, 0).unwrap());
    println!(
        "uniform fill 4M: {:.2} ms ({:.0} M values/s)",
        s * 1e3,
        n as f64 / s / 1e6
    );
    let dir = std::env::temp_dir().join(format!("qemesh-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bench.safetensors");
    let params = params_with_grads(&gpu, 16, 1 << 18);
    let refs: Vec<&Parameter> = params.iter().collect();
    let meta = BTreeMap::from([("step".to_string(), "1".to_string())]);
    let mb = (16 << 18) as f64 * 4.0 / 1e6;
    let s = time(&gpu, 3, || {
        checkpoint::save_parameters(&path, &refs, "{}", &meta).unwrap()
    });
    println!(
        "checkpoint save 16 MB: {:.1} ms ({:.0} MB/s)",
        s * 1e3,
        mb / s
    );
    let s = time(&gpu, 3, || {
        checkpoint::load_parameters(&path, &refs, true).unwrap();
    });
    println!(
        "checkpoint load 16 MB: {:.1} ms ({:.0} MB/s)",
        s * 1e3,
        mb / s
    );
    let _ = std::fs::remove_dir_all(&dir);
}
