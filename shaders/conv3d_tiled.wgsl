// Conv3d as an implicit GEMM with workgroup-memory tiles: the variant for discrete and
// integrated GPUs (src/ops/conv3d_tiled.rs). lavapipe runs the register-blocked kernels of
// conv3d.wgsl instead: on a CPU adapter workgroup memory costs as much as a storage load
// and the barriers serialise the SIMD lanes (docs/benchmarks.md).
//
// One entry point, three GEMMs picked by the MODE override (the other modes' branches
// fold away at pipeline creation):
//   MODE 0, forward:         y[b, co, o]   = sum_(ci, tap)  w[co, ci, tap] * x[b, ci, o * S + tap - P]
//                            M = c_out, N = batch * out voxels, K = c_in * taps
//   MODE 1, backward-input:  gx[b, ci, i]  = sum_(co, tap)  w[co, ci, tap] * gy[b, co, (i + P - tap) / S]
//                            M = c_in,  N = batch * in voxels,  K = c_out * taps
//                            (taps whose (i + P - tap) is not a multiple of S read zero)
//   MODE 2, backward-weight: gw[co, ci, tap] = sum_(b, o) gy[b, co, o] * x[b, ci, o * S + tap - P]
//                            M = c_out, N = c_in * taps,     K = batch * out voxels,
//                            split over K by workgroup z into partial sums the host adds.
// The operands are never materialised: load_a / load_b compute each element's address
// (the "im2col" index arithmetic) while a 16-deep slice of K is staged in workgroup
// memory. Layouts as in conv3d.wgsl: activations [batch, channels, x, y, z], z fastest;
// weight [c_out, c_in, k, k, k], so w is already the [c_out, K] matrix of MODE 0.

struct TiledParams {
    m: u32,
    n: u32,
    k: u32,
    // MODE 2: K elements per split (a multiple of BK); the others: k.
    k_per_split: u32,
    batch: u32,
    c_in: u32,
    c_out: u32,
    _pad0: u32,
    in_x: u32,
    in_y: u32,
    in_z: u32,
    _pad1: u32,
    out_x: u32,
    out_y: u32,
    out_z: u32,
    _pad2: u32,
}

override MODE: u32 = 0u;
override KSIZE: u32 = 3u;
override STRIDE: u32 = 1u;
override PAD: u32 = 1u;
// Rows (of M) per invocation: the workgroup tile is 16 TM x 64, so 8- and 16-channel
// layers do not compute 48 rows of padding.
override TM: u32 = 4u;
// MODE 0 only: add bias[co]. Without one the host binds another read-only buffer.
override HAS_BIAS: bool = false;

const TM_MAX: u32 = 4u;
// Columns (of N) per invocation, spaced 16 apart like the rows.
const TN: u32 = 4u;
const BN: u32 = 64u;
const BK: u32 = 16u;
// Row stride of the [BK][64] tiles: 65, odd, so the k-fastest stores (A always, B in
// MODE 2, where K runs along z) hit distinct banks.
const TILE_STRIDE: u32 = 65u;
var<workgroup> tile_a: array<f32, 1040>; // [BK][TILE_STRIDE], rows of M
var<workgroup> tile_b: array<f32, 1040>; // [BK][TILE_STRIDE], columns of N

@group(0) @binding(0) var<uniform> params: TiledParams;
// MODE 0 and 1: the weight; MODE 2: gy.
@group(0) @binding(1) var<storage, read> src_a: array<f32>;
// MODE 0 and 2: x; MODE 1: gy.
@group(0) @binding(2) var<storage, read> src_b: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
// MODE 0: y; MODE 1: gx; MODE 2: partial sums [splits, M, N].
@group(0) @binding(4) var<storage, read_write> dst: array<f32>;

fn taps() -> u32 {
    return KSIZE * KSIZE * KSIZE;
}

fn out_voxels() -> u32 {
    return params.out_x * params.out_y * params.out_z;
}

fn in_voxels() -> u32 {
    return params.in_x * params.in_y * params.in_z;
}

// x[b, ci] at output voxel `o` shifted by tap `tap`; zero in the padding.
// (x, y, z) of flat index `i` in a grid of `dims` (z fastest); the kernel offsets of a tap
// are the same with dims (KSIZE, KSIZE, KSIZE).
fn unflatten(i: u32, dims: vec3<u32>) -> vec3<u32> {
    return vec3<u32>(i / (dims.z * dims.y), (i / dims.z) % dims.y, i % dims.z);
}

fn read_x(b: u32, ci: u32, o: u32, tap: u32) -> f32 {
    let k = unflatten(tap, vec3<u32>(KSIZE));
    let ov = unflatten(o, vec3<u32>(params.out_x, params.out_y, params.out_z));
    let ix = i32(ov.x * STRIDE + k.x) - i32(PAD);
    let iy = i32(ov.y * STRIDE + k.y) - i32(PAD);
    let iz = i32(ov.z * STRIDE + k.z) - i32(PAD);
    if (ix < 0 || iy < 0 || iz < 0 || ix >= i32(params.in_x) || iy >= i32(params.in_y)
        || iz >= i32(params.in_z)) {
        return 0.0;
    }
    let row = (b * params.c_in + ci) * params.in_x + u32(ix);
    return src_b[(row * params.in_y + u32(iy)) * params.in_z + u32(iz)];
}

// The output coordinate that input coordinate `i` reaches through kernel offset `kk`
// along one axis, or -1 where it reaches none (off the grid or between strides).
fn gather_axis(i: u32, kk: u32, out_extent: u32) -> i32 {
    let t = i32(i + PAD) - i32(kk);
    if (t < 0 || t % i32(STRIDE) != 0) {
        return -1;
    }
    let o = t / i32(STRIDE);
    if (o >= i32(out_extent)) {
        return -1;
    }
    return o;
}

// gy[b, co] read back through tap `tap` from input voxel `i` (MODE 1's B); zero where
// no output voxel does.
fn read_gy_gather(b: u32, co: u32, i: u32, tap: u32) -> f32 {
    let k = unflatten(tap, vec3<u32>(KSIZE));
    let iv = unflatten(i, vec3<u32>(params.in_x, params.in_y, params.in_z));
    let ox = gather_axis(iv.x, k.x, params.out_x);
    let oy = gather_axis(iv.y, k.y, params.out_y);
    let oz = gather_axis(iv.z, k.z, params.out_z);
    if (ox < 0 || oy < 0 || oz < 0) {
        return 0.0;
    }
    let row = (b * params.c_out + co) * params.out_x + u32(ox);
    return src_b[(row * params.out_y + u32(oy)) * params.out_z + u32(oz)];
}

// Element (m, k) of the A operand; the caller bounds-checks m < M and k < K.
fn load_a(m: u32, k: u32) -> f32 {
    if (MODE == 0u) {
        return src_a[m * params.k + k];
    } else if (MODE == 1u) {
        let co = k / taps();
        return src_a[(co * params.c_in + m) * taps() + k % taps()];
    }
    let ov = out_voxels();
    return src_a[((k / ov) * params.c_out + m) * ov + k % ov];
}

// Element (k, n) of the B operand; the caller bounds-checks k < K and n < N.
fn load_b(k: u32, n: u32) -> f32 {
    if (MODE == 0u) {
        let ov = out_voxels();
        return read_x(n / ov, k / taps(), n % ov, k % taps());
    } else if (MODE == 1u) {
        let iv = in_voxels();
        return read_gy_gather(n / iv, k / taps(), n % iv, k % taps());
    }
    let ov = out_voxels();
    return read_x(k / ov, n / taps(), k % ov, n % taps());
}

// Workgroups: (column tiles, row tiles, splits) for MODE 2; (column tiles folded over x
// and z, row tiles, -) for the others, as N / 64 can exceed 65535. 16 x 16 invocations,
// TM x 4 outputs each.
@compute @workgroup_size(16, 16)
fn conv3d_tiled(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    var col_tile = wid.x;
    var k_begin = 0u;
    var k_end = params.k;
    if (MODE == 2u) {
        k_begin = wid.z * params.k_per_split;
        k_end = min(k_begin + params.k_per_split, params.k);
    } else {
        col_tile = wid.z * nwg.x + wid.x;
    }
    let col0 = col_tile * BN;
    // The folded grid can overshoot; the test is uniform across the workgroup.
    if (col0 >= params.n) {
        return;
    }
    let row0 = wid.y * 16u * TM;
    let tx = lid3.x;
    let ty = lid3.y;
    var acc: array<array<f32, TN>, TM_MAX>;
    for (var i = 0u; i < TM_MAX; i++) {
        for (var j = 0u; j < TN; j++) {
            acc[i][j] = 0.0;
        }
    }
    for (var k0 = k_begin; k0 < k_end; k0 += BK) {
        // A: 16 TM x BK elements, TM per invocation, k fastest (contiguous in every mode).
        for (var e = 0u; e < TM; e++) {
            let flat = lid + e * 256u;
            let kk = flat % BK;
            let mm = flat / BK;
            let gk = k0 + kk;
            let gm = row0 + mm;
            var v = 0.0;
            if (gk < k_end && gm < params.m) {
                v = load_a(gm, gk);
            }
            tile_a[kk * TILE_STRIDE + mm] = v;
        }
        // B: BK x 64 elements, 4 per invocation, along its contiguous axis: n (voxels)
        // in MODE 0 and 1, k (voxels) in MODE 2.
        for (var e = 0u; e < 4u; e++) {
            let flat = lid + e * 256u;
            var kk = flat / BN;
            var nn = flat % BN;
            if (MODE == 2u) {
                kk = flat % BK;
                nn = flat / BK;
            }
            let gk = k0 + kk;
            let gn = col0 + nn;
            var v = 0.0;
            if (gk < k_end && gn < params.n) {
                v = load_b(gk, gn);
            }
            tile_b[kk * TILE_STRIDE + nn] = v;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            var av: array<f32, TM_MAX>;
            var bv: array<f32, TN>;
            for (var i = 0u; i < TM; i++) {
                av[i] = tile_a[kk * TILE_STRIDE + ty + 16u * i];
            }
            for (var j = 0u; j < TN; j++) {
                bv[j] = tile_b[kk * TILE_STRIDE + tx + 16u * j];
            }
            for (var i = 0u; i < TM; i++) {
                for (var j = 0u; j < TN; j++) {
                    acc[i][j] = fma(av[i], bv[j], acc[i][j]);
                }
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < TM; i++) {
        let row = row0 + ty + 16u * i;
        for (var j = 0u; j < TN; j++) {
            let col = col0 + tx + 16u * j;
            if (row < params.m && col < params.n) {
                var v = acc[i][j];
                if (MODE == 0u) {
                    if (HAS_BIAS) {
                        v += bias[row];
                    }
                    let ov = out_voxels();
                    dst[((col / ov) * params.c_out + row) * ov + col % ov] = v;
                } else if (MODE == 1u) {
                    let iv = in_voxels();
                    dst[((col / iv) * params.c_in + row) * iv + col % iv] = v;
                } else {
                    dst[(wid.z * params.m + row) * params.n + col] = v;
                }
            }
        }
    }
}
