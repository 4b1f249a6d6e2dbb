//! Which kernel variant runs: the one place that turns an adapter's capabilities, the
//! environment switches and a problem's shape into a choice. The launchers ask the plan
//! functions of their family ([`super::matmul_plan::plan`], [`super::conv3d_plan`]) for a
//! launch plan, and the plan functions read only a [`Capabilities`] value, so that tests
//! check them without a GPU (`cargo test --lib plan`).
//!
//! # Environment switches
//! | variable | values | read by | what it chooses |
//! |---|---|---|---|
//! | `QEMESH_KERNELS` | `auto` (default), `register`, `tiled` | [`kernel_variants_from_env`], on a [`Gpu::new`] device's first plan | conv3d and matmul: register-blocked kernels on CPU adapters and workgroup-tiled ones elsewhere (`auto`), or one family everywhere |
//! | `QEMESH_SUBGROUPS` | `on` (default), `off` | [`subgroups_from_env`], likewise | whether the subgroup twins may run where [`subgroup_lanes_for`] finds a fixed subgroup size |
//! | `QEMESH_ATTENTION` | `auto` (default), `fused`, `matmul` | [`attention_from_env`], at every attention call | attention as fused kernels or as matmuls and a softmax |
//! | `QEMESH_LOG_GEMM` | set or unset | [`log_gemm`] | prints every matrix product as it launches (no choice) |
//!
//! A device made by [`Gpu::new`] follows the first two from its first plan on (they are
//! read then and kept); one made by [`Gpu::with_adapter_filter`] or [`Gpu::from_device`]
//! starts from the defaults. [`Gpu::set_kernel_variants`] and
//! [`Gpu::set_subgroup_kernels`] override both.
//!
//! # Thresholds
//! Every number a plan compares a shape against. The kernels' own fixed sizes (block and
//! tile shapes, which mirror the WGSL) are beside their launchers; the measurements behind
//! these are in docs/lavapipe.md and docs/benchmarks.md.
//!
//! | constant | value | family | rule |
//! |---|---|---|---|
//! | [`SPLIT_BELOW_INVOCATIONS`] | 512 | matmul (register) | a product with fewer output-block invocations splits K |
//! | [`MIN_K_PER_SPLIT`] | 256 | matmul (register) | shortest K slice of one split (`matmul_k_lanes`: times its 8 lanes) |
//! | [`SWAP_MIN_K`] | 128 | matmul (subgroup) | shortest K for which C is computed as (Cᵀ)ᵀ on the subgroup kernels |
//! | [`TRANSPOSE_B_MIN_ROWS`] | 4096 | matmul (subgroup) | fewest rows of C for which a transposed B is stored untransposed first |
//! | [`CONV_WEIGHT_GRAD_INVOCATIONS`] | 4096 | conv3d (register) | invocations the split-K weight gradient aims for |
//! | [`CONV_MAX_WEIGHT_GRAD_SPLITS`] | 512 | conv3d (register) | most splits of the weight gradient |
//! | [`CONV_LANES_MAX_PAIRS`] | 8 | conv3d (register) | most (c_in, tap) pairs of `conv3d_backward_weight_lanes` |
//! | [`CONV_TILED_WEIGHT_GRAD_WORKGROUPS`] | 1024 | conv3d (tiled) | workgroups the tiled weight gradient aims for |
//! | [`ATTENTION_MATMUL_LOGITS_MAX_BYTES`] | 256 MiB | attention | largest T×T logits the matmul path keeps |
//! | z block | 16 / 8 / 4 | conv3d (register) | [`conv_z_tile`]: 16 for kernel 3 on z extents above 8 (not the stride-2 input gradient), 4 for extents of 4 or less, else 8 |
//! | weight-gradient channel block | 16 / 8 | conv3d (register) | [`conv_weight_grad_co_block`]: 8 for c_out ≤ 8, else 16 |
//! | workgroup size | 64 → subgroup size | conv3d forward | [`Capabilities::workgroup_size_for`]: halved on CPU adapters while the dispatch has fewer workgroups than threads |
//!
//! docs/commands.md lists the switches, docs/architecture.md ("Kernel plans") this table.
use crate::gpu::{Gpu, KernelVariants};
use crate::{Error, Result};

/// Output-block invocations of the register `matmul` below which a long K is split over
/// more invocations (each split writes m x n partials, summed after).
pub const SPLIT_BELOW_INVOCATIONS: usize = 512;
/// Shortest K slice worth a split of its own.
pub const MIN_K_PER_SPLIT: usize = 256;
/// Shortest K for which a product whose C rows cannot take the subgroup kernels runs as
/// its transpose on them (enough multiply-adds per output to pay for the transpose).
pub const SWAP_MIN_K: usize = 128;
/// Fewest rows of C from which a product with B transposed on the 16-row subgroup kernel
/// stores B untransposed first (the transpose's own dispatch must be paid back).
pub const TRANSPOSE_B_MIN_ROWS: usize = 4096;
/// Invocations the register conv's split-K weight gradient aims for (enough to fill the
/// device; more splits cost partial sums written and reduced).
pub const CONV_WEIGHT_GRAD_INVOCATIONS: usize = 4096;
/// Most splits of the register conv's weight gradient: the reduce sums the splits serially
/// per weight, and a conv with few invocations per split (c_in 1) would get thousands.
pub const CONV_MAX_WEIGHT_GRAD_SPLITS: usize = 512;
/// Most (c_in, tap) pairs of a conv whose weight gradient runs on
/// `conv3d_backward_weight_lanes` (BWL_PAIRS in the WGSL).
pub const CONV_LANES_MAX_PAIRS: usize = 8;
/// Workgroups the tiled conv's split-K weight gradient aims for: a few per multiprocessor
/// of a large GPU (132 on an H100), so that K = batch x voxels is spread over the device.
pub const CONV_TILED_WEIGHT_GRAD_WORKGROUPS: usize = 1024;
/// Largest T×T logits tensor (all batch entries and heads) attention's matmul path keeps;
/// beyond it the fused kernels, which store none.
pub const ATTENTION_MATMUL_LOGITS_MAX_BYTES: u64 = 256 << 20;

/// What a plan may depend on besides the problem's shape: the adapter's type and limits
/// and the switches in force on the device. Plain data, so tests build their own.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Capabilities {
    /// The adapter is a CPU (device type `Cpu`: lavapipe, llvmpipe).
    pub cpu: bool,
    /// Lanes per subgroup where the subgroup twins may run ([`subgroup_lanes_for`], not
    /// switched off), else None.
    pub subgroup_lanes: Option<u32>,
    /// Threads a CPU adapter runs workgroups on (the process's available parallelism).
    pub threads: usize,
    /// `max_compute_workgroups_per_dimension`.
    pub max_workgroups_per_dimension: u32,
    /// The variant family in force.
    pub variants: KernelVariants,
}

impl Capabilities {
    /// The device's capabilities; Err where a switch it follows from the environment holds
    /// a value that is not one of its own.
    pub fn of(gpu: &Gpu) -> Result<Capabilities> {
        Ok(Capabilities {
            cpu: gpu.info().device_type == wgpu::DeviceType::Cpu,
            subgroup_lanes: subgroup_lanes_in_force(gpu)?,
            threads: cpu_threads(),
            max_workgroups_per_dimension: gpu.limits().max_compute_workgroups_per_dimension,
            variants: variants_in_force(gpu)?,
        })
    }

    /// Whether conv3d and matmul run their workgroup-tiled variants.
    pub fn tiled(&self) -> bool {
        tiled_on(self.variants, self.cpu)
    }

    /// Invocations per workgroup for a dispatch of `invocations` on a kernel written for
    /// `max` (a power of two): on a CPU adapter `max`, halved down to the subgroup size (8
    /// without subgroups) while the dispatch would have fewer workgroups than the adapter
    /// has threads (it hands whole workgroups to its threads, docs/lavapipe.md); `max`
    /// elsewhere.
    pub fn workgroup_size_for(&self, invocations: usize, max: usize) -> usize {
        if !self.cpu {
            return max;
        }
        let min = self.subgroup_lanes.map_or(8, |s| s as usize).min(max);
        let mut wg = max;
        while wg > min && invocations.div_ceil(wg) < self.threads {
            wg /= 2;
        }
        wg
    }
}

/// Whether `variants` runs the workgroup-tiled kernels on an adapter that is (`cpu`) or is
/// not a CPU.
pub fn tiled_on(variants: KernelVariants, cpu: bool) -> bool {
    match variants {
        KernelVariants::Auto => !cpu,
        KernelVariants::Register => false,
        KernelVariants::Tiled => true,
    }
}

/// The value of `QEMESH_KERNELS` (unset or empty: Auto).
pub fn kernel_variants_from_env() -> Result<KernelVariants> {
    match std::env::var("QEMESH_KERNELS").ok().as_deref() {
        None | Some("") | Some("auto") => Ok(KernelVariants::Auto),
        Some("register") => Ok(KernelVariants::Register),
        Some("tiled") => Ok(KernelVariants::Tiled),
        Some(other) => Err(Error::input(format!(
            "QEMESH_KERNELS={other:?}: expected auto, register or tiled"
        ))),
    }
}

/// `QEMESH_SUBGROUPS=on|off` (unset or empty: on): whether kernels that share loads
/// across a subgroup may run; off falls back to the plain register kernels, to compare
/// them or to rule out a driver's subgroup support.
pub fn subgroups_from_env() -> Result<bool> {
    match std::env::var("QEMESH_SUBGROUPS").ok().as_deref() {
        None | Some("") | Some("on") => Ok(true),
        Some("off") => Ok(false),
        Some(other) => Err(Error::input(format!(
            "QEMESH_SUBGROUPS={other:?}: expected on or off"
        ))),
    }
}

/// `QEMESH_ATTENTION=fused|matmul` as Some(true) for fused, Some(false) for matmul; None
/// for unset, empty or `auto` (the shape decides).
pub fn attention_from_env() -> Result<Option<bool>> {
    match std::env::var("QEMESH_ATTENTION").ok().as_deref() {
        Some("fused") => Ok(Some(true)),
        Some("matmul") => Ok(Some(false)),
        None | Some("") | Some("auto") => Ok(None),
        Some(other) => Err(Error::input(format!(
            "QEMESH_ATTENTION={other:?}: expected auto, fused or matmul"
        ))),
    }
}

/// Check the two device switches (`QEMESH_KERNELS`, `QEMESH_SUBGROUPS`), so that a program
/// reports a bad value at start rather than at its first plan.
pub fn check_env() -> Result<()> {
    kernel_variants_from_env()?;
    subgroups_from_env()?;
    Ok(())
}

/// Whether `QEMESH_LOG_GEMM` is set (read once): every product is then printed to stderr
/// as it launches.
pub fn log_gemm() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var_os("QEMESH_LOG_GEMM").is_some())
}

/// Lanes per subgroup on an adapter, for the kernels that share loads across a subgroup:
/// Some(S) where it has SUBGROUP and one fixed subgroup size S that divides the 64-wide
/// workgroups (lavapipe on 256-bit SIMD: 8); None elsewhere (the GL backend has no
/// subgroups; GPUs that vary the size, such as Intel's, do not say which one runs).
pub fn subgroup_lanes_for(info: &wgpu::AdapterInfo, features: wgpu::Features) -> Option<u32> {
    let s = info.subgroup_max_size;
    (features.contains(wgpu::Features::SUBGROUP)
        && s == info.subgroup_min_size
        && (8..=64).contains(&s)
        && 64 % s == 0)
        .then_some(s)
}

/// z positions per invocation of the register conv's forward / input gradient (the Z_TILE
/// override) for an output z `extent` of a conv with kernel size `kernel` and `stride`:
/// 16 (each loaded weight feeds twice the multiply-adds) for kernel 3 on extents above 8,
/// except in the stride-2 input gradient (`backward_input`); 4 on extents of 4 or less
/// (an 8-block would compute half its z as padding); else 8.
pub fn conv_z_tile(extent: usize, kernel: usize, stride: usize, backward_input: bool) -> usize {
    if extent > 8 && kernel == 3 && (!backward_input || stride == 1) {
        16
    } else if extent <= 4 {
        4
    } else {
        8
    }
}

/// Output-channel block of the register conv's weight gradient (the BWW_CO override): 16,
/// or 8 for c_out <= 8, where a 16-block would compute as many padding channels as real
/// ones.
pub fn conv_weight_grad_co_block(c_out: usize) -> usize {
    if c_out <= 8 {
        8
    } else {
        16
    }
}

fn cpu_threads() -> usize {
    // Read once: on Linux it reads the affinity mask and the cgroup's CPU quota.
    static THREADS: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *THREADS.get_or_init(|| {
        std::thread::available_parallelism().map_or_else(|_| web_threads(), |t| t.get())
    })
}

/// wasm32 has no threads of its own, but a CPU adapter under the browser runs on the
/// machine's cores: `navigator.hardwareConcurrency` (1 where absent).
#[cfg(target_arch = "wasm32")]
fn web_threads() -> usize {
    let navigator = js_sys::Reflect::get(&js_sys::global(), &"navigator".into());
    navigator
        .and_then(|n| js_sys::Reflect::get(&n, &"hardwareConcurrency".into()))
        .ok()
        .and_then(|v| v.as_f64())
        .map_or(1, |n| (n as usize).clamp(1, 256))
}

#[cfg(not(target_arch = "wasm32"))]
fn web_threads() -> usize {
    1
}

/// The device's variant family: as set on it, else (a [`Gpu::new`] device) from
/// `QEMESH_KERNELS`, read now and kept.
fn variants_in_force(gpu: &Gpu) -> Result<KernelVariants> {
    if let Some(v) = gpu.kernel_variants_setting() {
        return Ok(v);
    }
    let v = kernel_variants_from_env()?;
    gpu.set_kernel_variants(v);
    Ok(v)
}

/// Lanes of the subgroup twins on the device: [`subgroup_lanes_for`] unless switched off
/// (set on it, else for a [`Gpu::new`] device from `QEMESH_SUBGROUPS`, read now and kept).
fn subgroup_lanes_in_force(gpu: &Gpu) -> Result<Option<u32>> {
    let on = match gpu.subgroup_setting() {
        Some(on) => on,
        None => {
            let on = subgroups_from_env()?;
            gpu.set_subgroup_kernels(on);
            on
        }
    };
    Ok(on
        .then(|| subgroup_lanes_for(gpu.info(), gpu.features()))
        .flatten())
}

/// The policy's answers on a device, kept as `Gpu` methods (they are what hosts and tests
/// ask a device). A switch from the environment that holds a bad value counts as its
/// default here; the plans report it.
impl Gpu {
    /// The kernel variants conv3d and matmul pick (Auto unless set or forced by
    /// `QEMESH_KERNELS`).
    pub fn kernel_variants(&self) -> KernelVariants {
        variants_in_force(self).unwrap_or(KernelVariants::Auto)
    }
    /// Whether conv3d and matmul run their workgroup-tiled variants on this device.
    pub fn tiled_kernels(&self) -> bool {
        tiled_on(
            self.kernel_variants(),
            self.info().device_type == wgpu::DeviceType::Cpu,
        )
    }
    /// Lanes per subgroup when the subgroup kernels may run here ([`subgroup_lanes_for`] and
    /// not switched off), else None.
    pub fn subgroup_lanes(&self) -> Option<u32> {
        subgroup_lanes_in_force(self)
            .unwrap_or_else(|_| subgroup_lanes_for(self.info(), self.features()))
    }
    /// [`Capabilities::workgroup_size_for`] on this device.
    pub fn workgroup_size_for(&self, invocations: usize, max: usize) -> usize {
        Capabilities {
            cpu: self.info().device_type == wgpu::DeviceType::Cpu,
            subgroup_lanes: self.subgroup_lanes(),
            threads: cpu_threads(),
            max_workgroups_per_dimension: self.limits().max_compute_workgroups_per_dimension,
            variants: self.kernel_variants(),
        }
        .workgroup_size_for(invocations, max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cpu(lanes: Option<u32>, threads: usize) -> Capabilities {
        Capabilities {
            cpu: true,
            subgroup_lanes: lanes,
            threads,
            max_workgroups_per_dimension: 65535,
            variants: KernelVariants::Auto,
        }
    }

    #[test]
    fn plan_policy_tiled_by_adapter_type_unless_forced() {
        assert!(!tiled_on(KernelVariants::Auto, true));
        assert!(tiled_on(KernelVariants::Auto, false));
        assert!(tiled_on(KernelVariants::Tiled, true));
        assert!(!tiled_on(KernelVariants::Register, false));
        let mut gpu_caps = cpu(None, 2);
        gpu_caps.cpu = false;
        assert!(gpu_caps.tiled() && !cpu(None, 2).tiled());
    }

    #[test]
    fn plan_policy_workgroups_halve_until_every_thread_has_one() {
        // 64 invocations on 2 threads: 32-wide workgroups, two of them.
        assert_eq!(cpu(Some(8), 2).workgroup_size_for(64, 64), 32);
        // never below the subgroup size (8 without subgroups)
        assert_eq!(cpu(Some(8), 16).workgroup_size_for(8, 64), 8);
        assert_eq!(cpu(None, 16).workgroup_size_for(8, 64), 8);
        assert_eq!(cpu(Some(16), 16).workgroup_size_for(8, 64), 16);
        // enough work: the kernel's own size
        assert_eq!(cpu(Some(8), 2).workgroup_size_for(64 * 64 * 2, 64), 64);
        let mut gpu_caps = cpu(Some(32), 2);
        gpu_caps.cpu = false;
        assert_eq!(gpu_caps.workgroup_size_for(1, 64), 64);
    }

    #[test]
    fn plan_policy_conv_blocks_follow_the_table() {
        assert_eq!(conv_z_tile(32, 3, 1, false), 16);
        assert_eq!(conv_z_tile(32, 3, 2, true), 8);
        assert_eq!(conv_z_tile(32, 3, 1, true), 16);
        assert_eq!(conv_z_tile(32, 2, 1, false), 8);
        assert_eq!(conv_z_tile(8, 3, 1, false), 8);
        assert_eq!(conv_z_tile(4, 3, 1, false), 4);
        assert_eq!(conv_weight_grad_co_block(8), 8);
        assert_eq!(conv_weight_grad_co_block(9), 16);
    }
}
