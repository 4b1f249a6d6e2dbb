// prelude: matmul.wgsl
// `matmul_subgroup`: the register matmul with the A operand shared across a subgroup.
// Appended to matmul.wgsl (its params, bindings and load helpers) as a family of its own,
// compiled only where the device has SUBGROUP (the GL backend, for one, has not).
//
// lavapipe runs each invocation on a SIMD lane and loads every storage value lane by lane,
// even when all 8 lanes of a subgroup read the same address: in `matmul`, lanes with
// neighbouring column blocks of one row block load the same 8 A values per step of K. Here
// lane l loads only row l of the block and the others read it with subgroupBroadcast (a
// register shuffle): 9 loads per 64 FMAs instead of 16, 1.5-1.8x on D_occ's and attention's
// products (docs/benchmarks.md). C is written as vec4s, as in `matmul_store4`.
//
// The host launches this only where every subgroup shares one row block: a fixed subgroup
// size S dividing WG, subgroups made of consecutive invocations (as on lavapipe and the
// GPUs we know; the tests check it on lavapipe), n a multiple of 4 and the column block
// count a multiple of S, so whole subgroups also return together. The accumulation loop is
// `matmul_store4`'s, written out again for the reason given there; change them together.

// one invocation per (split, batch, 8-row block, 8-column block), column blocks fastest
@compute @workgroup_size(WG)
fn matmul_subgroup(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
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

    // Clamped rows/columns compute duplicates that are never stored. The row of A this lane
    // loads for its subgroup (lanes past the 8th load duplicates).
    let my_row = min(row0 + lane % RM, params.m - 1u);
    var cols: array<u32, RN>;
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
        // subgroupBroadcast takes a constant lane: written out.
        let mine = load_a(a0, my_row, kk);
        var av: array<f32, RM>;
        av[0] = subgroupBroadcast(mine, 0u);
        av[1] = subgroupBroadcast(mine, 1u);
        av[2] = subgroupBroadcast(mine, 2u);
        av[3] = subgroupBroadcast(mine, 3u);
        av[4] = subgroupBroadcast(mine, 4u);
        av[5] = subgroupBroadcast(mine, 5u);
        av[6] = subgroupBroadcast(mine, 6u);
        av[7] = subgroupBroadcast(mine, 7u);
        for (var i = 0u; i < RM; i++) {
            let a = vec4<f32>(av[i]);
            acc0[i] = fma(a, bl, acc0[i]);
            acc1[i] = fma(a, bh, acc1[i]);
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

// `matmul_subgroup_b4`: `matmul_subgroup` for B stored K x N (not TRANS_B), with a row's 8
// columns of the block read as 2 vec4s instead of 8 floats, as in
// `matmul_subgroup_rows16_b4`. unet_tiny's attention at 8^3 (8-wide heads) runs its P V and
// gradient products as 8-row blocks with k = 512 (docs/benchmarks.md). The rest is
// `matmul_subgroup`'s, written out again; change them together.

// one invocation per (split, batch, 8-row block, 8-column block), column blocks fastest
@compute @workgroup_size(WG)
fn matmul_subgroup_b4(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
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

    // Clamped rows/columns compute duplicates that are never stored. The row of A this lane
    // loads for its subgroup (lanes past the 8th load duplicates).
    let my_row = min(row0 + lane % RM, params.m - 1u);
    // B untransposed, n a multiple of 4: a row's 8 columns are 2 vec4s (the second
    // clamped to the row's last where n ends half-way through the block).
    let n4 = params.n / 4u;

    var acc0: array<vec4<f32>, RM>;
    var acc1: array<vec4<f32>, RM>;
    for (var i = 0u; i < RM; i++) {
        acc0[i] = vec4<f32>(0.0);
        acc1[i] = vec4<f32>(0.0);
    }
    for (var kk = k_begin; kk < k_end; kk++) {
        let b_row = (b0 + kk * params.n) / 4u;
        let bl = mat_b4[b_row + cbk * 2u];
        let bh = mat_b4[b_row + min(cbk * 2u + 1u, n4 - 1u)];
        // subgroupBroadcast takes a constant lane: written out.
        let mine = load_a(a0, my_row, kk);
        var av: array<f32, RM>;
        av[0] = subgroupBroadcast(mine, 0u);
        av[1] = subgroupBroadcast(mine, 1u);
        av[2] = subgroupBroadcast(mine, 2u);
        av[3] = subgroupBroadcast(mine, 3u);
        av[4] = subgroupBroadcast(mine, 4u);
        av[5] = subgroupBroadcast(mine, 5u);
        av[6] = subgroupBroadcast(mine, 6u);
        av[7] = subgroupBroadcast(mine, 7u);
        for (var i = 0u; i < RM; i++) {
            let a = vec4<f32>(av[i]);
            acc0[i] = fma(a, bl, acc0[i]);
            acc1[i] = fma(a, bh, acc1[i]);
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

// `matmul_subgroup_bk4`: `matmul_subgroup` for B stored N x K (TRANS_B) with k, the split
// length and the batch strides multiples of 4: 4 steps of k at a time, each of the block's 8
// columns read as one vec4 along k (8 loads per 4 steps instead of 32), and this lane's row
// of A as one vec4 where A's rows run along k. The rest is `matmul_subgroup`'s, written out
// again; change them together.

// one invocation per (split, batch, 8-row block, 8-column block), column blocks fastest
@compute @workgroup_size(WG)
fn matmul_subgroup_bk4(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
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

    // Clamped rows/columns compute duplicates that are never stored. The row of A this lane
    // loads for its subgroup (lanes past the 8th load duplicates).
    let my_row = min(row0 + lane % RM, params.m - 1u);
    // B stored N x K (TRANS_B), k a multiple of 4: each column's 4 k are one vec4.
    var b_cols: array<u32, RN>;
    for (var j = 0u; j < RN; j++) {
        b_cols[j] = (b0 + min(col0 + j, params.n - 1u) * params.k) / 4u;
    }

    var acc0: array<vec4<f32>, RM>;
    var acc1: array<vec4<f32>, RM>;
    for (var i = 0u; i < RM; i++) {
        acc0[i] = vec4<f32>(0.0);
        acc1[i] = vec4<f32>(0.0);
    }
    for (var kk = k_begin; kk < k_end; kk += 4u) {
        let q = kk / 4u;
        let b0v = mat_b4[b_cols[0] + q];
        let b1v = mat_b4[b_cols[1] + q];
        let b2v = mat_b4[b_cols[2] + q];
        let b3v = mat_b4[b_cols[3] + q];
        let b4v = mat_b4[b_cols[4] + q];
        let b5v = mat_b4[b_cols[5] + q];
        let b6v = mat_b4[b_cols[6] + q];
        let b7v = mat_b4[b_cols[7] + q];
        // This lane's row of op(A) at the 4 k: one vec4 where A's rows run along k.
        var mine: vec4<f32>;
        if (TRANS_A) {
            // 4 floats of the vec4 view (one entry point cannot bind both views of A)
            let e = a0 + kk * params.m + my_row;
            let m = params.m;
            mine = vec4<f32>(mat_a4[e / 4u][e % 4u], mat_a4[(e + m) / 4u][(e + m) % 4u], mat_a4[(e + 2u * m) / 4u][(e + 2u * m) % 4u], mat_a4[(e + 3u * m) / 4u][(e + 3u * m) % 4u]);
        } else {
            mine = mat_a4[(a0 + my_row * params.k + kk) / 4u];
        }
        // subgroupBroadcast takes a constant lane: written out.
        var av: array<vec4<f32>, RM>;
        av[0] = subgroupBroadcast(mine, 0u);
        av[1] = subgroupBroadcast(mine, 1u);
        av[2] = subgroupBroadcast(mine, 2u);
        av[3] = subgroupBroadcast(mine, 3u);
        av[4] = subgroupBroadcast(mine, 4u);
        av[5] = subgroupBroadcast(mine, 5u);
        av[6] = subgroupBroadcast(mine, 6u);
        av[7] = subgroupBroadcast(mine, 7u);
        // columns 0-3 / 4-7 at each of the 4 k (constant components, as in matmul_k_lanes4)
        let lx = vec4<f32>(b0v.x, b1v.x, b2v.x, b3v.x);
        let hx = vec4<f32>(b4v.x, b5v.x, b6v.x, b7v.x);
        let ly = vec4<f32>(b0v.y, b1v.y, b2v.y, b3v.y);
        let hy = vec4<f32>(b4v.y, b5v.y, b6v.y, b7v.y);
        let lz = vec4<f32>(b0v.z, b1v.z, b2v.z, b3v.z);
        let hz = vec4<f32>(b4v.z, b5v.z, b6v.z, b7v.z);
        let lw = vec4<f32>(b0v.w, b1v.w, b2v.w, b3v.w);
        let hw = vec4<f32>(b4v.w, b5v.w, b6v.w, b7v.w);
        for (var i = 0u; i < RM; i++) {
            let a = av[i];
            acc0[i] = fma(vec4<f32>(a.w), lw, fma(vec4<f32>(a.z), lz, fma(vec4<f32>(a.y), ly, fma(vec4<f32>(a.x), lx, acc0[i]))));
            acc1[i] = fma(vec4<f32>(a.w), hw, fma(vec4<f32>(a.z), hz, fma(vec4<f32>(a.y), hy, fma(vec4<f32>(a.x), hx, acc1[i]))));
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

// `matmul_subgroup_rows16`: `matmul_subgroup` with 16-row blocks, for products with more
// than 8 rows. Each B value loaded feeds 16 rows instead of 8 (the 1x1x1 convs' 16-row
// products read their 32768-column B once, not twice); lane l loads rows l and l + 8 of
// the block for the subgroup. 32-row blocks ran 4x slower on lavapipe (the accumulators
// no longer fit). The accumulation loop is `matmul_subgroup`'s with twice the rows,
// written out again for the reason given in matmul.wgsl; change them together.
const SG_ROWS: u32 = 16u;

// one invocation per (split, batch, 16-row block, 8-column block), column blocks fastest
@compute @workgroup_size(WG)
fn matmul_subgroup_rows16(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let idx = ((wid.z * nwg.y + wid.y) * nwg.x + wid.x) * WG + lid;
    let col_blocks = (params.n + RN - 1u) / RN;
    let row_blocks = (params.m + SG_ROWS - 1u) / SG_ROWS;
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
    let row0 = rbk * SG_ROWS;
    let col0 = cbk * RN;
    let a0 = bt * params.a_batch_stride;
    let b0 = bt * params.b_batch_stride;

    // The rows of A this lane loads for its subgroup.
    let my_row_lo = min(row0 + lane % 8u, params.m - 1u);
    let my_row_hi = min(row0 + 8u + lane % 8u, params.m - 1u);
    var cols: array<u32, RN>;
    for (var j = 0u; j < RN; j++) {
        cols[j] = min(col0 + j, params.n - 1u);
    }

    var acc0: array<vec4<f32>, SG_ROWS>;
    var acc1: array<vec4<f32>, SG_ROWS>;
    for (var i = 0u; i < SG_ROWS; i++) {
        acc0[i] = vec4<f32>(0.0);
        acc1[i] = vec4<f32>(0.0);
    }
    for (var kk = k_begin; kk < k_end; kk++) {
        let bl = vec4<f32>(load_b(b0, kk, cols[0]), load_b(b0, kk, cols[1]), load_b(b0, kk, cols[2]), load_b(b0, kk, cols[3]));
        let bh = vec4<f32>(load_b(b0, kk, cols[4]), load_b(b0, kk, cols[5]), load_b(b0, kk, cols[6]), load_b(b0, kk, cols[7]));
        // subgroupBroadcast takes a constant lane: written out.
        let lo = load_a(a0, my_row_lo, kk);
        let hi = load_a(a0, my_row_hi, kk);
        var av: array<f32, SG_ROWS>;
        av[0] = subgroupBroadcast(lo, 0u);
        av[1] = subgroupBroadcast(lo, 1u);
        av[2] = subgroupBroadcast(lo, 2u);
        av[3] = subgroupBroadcast(lo, 3u);
        av[4] = subgroupBroadcast(lo, 4u);
        av[5] = subgroupBroadcast(lo, 5u);
        av[6] = subgroupBroadcast(lo, 6u);
        av[7] = subgroupBroadcast(lo, 7u);
        av[8] = subgroupBroadcast(hi, 0u);
        av[9] = subgroupBroadcast(hi, 1u);
        av[10] = subgroupBroadcast(hi, 2u);
        av[11] = subgroupBroadcast(hi, 3u);
        av[12] = subgroupBroadcast(hi, 4u);
        av[13] = subgroupBroadcast(hi, 5u);
        av[14] = subgroupBroadcast(hi, 6u);
        av[15] = subgroupBroadcast(hi, 7u);
        for (var i = 0u; i < SG_ROWS; i++) {
            let a = vec4<f32>(av[i]);
            acc0[i] = fma(a, bl, acc0[i]);
            acc1[i] = fma(a, bh, acc1[i]);
        }
    }

    let c0 = entry * params.c_batch_stride;
    for (var i = 0u; i < SG_ROWS; i++) {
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

// `matmul_subgroup_rows16_b4`: `matmul_subgroup_rows16` for B stored K x N (not TRANS_B),
// with a row's 8 columns of the block read as 2 vec4s instead of 8 floats: lavapipe loads
// lane by lane, so a vec4 costs about what a float does. D_occ's dX and attention's PV
// +29-35 %, the 1x1x1 convs' 16-row forwards +15-20 % (docs/benchmarks.md). The rest is
// `matmul_subgroup_rows16`'s, written out again; change them together. (B's vec4 view,
// `mat_b4`, is declared in matmul.wgsl.)

// one invocation per (split, batch, 16-row block, 8-column block), column blocks fastest
@compute @workgroup_size(WG)
fn matmul_subgroup_rows16_b4(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let idx = ((wid.z * nwg.y + wid.y) * nwg.x + wid.x) * WG + lid;
    let col_blocks = (params.n + RN - 1u) / RN;
    let row_blocks = (params.m + SG_ROWS - 1u) / SG_ROWS;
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
    let row0 = rbk * SG_ROWS;
    let col0 = cbk * RN;
    let a0 = bt * params.a_batch_stride;
    let b0 = bt * params.b_batch_stride;

    // The rows of A this lane loads for its subgroup.
    let my_row_lo = min(row0 + lane % 8u, params.m - 1u);
    let my_row_hi = min(row0 + 8u + lane % 8u, params.m - 1u);
    // B untransposed, n a multiple of 4: a row's 8 columns are 2 vec4s (the second
    // clamped to the row's last where n ends half-way through the block).
    let n4 = params.n / 4u;

    var acc0: array<vec4<f32>, SG_ROWS>;
    var acc1: array<vec4<f32>, SG_ROWS>;
    for (var i = 0u; i < SG_ROWS; i++) {
        acc0[i] = vec4<f32>(0.0);
        acc1[i] = vec4<f32>(0.0);
    }
    for (var kk = k_begin; kk < k_end; kk++) {
        let b_row = (b0 + kk * params.n) / 4u;
        let bl = mat_b4[b_row + cbk * 2u];
        let bh = mat_b4[b_row + min(cbk * 2u + 1u, n4 - 1u)];
        // subgroupBroadcast takes a constant lane: written out.
        let lo = load_a(a0, my_row_lo, kk);
        let hi = load_a(a0, my_row_hi, kk);
        var av: array<f32, SG_ROWS>;
        av[0] = subgroupBroadcast(lo, 0u);
        av[1] = subgroupBroadcast(lo, 1u);
        av[2] = subgroupBroadcast(lo, 2u);
        av[3] = subgroupBroadcast(lo, 3u);
        av[4] = subgroupBroadcast(lo, 4u);
        av[5] = subgroupBroadcast(lo, 5u);
        av[6] = subgroupBroadcast(lo, 6u);
        av[7] = subgroupBroadcast(lo, 7u);
        av[8] = subgroupBroadcast(hi, 0u);
        av[9] = subgroupBroadcast(hi, 1u);
        av[10] = subgroupBroadcast(hi, 2u);
        av[11] = subgroupBroadcast(hi, 3u);
        av[12] = subgroupBroadcast(hi, 4u);
        av[13] = subgroupBroadcast(hi, 5u);
        av[14] = subgroupBroadcast(hi, 6u);
        av[15] = subgroupBroadcast(hi, 7u);
        for (var i = 0u; i < SG_ROWS; i++) {
            let a = vec4<f32>(av[i]);
            acc0[i] = fma(a, bl, acc0[i]);
            acc1[i] = fma(a, bh, acc1[i]);
        }
    }

    let c0 = entry * params.c_batch_stride;
    for (var i = 0u; i < SG_ROWS; i++) {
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
                if (LEAKY) {
                    v = select(v * LEAKY_SLOPE, v, v > vec4<f32>(0.0));
                }
                mat_c4[(c0 + row * params.n + col) / 4u] = v;
            }
        }
    }
}
