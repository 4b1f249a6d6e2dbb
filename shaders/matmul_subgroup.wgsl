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
