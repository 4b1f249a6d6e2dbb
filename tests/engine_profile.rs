//! The per-kernel profiler (`Gpu::profile`): attribution to (family, entry) of two kernels
//! of known relative cost, the totals against the pass timestamps of `gpu_seconds`, query
//! sets beyond the first, the wall-clock fallback, and the errors.
//!
//! Its tests share one Gpu and a profile sees every dispatch recorded on it, so they take
//! a lock: a profile must not catch another test's dispatches.
use std::sync::Mutex;

use qemesh::gpu::{Arg, Gpu, Kernel, Launch, ProfileMethod, Workgroups};
use qemesh::tensor::Tensor;
use qemesh::testing::gpu;

static SERIAL: Mutex<()> = Mutex::new(());

const SPIN: &str = "
struct P { iters: u32, n: u32, pad0: u32, pad1: u32 }
@group(0) @binding(0) var<uniform> params: P;
@group(0) @binding(1) var<storage, read_write> out: array<f32>;

// A dependent FMA chain of params.iters steps per invocation: cost proportional to iters.
fn spin(i: u32) {
    if (i >= params.n) { return; }
    var a = f32(i) * 1e-6;
    var b = 1.0;
    for (var k = 0u; k < params.iters; k++) {
        a = fma(a, 0.999, 0.001);
        b = fma(b, 0.999, a);
    }
    out[i] = a + b;
}

@compute @workgroup_size(64)
fn spin_a(@builtin(global_invocation_id) gid: vec3<u32>) { spin(gid.x); }

@compute @workgroup_size(64)
fn spin_b(@builtin(global_invocation_id) gid: vec3<u32>) { spin(gid.x); }
";

static SPIN_KERNEL: Kernel = Kernel {
    family: "test_profile_spin",
    source: SPIN,
};
/// The same source under another family name, to check grouping by family.
static OTHER_KERNEL: Kernel = Kernel {
    family: "test_profile_other",
    source: SPIN,
};

const N: u32 = 4096;
/// Iterations of the light dispatch (a few ms on lavapipe); the heavy one does 4×.
const LIGHT: u32 = 1500;

fn spin(g: &Gpu, kernel: &Kernel, entry: &'static str, iters: u32, out: &Tensor) {
    g.launch(&Launch {
        kernel,
        entry,
        constants: &[],
        params: bytemuck::cast_slice(&[iters, N, 0, 0]),
        args: &[Arg::write(out.storage())],
        workgroups: Workgroups::Linear(N / 64),
    })
    .unwrap();
}

/// Light (spin_a) and heavy (spin_b, 4× the work) interleaved, so load on the machine hits
/// both alike; one cheap dispatch of the other family.
fn known_work(g: &Gpu, out: &Tensor) {
    for _ in 0..5 {
        spin(g, &SPIN_KERNEL, "spin_a", LIGHT, out);
        spin(g, &SPIN_KERNEL, "spin_b", 4 * LIGHT, out);
    }
    spin(g, &OTHER_KERNEL, "spin_a", 1, out);
}

fn warm(g: &Gpu, out: &Tensor) {
    spin(g, &SPIN_KERNEL, "spin_a", 1, out);
    spin(g, &SPIN_KERNEL, "spin_b", 1, out);
    spin(g, &OTHER_KERNEL, "spin_a", 1, out);
    g.sync().unwrap();
}

#[test]
fn timestamps_attribute_known_costs_and_add_up_to_the_pass_time() {
    let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let g = gpu();
    assert_eq!(
        g.profile_method(),
        ProfileMethod::Timestamps,
        "lavapipe has TIMESTAMP_QUERY_INSIDE_PASSES"
    );
    let out = Tensor::zeros(g, &[N as usize]).unwrap();
    warm(g, &out);
    let mut profile = None;
    let pass_seconds = g
        .gpu_seconds(|| {
            let ((), p) = g.profile(|| {
                known_work(g, &out);
                Ok(())
            })?;
            profile = Some(p);
            Ok(())
        })
        .unwrap()
        .expect("pass timestamps on this adapter");
    let p = profile.unwrap();
    assert_eq!(p.method, ProfileMethod::Timestamps);
    assert_eq!(p.dispatches(), 11);
    let row = |f: &str, e: &str| {
        p.kernels
            .iter()
            .find(|k| k.family == f && k.entry == e)
            .unwrap_or_else(|| panic!("no row for {f}::{e} in {p:?}"))
            .clone()
    };
    let (a, b) = (
        row("test_profile_spin", "spin_a"),
        row("test_profile_spin", "spin_b"),
    );
    assert_eq!((a.dispatches, b.dispatches), (5, 5));
    assert_eq!(row("test_profile_other", "spin_a").dispatches, 1);
    assert_eq!(p.kernels.len(), 3, "{p:?}");
    // The slowest first.
    assert!(
        p.kernels.windows(2).all(|w| w[0].seconds >= w[1].seconds),
        "rows not sorted slowest first: {p:?}"
    );
    // 4x the work per dispatch. The bounds are loose on purpose: on a CPU adapter shared
    // with other processes a dispatch's interval includes the time its threads wait.
    let ratio = b.seconds / a.seconds;
    assert!(
        (1.0..16.0).contains(&ratio),
        "heavy/light GPU time {ratio:.2}, want about 4 ({p:?})"
    );
    // Families: spin holds both entries; the one-iteration dispatch is far cheaper.
    let fam = p.families();
    assert_eq!(fam[0].family, "test_profile_spin");
    assert_eq!(fam[0].dispatches, 10);
    assert!((fam[0].seconds - a.seconds - b.seconds).abs() < 1e-12);
    assert!(p.family_seconds("test_profile_other") < a.seconds, "{p:?}");
    // Dispatch time is inside the passes' time and, for kernels this long, most of it.
    let total = p.total_seconds();
    assert!(
        total <= pass_seconds * 1.02 + 1e-4 && total >= 0.3 * pass_seconds,
        "dispatch sum {total:.4} s vs pass time {pass_seconds:.4} s"
    );
}

#[test]
fn dispatches_beyond_one_query_set_keep_their_order() {
    let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let g = gpu();
    let out = Tensor::zeros(g, &[N as usize]).unwrap();
    warm(g, &out);
    // 2048 dispatches fill the first query set; the heavy ones land in the second.
    let light = 2050;
    let ((), p) = g
        .profile(|| {
            for _ in 0..light {
                spin(g, &SPIN_KERNEL, "spin_a", 1, &out);
            }
            for _ in 0..3 {
                spin(g, &SPIN_KERNEL, "spin_b", 2 * LIGHT, &out);
            }
            Ok(())
        })
        .unwrap();
    let a = p.entry_seconds("test_profile_spin", "spin_a") / light as f64;
    let b = p.entry_seconds("test_profile_spin", "spin_b") / 3.0;
    assert_eq!(p.dispatches(), light as u64 + 3);
    // Misattributed by one query set, spin_b would read light times (b ≈ a). The heavy
    // kernel does 2·LIGHT times the work; a fixed per-dispatch cost inflates the light
    // ones under load (15.8× was measured with other processes on both cores), so the
    // bound is 5×, far from both 1× and the ideal.
    assert!(
        a > 0.0 && b > 5.0 * a,
        "mean light {a:.2e} s, mean heavy {b:.2e} s: the heavy dispatches after the first \
         query set must stay the heavy ones"
    );
}

#[test]
fn wall_clock_fallback_and_errors() {
    let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let g = gpu();
    let out = Tensor::zeros(g, &[N as usize]).unwrap();
    warm(g, &out);
    let ((), p) = g
        .profile_with(ProfileMethod::WallClock, || {
            known_work(g, &out);
            Ok(())
        })
        .unwrap();
    assert_eq!(p.method, ProfileMethod::WallClock);
    assert_eq!(p.dispatches(), 11);
    let ratio = p.entry_seconds("test_profile_spin", "spin_b")
        / p.entry_seconds("test_profile_spin", "spin_a");
    assert!(
        (1.5..10.0).contains(&ratio),
        "heavy/light wall time {ratio:.2}, want about 4 ({p:?})"
    );
    // The results are the kernels' own: profiling does not change what runs.
    let v = out.to_vec().unwrap();
    assert!(v.iter().all(|x| x.is_finite()));

    // Nothing recorded: an empty table.
    let ((), empty) = g.profile(|| Ok(())).unwrap();
    assert!(empty.kernels.is_empty() && empty.total_seconds() == 0.0);
    // Profiles do not nest, and the outer one still works after the refusal.
    let (inner, outer) = g
        .profile(|| {
            spin(g, &SPIN_KERNEL, "spin_a", 1, &out);
            Ok(g.profile(|| Ok(())).map(|_| ()))
        })
        .unwrap();
    let msg = inner.unwrap_err().to_string();
    assert!(msg.contains("already running"), "{msg}");
    assert_eq!(outer.dispatches(), 1);
    // A failing closure's error comes back and the profile is cleared.
    let err = g
        .profile(|| -> qemesh::Result<()> { Err(qemesh::Error::gpu("from the closure")) })
        .unwrap_err();
    assert!(err.to_string().contains("from the closure"));
    assert!(g.profile(|| Ok(())).is_ok());
}
