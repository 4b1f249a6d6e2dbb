// Batched matmul: C[b] = op(A[b]) . op(B[b]) (+ bias[n] per column, or bias[m] per
// row with BIAS_ROWS), row-major.
// op(A) is M x K: A stored M x K, or K x M when TRANS_A. op(B) is K x N: B stored K x N,
// or N x K when TRANS_B (a Linear layer y = x W^T + bias is TRANS_B with W [out, in]).
// Batch strides of 0 broadcast an operand over the batch.
//
// Two variants, one source:
// - `matmul` (CPUs / lavapipe): no workgroup memory, no barriers; each invocation keeps a
//   8 x 8 block of C in registers (64 independent accumulators), so each loaded A or B
//   value feeds 8 FMAs. `matmul_store4` is the same with C written as vec4s (n a
//   multiple of 4); `matmul_k_lanes` the same with its K splits interleaved across
//   neighbouring lanes (long-K products along k, e.g. 1x1x1 conv weight gradients).
// - `matmul_tiled` (discrete / integrated GPUs): 64 x 64 block of C per 256-invocation
//   workgroup, K staged through workgroup memory in 16-deep slices, 4 x 4 per invocation.

struct MatmulParams {
    m: u32,
    n: u32,
    k: u32,
    batch: u32,
    a_batch_stride: u32,
    b_batch_stride: u32,
    c_batch_stride: u32,
    // `matmul` only: K per split. A product with few output blocks and a long K (a 1x1x1
    // conv's weight gradient: 16 x 8 outputs over 32768 voxels) splits K so that enough
    // invocations run; split s writes batch entry s * batch + b and the host sums them.
    k_per_split: u32,
}

override TRANS_A: bool = false;
override TRANS_B: bool = false;
override HAS_BIAS: bool = false;
// The bias is per row (m entries; the 1x1x1 conv C = W X) instead of per column (n).
override BIAS_ROWS: bool = false;
override WG: u32 = 64u;
// A leaky ReLU applied to C after the bias, c where c > 0 else LEAKY_SLOPE c (`linear_leaky_relu`:
// D_occ's hidden layers; only `matmul_subgroup_rows16_b4` reads it, the host checks).
override LEAKY: bool = false;
override LEAKY_SLOPE: f32 = 0.0;

@group(0) @binding(0) var<uniform> params: MatmulParams;
@group(0) @binding(1) var<storage, read> mat_a: array<f32>;
@group(0) @binding(2) var<storage, read> mat_b: array<f32>;
// Always bound (a 4-byte dummy when HAS_BIAS is false) so every variant shares one layout.
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> mat_c: array<f32>;

// op(A)[row, kk] for batch offset a0; indices are clamped by the callers.
fn load_a(a0: u32, row: u32, kk: u32) -> f32 {
    if (TRANS_A) {
        return mat_a[a0 + kk * params.m + row];
    }
    return mat_a[a0 + row * params.k + kk];
}

fn load_b(b0: u32, kk: u32, col: u32) -> f32 {
    if (TRANS_B) {
        return mat_b[b0 + col * params.k + kk];
    }
    return mat_b[b0 + kk * params.n + col];
}

const RM: u32 = 8u;
const RN: u32 = 8u;

// one invocation per (split, batch, 8-row block, 8-column block), column blocks fastest
@compute @workgroup_size(WG)
fn matmul(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    // The engine folds large linear dispatches into y and z (Workgroups::Linear).
    let idx = ((wid.z * nwg.y + wid.y) * nwg.x + wid.x) * WG + lid;
    let col_blocks = (params.n + RN - 1u) / RN;
    let row_blocks = (params.m + RM - 1u) / RM;
    let splits = max(1u, (params.k + params.k_per_split - 1u) / params.k_per_split);
    if (idx >= splits * params.batch * row_blocks * col_blocks) {
        return;
    }
    let cbk = idx % col_blocks;
    let rbk = (idx / col_blocks) % row_blocks;
    let entry = idx / (col_blocks * row_blocks);
    let bt = entry % params.batch;
    let k_begin = (entry / params.batch) * params.k_per_split;
    let k_end = min(k_begin + params.k_per_split, params.k);
    let row0 = rbk * RM;
    let col0 = cbk * RN;
    let a0 = bt * params.a_batch_stride;
    let b0 = bt * params.b_batch_stride;

    // Clamped rows/columns compute duplicates that are never stored: no branches inside.
    var rows: array<u32, RM>;
    for (var i = 0u; i < RM; i++) {
        rows[i] = min(row0 + i, params.m - 1u);
    }
    var cols: array<u32, 8>;
    for (var j = 0u; j < RN; j++) {
        cols[j] = min(col0 + j, params.n - 1u);
    }

    var acc0: array<vec4<f32>, RM>;
    var acc1: array<vec4<f32>, RM>;
    for (var i = 0u; i < RM; i++) {
        acc0[i] = vec4<f32>(0.0);
        acc1[i] = vec4<f32>(0.0);
    }
    for (var kk = k_begin; kk < k_end; kk++) {
        let bl = vec4<f32>(load_b(b0, kk, cols[0]), load_b(b0, kk, cols[1]), load_b(b0, kk, cols[2]), load_b(b0, kk, cols[3]));
        let bh = vec4<f32>(load_b(b0, kk, cols[4]), load_b(b0, kk, cols[5]), load_b(b0, kk, cols[6]), load_b(b0, kk, cols[7]));
        for (var i = 0u; i < RM; i++) {
            let av = vec4<f32>(load_a(a0, rows[i], kk));
            acc0[i] = fma(av, bl, acc0[i]);
            acc1[i] = fma(av, bh, acc1[i]);
        }
    }

    let c0 = entry * params.c_batch_stride;
    for (var i = 0u; i < RM; i++) {
        let row = row0 + i;
        if (row >= params.m) {
            break;
        }
        for (var j = 0u; j < RN; j++) {
            let col = col0 + j;
            if (col < params.n) {
                let pair = select(acc1[i], acc0[i], j < 4u);
                var v = pair[j % 4u];
                if (HAS_BIAS && entry < params.batch) {
                    if (BIAS_ROWS) {
                        v += bias[row];
                    } else {
                        v += bias[col];
                    }
                }
                mat_c[c0 + row * params.n + col] = v;
            }
        }
    }
}

// `matmul_store4`: `matmul` for n a multiple of 4, C written as vec4s (a quarter of the
// per-lane stores). Its accumulation loop is `matmul`'s, written out again on purpose:
// shared through a function (returning the block as a struct, or filling private
// variables) it ran 1.1-2x slower on lavapipe than either entry written out
// (docs/benchmarks.md, "vec4 stores in the register matmul"). Change both together.
@group(0) @binding(4) var<storage, read_write> mat_c4: array<vec4<f32>>;

// one invocation per (split, batch, 8-row block, 8-column block), column blocks fastest
@compute @workgroup_size(WG)
fn matmul_store4(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    // The engine folds large linear dispatches into y and z (Workgroups::Linear).
    let idx = ((wid.z * nwg.y + wid.y) * nwg.x + wid.x) * WG + lid;
    let col_blocks = (params.n + RN - 1u) / RN;
    let row_blocks = (params.m + RM - 1u) / RM;
    let splits = max(1u, (params.k + params.k_per_split - 1u) / params.k_per_split);
    if (idx >= splits * params.batch * row_blocks * col_blocks) {
        return;
    }
    let cbk = idx % col_blocks;
    let rbk = (idx / col_blocks) % row_blocks;
    let entry = idx / (col_blocks * row_blocks);
    let bt = entry % params.batch;
    let k_begin = (entry / params.batch) * params.k_per_split;
    let k_end = min(k_begin + params.k_per_split, params.k);
    let row0 = rbk * RM;
    let col0 = cbk * RN;
    let a0 = bt * params.a_batch_stride;
    let b0 = bt * params.b_batch_stride;

    // Clamped rows/columns compute duplicates that are never stored: no branches inside.
    var rows: array<u32, RM>;
    for (var i = 0u; i < RM; i++) {
        rows[i] = min(row0 + i, params.m - 1u);
    }
    var cols: array<u32, 8>;
    for (var j = 0u; j < RN; j++) {
        cols[j] = min(col0 + j, params.n - 1u);
    }

    var acc0: array<vec4<f32>, RM>;
    var acc1: array<vec4<f32>, RM>;
    for (var i = 0u; i < RM; i++) {
        acc0[i] = vec4<f32>(0.0);
        acc1[i] = vec4<f32>(0.0);
    }
    for (var kk = k_begin; kk < k_end; kk++) {
        let bl = vec4<f32>(load_b(b0, kk, cols[0]), load_b(b0, kk, cols[1]), load_b(b0, kk, cols[2]), load_b(b0, kk, cols[3]));
        let bh = vec4<f32>(load_b(b0, kk, cols[4]), load_b(b0, kk, cols[5]), load_b(b0, kk, cols[6]), load_b(b0, kk, cols[7]));
        for (var i = 0u; i < RM; i++) {
            let av = vec4<f32>(load_a(a0, rows[i], kk));
            acc0[i] = fma(av, bl, acc0[i]);
            acc1[i] = fma(av, bh, acc1[i]);
        }
    }

    let c0 = entry * params.c_batch_stride;
    for (var i = 0u; i < RM; i++) {
        let row = row0 + i;
        if (row >= params.m) {
            break;
        }
        for (var h = 0u; h < 2u; h++) {
            let col = col0 + 4u * h;
            if (col < params.n) {
                var v = select(acc1[i], acc0[i], h == 0u);
                if (HAS_BIAS && entry < params.batch) {
                    if (BIAS_ROWS) {
                        v += vec4<f32>(bias[row]);
                    } else {
                        v += vec4<f32>(bias[col], bias[col + 1u], bias[col + 2u], bias[col + 3u]);
                    }
                }
                mat_c4[(c0 + row * params.n + col) / 4u] = v;
            }
        }
    }
}

// `matmul_k_lanes`: the register block for long-K products with few outputs whose
// operands both run along k (A stored M x K, B stored N x K: a 1x1x1 conv's weight
// gradient, gy[b] x[b]^T over 32768 voxels). In `matmul` each lane walks its own 16 rows
// 128 KiB apart, and the 8 lanes of a SIMD group 128 rows: cache sets thrash. Here
// splits run fastest and come in groups of K_LANES that share a chunk of k: split
// s = K_LANES c + l reads k = chunk c's start + l, + K_LANES, ..., so the lanes of a group
// read neighbouring floats of the same 16 rows. Partials go where `matmul`'s splits put
// them (entry s * batch + b), summed by the host.
const K_LANES: u32 = 8u;

// one invocation per (batch, 8-row block, 8-column block, split), splits fastest
@compute @workgroup_size(WG)
fn matmul_k_lanes(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    // The engine folds large linear dispatches into y and z (Workgroups::Linear).
    let idx = ((wid.z * nwg.y + wid.y) * nwg.x + wid.x) * WG + lid;
    let col_blocks = (params.n + RN - 1u) / RN;
    let row_blocks = (params.m + RM - 1u) / RM;
    let splits = K_LANES * max(1u, (params.k + params.k_per_split - 1u) / params.k_per_split);
    if (idx >= splits * params.batch * row_blocks * col_blocks) {
        return;
    }
    let split = idx % splits;
    let block = idx / splits;
    let cbk = block % col_blocks;
    let rbk = (block / col_blocks) % row_blocks;
    let bt = block / (col_blocks * row_blocks);
    let chunk_begin = (split / K_LANES) * params.k_per_split;
    let k_end = min(chunk_begin + params.k_per_split, params.k);
    let row0 = rbk * RM;
    let col0 = cbk * RN;
    // Row starts of op(A) and op(B) (clamped rows compute duplicates never stored).
    var a_rows: array<u32, RM>;
    for (var i = 0u; i < RM; i++) {
        a_rows[i] = bt * params.a_batch_stride + min(row0 + i, params.m - 1u) * params.k;
    }
    var b_cols: array<u32, RN>;
    for (var j = 0u; j < RN; j++) {
        b_cols[j] = bt * params.b_batch_stride + min(col0 + j, params.n - 1u) * params.k;
    }

    var acc0: array<vec4<f32>, RM>;
    var acc1: array<vec4<f32>, RM>;
    for (var i = 0u; i < RM; i++) {
        acc0[i] = vec4<f32>(0.0);
        acc1[i] = vec4<f32>(0.0);
    }
    for (var kk = chunk_begin + split % K_LANES; kk < k_end; kk += K_LANES) {
        let bl = vec4<f32>(mat_b[b_cols[0] + kk], mat_b[b_cols[1] + kk], mat_b[b_cols[2] + kk], mat_b[b_cols[3] + kk]);
        let bh = vec4<f32>(mat_b[b_cols[4] + kk], mat_b[b_cols[5] + kk], mat_b[b_cols[6] + kk], mat_b[b_cols[7] + kk]);
        for (var i = 0u; i < RM; i++) {
            let av = vec4<f32>(mat_a[a_rows[i] + kk]);
            acc0[i] = fma(av, bl, acc0[i]);
            acc1[i] = fma(av, bh, acc1[i]);
        }
    }

    let c0 = (split * params.batch + bt) * params.c_batch_stride;
    for (var i = 0u; i < RM; i++) {
        let row = row0 + i;
        if (row >= params.m) {
            break;
        }
        for (var j = 0u; j < RN; j++) {
            let col = col0 + j;
            if (col < params.n) {
                let pair = select(acc1[i], acc0[i], j < 4u);
                mat_c[c0 + row * params.n + col] = pair[j % 4u];
            }
        }
    }
}

// `matmul_k_lanes4`: `matmul_k_lanes` with both operands read as vec4s along k, for K a
// multiple of 4 (host: k, the chunk length and the batch strides multiples of 4). lavapipe
// loads lane by lane, a vec4 for about the price of a float: 16 loads per 4 steps of k
// instead of 64. Split s = K_LANES c + l reads the vec4s l, l + K_LANES, ... of chunk c, so
// the lanes of a group read neighbouring vec4s of the same rows. The 4 x 4 transposes of B
// use constant components (an indexed component kept accumulators out of registers in the
// conv twins). The rest is `matmul_k_lanes`'s, written out again (shared WGSL functions cost
// lavapipe up to 2x); change them together.
@group(0) @binding(1) var<storage, read> mat_a4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> mat_b4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn matmul_k_lanes4(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = ((wid.z * nwg.y + wid.y) * nwg.x + wid.x) * WG + lid;
    let col_blocks = (params.n + RN - 1u) / RN;
    let row_blocks = (params.m + RM - 1u) / RM;
    let splits = K_LANES * max(1u, (params.k + params.k_per_split - 1u) / params.k_per_split);
    if (idx >= splits * params.batch * row_blocks * col_blocks) {
        return;
    }
    let split = idx % splits;
    let block = idx / splits;
    let cbk = block % col_blocks;
    let rbk = (block / col_blocks) % row_blocks;
    let bt = block / (col_blocks * row_blocks);
    // in vec4s
    let chunk_begin = (split / K_LANES) * (params.k_per_split / 4u);
    let k_end = min(chunk_begin + params.k_per_split / 4u, params.k / 4u);
    let row0 = rbk * RM;
    let col0 = cbk * RN;
    // Row starts of op(A) and op(B) in vec4s (clamped rows compute duplicates never stored).
    var a_rows: array<u32, RM>;
    for (var i = 0u; i < RM; i++) {
        a_rows[i] = (bt * params.a_batch_stride + min(row0 + i, params.m - 1u) * params.k) / 4u;
    }
    var b_cols: array<u32, RN>;
    for (var j = 0u; j < RN; j++) {
        b_cols[j] = (bt * params.b_batch_stride + min(col0 + j, params.n - 1u) * params.k) / 4u;
    }

    var acc0: array<vec4<f32>, RM>;
    var acc1: array<vec4<f32>, RM>;
    for (var i = 0u; i < RM; i++) {
        acc0[i] = vec4<f32>(0.0);
        acc1[i] = vec4<f32>(0.0);
    }
    for (var kk = chunk_begin + split % K_LANES; kk < k_end; kk += K_LANES) {
        let b0 = mat_b4[b_cols[0] + kk];
        let b1 = mat_b4[b_cols[1] + kk];
        let b2 = mat_b4[b_cols[2] + kk];
        let b3 = mat_b4[b_cols[3] + kk];
        let b4 = mat_b4[b_cols[4] + kk];
        let b5 = mat_b4[b_cols[5] + kk];
        let b6 = mat_b4[b_cols[6] + kk];
        let b7 = mat_b4[b_cols[7] + kk];
        // columns 0-3 / 4-7 at each of the 4 k
        let lx = vec4<f32>(b0.x, b1.x, b2.x, b3.x);
        let hx = vec4<f32>(b4.x, b5.x, b6.x, b7.x);
        let ly = vec4<f32>(b0.y, b1.y, b2.y, b3.y);
        let hy = vec4<f32>(b4.y, b5.y, b6.y, b7.y);
        let lz = vec4<f32>(b0.z, b1.z, b2.z, b3.z);
        let hz = vec4<f32>(b4.z, b5.z, b6.z, b7.z);
        let lw = vec4<f32>(b0.w, b1.w, b2.w, b3.w);
        let hw = vec4<f32>(b4.w, b5.w, b6.w, b7.w);
        for (var i = 0u; i < RM; i++) {
            let av = mat_a4[a_rows[i] + kk];
            acc0[i] = fma(vec4<f32>(av.w), lw, fma(vec4<f32>(av.z), lz, fma(vec4<f32>(av.y), ly, fma(vec4<f32>(av.x), lx, acc0[i]))));
            acc1[i] = fma(vec4<f32>(av.w), hw, fma(vec4<f32>(av.z), hz, fma(vec4<f32>(av.y), hy, fma(vec4<f32>(av.x), hx, acc1[i]))));
        }
    }

    let c0 = (split * params.batch + bt) * params.c_batch_stride;
    for (var i = 0u; i < RM; i++) {
        let row = row0 + i;
        if (row >= params.m) {
            break;
        }
        for (var j = 0u; j < RN; j++) {
            let col = col0 + j;
            if (col < params.n) {
                let pair = select(acc1[i], acc0[i], j < 4u);
                mat_c[c0 + row * params.n + col] = pair[j % 4u];
            }
        }
    }
}

// `matmul_n1`: products with one column (n = 1) and A's rows along k (not TRANS_A), K a
// multiple of 4: D_occ's last layer, logits = h w^T over 16384 rows of 128. On `matmul`
// such a product computes 8 x 8 blocks of which one column is real, loading 16 floats per
// step of k for 8 FMAs. Here each invocation owns 4 rows and reads them and B (k x 1 and
// 1 x k are the same floats) as vec4s along k: 5 vec4 loads per 16 FMAs, so the product
// runs at the speed it reads A.
const N1_ROWS: u32 = 4u;

@compute @workgroup_size(WG)
fn matmul_n1(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = ((wid.z * nwg.y + wid.y) * nwg.x + wid.x) * WG + lid;
    let row_blocks = (params.m + N1_ROWS - 1u) / N1_ROWS;
    if (idx >= params.batch * row_blocks) {
        return;
    }
    let bt = idx / row_blocks;
    let row0 = (idx % row_blocks) * N1_ROWS;
    let k4 = params.k / 4u;
    // Row starts in vec4s (rows past m read the last row and are never stored).
    var a_rows: array<u32, N1_ROWS>;
    for (var i = 0u; i < N1_ROWS; i++) {
        a_rows[i] = (bt * params.a_batch_stride + min(row0 + i, params.m - 1u) * params.k) / 4u;
    }
    let b_row = (bt * params.b_batch_stride) / 4u;
    var acc: array<vec4<f32>, N1_ROWS>;
    for (var i = 0u; i < N1_ROWS; i++) {
        acc[i] = vec4<f32>(0.0);
    }
    for (var q = 0u; q < k4; q++) {
        let bv = mat_b4[b_row + q];
        for (var i = 0u; i < N1_ROWS; i++) {
            acc[i] = fma(mat_a4[a_rows[i] + q], bv, acc[i]);
        }
    }
    for (var i = 0u; i < N1_ROWS; i++) {
        let row = row0 + i;
        if (row >= params.m) {
            break;
        }
        var v = (acc[i].x + acc[i].y) + (acc[i].z + acc[i].w);
        if (HAS_BIAS) {
            v += bias[select(0u, row, BIAS_ROWS)];
        }
        mat_c[bt * params.c_batch_stride + row] = v;
    }
}

const TILE: u32 = 64u;
const BK: u32 = 16u;
var<workgroup> tile_a: array<f32, 1024>; // [BK][TILE]
var<workgroup> tile_b: array<f32, 1024>; // [BK][TILE]

// workgroups (ceil(n / 64), ceil(m / 64), batch); 16 x 16 invocations, 4 x 4 outputs each
@compute @workgroup_size(16, 16)
fn matmul_tiled(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let bt = wid.z;
    let row_tile = wid.y * TILE;
    let col_tile = wid.x * TILE;
    let a0 = bt * params.a_batch_stride;
    let b0 = bt * params.b_batch_stride;
    // Thread (tx, ty) owns rows ty + 16 i and columns tx + 16 j: strided so that
    // workgroup-memory reads are conflict-free.
    let tx = lid3.x;
    let ty = lid3.y;
    var acc: array<array<f32, 4>, 4>;
    for (var i = 0u; i < 4u; i++) {
        for (var j = 0u; j < 4u; j++) {
            acc[i][j] = 0.0;
        }
    }
    for (var k0 = 0u; k0 < params.k; k0 += BK) {
        // 1024 elements per tile, 256 invocations: 4 each.
        for (var e = 0u; e < 4u; e++) {
            let flat = lid + e * 256u;
            let kk = flat / TILE;
            let mm = flat % TILE;
            let gk = k0 + kk;
            let grow = row_tile + mm;
            let gcol = col_tile + mm;
            var va = 0.0;
            if (gk < params.k && grow < params.m) {
                va = load_a(a0, grow, gk);
            }
            var vb = 0.0;
            if (gk < params.k && gcol < params.n) {
                vb = load_b(b0, gk, gcol);
            }
            tile_a[kk * TILE + mm] = va;
            tile_b[kk * TILE + mm] = vb;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            var av: array<f32, 4>;
            var bv: array<f32, 4>;
            for (var i = 0u; i < 4u; i++) {
                av[i] = tile_a[kk * TILE + ty + 16u * i];
                bv[i] = tile_b[kk * TILE + tx + 16u * i];
            }
            for (var i = 0u; i < 4u; i++) {
                for (var j = 0u; j < 4u; j++) {
                    acc[i][j] = fma(av[i], bv[j], acc[i][j]);
                }
            }
        }
        workgroupBarrier();
    }
    let c0 = bt * params.c_batch_stride;
    for (var i = 0u; i < 4u; i++) {
        let row = row_tile + ty + 16u * i;
        for (var j = 0u; j < 4u; j++) {
            let col = col_tile + tx + 16u * j;
            if (row < params.m && col < params.n) {
                var v = acc[i][j];
                if (HAS_BIAS) {
                    if (BIAS_ROWS) {
                        v += bias[row];
                    } else {
                        v += bias[col];
                    }
                }
                mat_c[c0 + row * params.n + col] = v;
            }
        }
    }
}
