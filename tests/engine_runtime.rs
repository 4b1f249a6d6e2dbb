//! Runtime and autograd behaviour: errors instead of panics, dispatch folding, the embedded
//! constructor, buffer reuse ordering, no-grad, gradient accumulation, parameters.
use qemesh::gpu::{Arg, Gpu, Kernel, Launch, Workgroups};
use qemesh::ops::{self, elementwise as ew};
use qemesh::tensor::{self, Parameter, Tensor};
use qemesh::testing::{assert_close, gpu, random_vec};
use qemesh::{Error, GpuError};

#[test]
fn oversized_tensor_is_rejected_with_shape_bytes_and_limit() {
    let g = gpu();
    let cap = g.max_tensor_bytes();
    let n = (cap / 4 + 1) as usize;
    let err = Tensor::empty(g, &[n]).unwrap_err();
    let msg = err.to_string();
    assert!(err.gpu_error() == Some(GpuError::Limit), "{msg}");
    assert!(
        msg.contains(&format!("[{n}]"))
            && msg.contains(&format!("{}", n * 4))
            && msg.contains(&cap.to_string()),
        "{msg}"
    );
}

#[test]
fn unmatched_adapter_filter_names_the_variable() {
    let err = Gpu::with_adapter_filter(Some("no-such-adapter-qemesh")).unwrap_err();
    assert_eq!(err.gpu_error(), Some(GpuError::Unavailable), "{err}");
    let err = err.to_string();
    assert!(
        err.contains("QEMESH_ADAPTER") && err.contains("no-such-adapter-qemesh"),
        "{err}"
    );
}

static LINEAR_ID: Kernel = Kernel {
    family: "test_linear_id",
    source: "
struct P { n: u32, a: u32, b: u32, c: u32 }
@group(0) @binding(0) var<uniform> params: P;
@group(0) @binding(1) var<storage, read_write> out: array<f32>;
@compute @workgroup_size(1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = wid.x + wid.y * nwg.x + wid.z * nwg.x * nwg.y;
    if (i < params.n) { out[i] = f32(i); }
}",
};

#[test]
fn dispatches_over_65535_workgroups_are_folded() {
    let g = gpu();
    let n = 70_001usize;
    let out = Tensor::zeros(g, &[n]).unwrap();
    g.launch(&Launch {
        kernel: &LINEAR_ID,
        entry: "main",
        constants: &[],
        params: bytemuck::cast_slice(&[n as u32, 0, 0, 0]),
        args: &[Arg::write(out.storage())],
        workgroups: Workgroups::Linear(n as u32),
    })
    .unwrap();
    let want: Vec<f32> = (0..n).map(|i| i as f32).collect();
    assert_close(
        &out.to_vec().unwrap(),
        &want,
        0.0,
        0.0,
        "linear workgroup ids",
    );
    let too_big = Launch {
        kernel: &LINEAR_ID,
        entry: "main",
        constants: &[],
        params: bytemuck::cast_slice(&[1u32, 0, 0, 0]),
        args: &[Arg::write(out.storage())],
        workgroups: Workgroups::Grid([70_000, 1, 1]),
    };
    assert!(g.launch(&too_big).is_err());
}

static BROKEN: Kernel = Kernel {
    family: "test_broken",
    source: "fn main( { this is not wgsl",
};

#[test]
fn shader_errors_become_gpu_errors() {
    let g = gpu();
    let out = Tensor::zeros(g, &[4]).unwrap();
    let err = g
        .launch(&Launch {
            kernel: &BROKEN,
            entry: "main",
            constants: &[],
            params: &[0; 16],
            args: &[Arg::write(out.storage())],
            workgroups: Workgroups::Linear(1),
        })
        .unwrap_err();
    assert!(
        err.gpu_error() == Some(GpuError::Validation) && err.to_string().contains("test_broken"),
        "{err}"
    );
    // The device still works afterwards.
    assert_eq!(
        ops::sum_all(&Tensor::ones(g, &[9]).unwrap())
            .unwrap()
            .item()
            .unwrap(),
        9.0
    );
}

#[test]
fn embedded_device_reads_its_own_features_and_limits() {
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapter =
        pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions::default()))
            .expect("an adapter (CI has lavapipe)");
    // Default limits and no features: the Gpu must report those, not the adapter's.
    let (device, queue) =
        pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor::default())).unwrap();
    let g = Gpu::from_device(device, queue, adapter.get_info());
    assert_eq!(g.features(), wgpu::Features::empty());
    assert_eq!(
        g.limits().max_storage_buffer_binding_size,
        wgpu::Limits::default().max_storage_buffer_binding_size
    );
    let a = Tensor::from_slice(&g, &[3], &[1.0, 2.0, 3.0]).unwrap();
    let b = Tensor::from_slice(&g, &[1], &[0.5]).unwrap();
    assert_eq!(
        ops::mul(&a, &b).unwrap().to_vec().unwrap(),
        vec![0.5, 1.0, 1.5]
    );
}

#[test]
fn recycled_buffers_keep_pending_results_intact() {
    let g = gpu();
    let x0 = random_vec(5, 1001, -1.0, 1.0);
    let mut x = Tensor::from_slice(g, &[1001], &x0).unwrap();
    // 300 dispatches (several batches), each freeing its input for the next op to reuse.
    for _ in 0..300 {
        x = ew::add_scalar(&x, 0.5).unwrap();
    }
    let want: Vec<f32> = x0.iter().map(|v| v + 150.0).collect();
    assert_close(
        &x.to_vec().unwrap(),
        &want,
        1e-6,
        1e-4,
        "300 chained add_scalar",
    );
    // An upload into a just-freed buffer must not overtake the pending op that reads it.
    let a = Tensor::from_slice(g, &[1001], &x0).unwrap();
    let c = ew::mul_scalar(&a, 2.0).unwrap();
    drop(a);
    let d = Tensor::from_slice(g, &[1001], &vec![7.0; 1001]).unwrap();
    let want: Vec<f32> = x0.iter().map(|v| v * 2.0).collect();
    assert_close(
        &c.to_vec().unwrap(),
        &want,
        0.0,
        0.0,
        "pending op after upload",
    );
    assert!(d.to_vec().unwrap().iter().all(|&v| v == 7.0));
}

#[test]
fn no_grad_records_nothing() {
    let x = Tensor::ones(gpu(), &[3]).unwrap().requires_grad_leaf();
    {
        let _g = tensor::no_grad();
        assert!(!tensor::grad_enabled());
        let y = ew::exp(&x).unwrap();
        assert!(y.is_leaf() && !y.requires_grad());
    }
    assert!(tensor::grad_enabled());
    let y = ew::exp(&x).unwrap();
    assert!(!y.is_leaf() && y.requires_grad() && y.op_name() == Some("exp"));
}

#[test]
fn gradients_accumulate_over_uses_and_calls() {
    let g = gpu();
    let xs = [0.5f32, -1.0, 2.0, 3.0, -0.25];
    let p = Parameter::new(g, "x", &[5], &xs).unwrap();
    let loss_of = |p: &Parameter| {
        let x = p.tensor();
        // x used three times: d/dx Σ (x·x + x) = 2x + 1
        ops::sum_all(&ops::add(&ops::mul(&x, &x).unwrap(), &x).unwrap()).unwrap()
    };
    let grads = loss_of(&p).backward().unwrap();
    let want: Vec<f32> = xs.iter().map(|v| 2.0 * v + 1.0).collect();
    assert_close(
        &grads.get(&p.tensor()).unwrap().to_vec().unwrap(),
        &want,
        1e-6,
        1e-6,
        "grad of x*x + x",
    );
    p.accumulate_grad(&grads).unwrap();
    p.accumulate_grad(&loss_of(&p).backward().unwrap()).unwrap();
    let twice: Vec<f32> = want.iter().map(|v| 2.0 * v).collect();
    assert_close(
        &p.grad().unwrap().to_vec().unwrap(),
        &twice,
        1e-6,
        1e-6,
        "two micro-batches",
    );
    p.zero_grad();
    assert!(p.grad().is_none());
    assert_eq!(p.name(), "x");
    assert_eq!(p.id(), p.tensor().id(), "a parameter's id is stable");
    p.load(&[1.0; 5]).unwrap();
    assert_eq!(p.tensor().to_vec().unwrap(), vec![1.0; 5]);
    assert!(p.load(&[1.0; 4]).is_err());
    // Non-scalar losses are refused.
    assert!(matches!(p.tensor().backward(), Err(Error::Shape(_))));
}

#[test]
fn deep_graphs_backpropagate_and_drop_without_overflow() {
    let x = Tensor::from_slice(gpu(), &[2], &[1.0, 2.0])
        .unwrap()
        .requires_grad_leaf();
    let mut y = x.clone();
    for _ in 0..5000 {
        y = ew::mul_scalar(&y, 1.0).unwrap();
    }
    let grads = ops::sum_all(&y).unwrap().backward().unwrap();
    assert_eq!(grads.get(&x).unwrap().to_vec().unwrap(), vec![1.0, 1.0]);
}

static TRUSTED: Kernel = Kernel {
    family: "test_trusted_linear_id",
    source: LINEAR_ID.source,
};

#[test]
fn trusted_families_compile_without_runtime_checks_and_still_compute() {
    let g = gpu();
    // SAFETY: the kernel bounds-checks its only write against params.n = out's length.
    unsafe { g.trust_kernel_family("test_trusted_linear_id") };
    let out = Tensor::zeros(g, &[33]).unwrap();
    g.launch(&Launch {
        kernel: &TRUSTED,
        entry: "main",
        constants: &[],
        params: bytemuck::cast_slice(&[33u32, 0, 0, 0]),
        args: &[Arg::write(out.storage())],
        workgroups: Workgroups::Linear(40),
    })
    .unwrap();
    let want: Vec<f32> = (0..33).map(|i| i as f32).collect();
    assert_close(&out.to_vec().unwrap(), &want, 0.0, 0.0, "trusted kernel");
}

#[test]
fn derived_values_live_until_the_buffer_is_written() {
    // A value derived from a buffer's contents (conv3d's weight repacks) is kept until a
    // dispatch binds the buffer read-write or an upload writes it, and one computed before
    // a write that another thread recorded meanwhile is not kept at all.
    let g = gpu();
    let t = Tensor::from_slice(g, &[4], &[1.0, 2.0, 3.0, 4.0]).unwrap();
    let s = t.storage();
    let key = ("test", [1, 2, 3, 4]);
    assert_eq!(s.derived::<u32>(&key), None);
    let before = s.writes();
    s.set_derived(key, 7u32, before);
    assert_eq!(s.derived::<u32>(&key), Some(7));
    assert_eq!(
        s.derived::<u32>(&("other", [1, 2, 3, 4])),
        None,
        "another key"
    );
    // Reading the buffer keeps it; an in-place kernel writing it drops it.
    let _sum = ops::sum_all(&t).unwrap().item().unwrap();
    assert_eq!(s.derived::<u32>(&key), Some(7), "a read is no write");
    ops::optim::copy_into(&t, &Tensor::from_slice(g, &[4], &[5.0; 4]).unwrap()).unwrap();
    assert_eq!(s.writes(), before + 1);
    assert_eq!(s.derived::<u32>(&key), None, "a kernel wrote the buffer");
    // A value computed before that write is refused.
    s.set_derived(key, 8u32, before);
    assert_eq!(
        s.derived::<u32>(&key),
        None,
        "computed before the last write"
    );
    s.set_derived(key, 9u32, s.writes());
    assert_eq!(s.derived::<u32>(&key), Some(9));
    g.write(s, bytemuck::cast_slice(&[0.0f32; 4])).unwrap();
    assert_eq!(s.derived::<u32>(&key), None, "an upload wrote the buffer");
    s.set_derived(key, 10u32, s.writes());
    s.clear_derived();
    assert_eq!(s.derived::<u32>(&key), None, "cleared");
}
