// conv3d_subgroup: forward and backward-input of conv3d.wgsl with the weights shared across
// a subgroup. Appended to conv3d.wgsl (its params, bindings and helpers) as a family of its
// own, compiled only where the device has SUBGROUP.
//
// The lanes of a subgroup are neighbouring (z block, y pair, x) positions of one batch
// entry and one 8-channel block, so in conv3d_forward / conv3d_backward_input all of them
// load the same 2 * KSIZE weight vec4s per (channel, kd, kh), each lane by lane on
// lavapipe. Here lane l loads the l-th and subgroupBroadcast (a register shuffle) hands it
// to the others: 1 weight load per lane instead of 6 for kernel 3 (docs/benchmarks.md).
// Since every lane must reach the broadcasts, the kd taps outside the volume are skipped
// after them, not before.
//
// The host launches these only where whole subgroups share (b, channel block): a fixed
// subgroup size S dividing WG, subgroups of consecutive invocations, and the invocations
// per (b, channel block) a multiple of S (so whole subgroups also return together). The
// bodies are conv3d.wgsl's with that change, written out again because shared WGSL
// functions cost lavapipe up to 2x (docs/benchmarks.md); change them together.

@compute @workgroup_size(WG)
fn conv3d_forward_subgroup(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    let z_blocks = (params.out_z + Z_TILE - 1u) / Z_TILE;
    let y_pairs = (params.out_y + Y_TILE - 1u) / Y_TILE;
    let co_blocks = params.c_out_padded / CO_TILE;
    if (idx >= params.batch * co_blocks * params.out_x * y_pairs * z_blocks) {
        return;
    }
    var r = idx;
    let zb = r % z_blocks;
    r = r / z_blocks;
    let oy0 = (r % y_pairs) * Y_TILE;
    r = r / y_pairs;
    let ox = r % params.out_x;
    r = r / params.out_x;
    let cb = r % co_blocks;
    let b = r / co_blocks;

    let oz0 = zb * Z_TILE;
    let iz_base = i32(oz0 * STRIDE) - i32(PAD);
    let in_z = i32(params.in_z);
    let in_vox = params.in_x * params.in_y * params.in_z;
    let taps = KSIZE * KSIZE * KSIZE;
    // vec4 units per tap row of the packed weight
    let w_tap_stride = params.c_out_padded / 4u;

    // acc[(q * Z_TILE + j) * 2 + h]: output row oy0 + q, z oz0 + j, channels 4h..4h+3
    var acc: array<vec4<f32>, 2u * Z_MAX * Y_TILE>;
    for (var i = 0u; i < 2u * Z_TILE * Y_TILE; i++) {
        acc[i] = vec4<f32>(0.0);
    }
    var win: array<f32, WIN_MAX>;
    var w: array<vec4<f32>, 2u * KMAX>;

    for (var ci = 0u; ci < params.c_in; ci++) {
        let x_chan = (b * params.c_in + ci) * in_vox;
        let w_ci = ci * taps;
        for (var kd = 0u; kd < KSIZE; kd++) {
            let ix = i32(ox * STRIDE + kd) - i32(PAD);
            let ix_inside = ix >= 0 && ix < i32(params.in_x);
            for (var kh = 0u; kh < KSIZE; kh++) {
                // The 2 * KSIZE weight vec4s of this (ci, kd, kh), one per lane, shared
                // before any lane skips (every lane must reach the broadcasts).
                let w_row = ((w_ci + (kd * KSIZE + kh) * KSIZE) * w_tap_stride) + cb * 2u;
                let mine_t = min(lane % 8u, 2u * KSIZE - 1u);
                let mine = fwd_w[w_row + (mine_t / 2u) * w_tap_stride + mine_t % 2u];
                // subgroupBroadcast takes a constant lane: written out (w[6..8] unused for k3)
                w[0] = subgroupBroadcast(mine, 0u);
                w[1] = subgroupBroadcast(mine, 1u);
                w[2] = subgroupBroadcast(mine, 2u);
                w[3] = subgroupBroadcast(mine, 3u);
                w[4] = subgroupBroadcast(mine, 4u);
                w[5] = subgroupBroadcast(mine, 5u);
                w[6] = subgroupBroadcast(mine, 6u);
                w[7] = subgroupBroadcast(mine, 7u);
                if (!ix_inside) {
                    continue;
                }
                for (var q = 0u; q < Y_TILE; q++) {
                    let iy = i32((oy0 + q) * STRIDE + kh) - i32(PAD);
                    if (oy0 + q >= params.out_y || iy < 0 || iy >= i32(params.in_y)) {
                        continue;
                    }
                    let row = x_chan + (u32(ix) * params.in_y + u32(iy)) * params.in_z;
                    for (var t = 0u; t < (Z_TILE - 1u) * STRIDE + KSIZE; t++) {
                        let iz = iz_base + i32(t);
                        let inside = iz >= 0 && iz < in_z;
                        let v = fwd_x[row + u32(clamp(iz, 0, in_z - 1))];
                        win[t] = select(0.0, v, inside);
                    }
                    for (var kw = 0u; kw < KSIZE; kw++) {
                        for (var j = 0u; j < Z_TILE; j++) {
                            let xv = vec4<f32>(win[j * STRIDE + kw]);
                            let a = (q * Z_TILE + j) * 2u;
                            acc[a] = fma(xv, w[2u * kw], acc[a]);
                            acc[a + 1u] = fma(xv, w[2u * kw + 1u], acc[a + 1u]);
                        }
                    }
                }
            }
        }
    }

    let out_vox = params.out_x * params.out_y * params.out_z;
    for (var q = 0u; q < Y_TILE; q++) {
        let oy = oy0 + q;
        if (oy >= params.out_y) {
            break;
        }
        let out_row = (ox * params.out_y + oy) * params.out_z;
        for (var j = 0u; j < Z_TILE; j++) {
            let oz = oz0 + j;
            if (oz >= params.out_z) {
                break;
            }
            for (var c = 0u; c < CO_TILE; c++) {
                let co = cb * CO_TILE + c;
                if (co < params.c_out) {
                    let a = acc[(q * Z_TILE + j) * 2u + c / 4u];
                    var v = a[c % 4u];
                    if (HAS_BIAS) {
                        v += fwd_bias[co];
                    }
                    fwd_y[(b * params.c_out + co) * out_vox + out_row + oz] = v;
                }
            }
        }
    }
}

@compute @workgroup_size(WG)
fn conv3d_backward_input_subgroup(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    let z_blocks = (params.in_z + Z_TILE - 1u) / Z_TILE;
    let y_pairs = (params.in_y + Y_TILE - 1u) / Y_TILE;
    let ci_blocks = params.c_in_padded / CO_TILE;
    if (idx >= params.batch * ci_blocks * params.in_x * y_pairs * z_blocks) {
        return;
    }
    var r = idx;
    let zb = r % z_blocks;
    r = r / z_blocks;
    // Rows Y_TILE * pair + q in parity-major order: with STRIDE 2 both rows of a pair
    // usually share a parity, so they use the same kh taps and the same loaded weights.
    let y_first = (r % y_pairs) * Y_TILE;
    r = r / y_pairs;
    let ix = parity_major(r % params.in_x, params.in_x);
    r = r / params.in_x;
    let cb = r % ci_blocks;
    let b = r / ci_blocks;
    var iy: array<u32, Y_TILE>;
    for (var q = 0u; q < Y_TILE; q++) {
        iy[q] = parity_major(min(y_first + q, params.in_y - 1u), params.in_y);
    }

    let iz0 = zb * Z_TILE;
    let lo = bwi_lo();
    let hi = i32((Z_TILE - 1u + PAD) / STRIDE);
    let win_len = u32(hi - lo + 1);
    let oz_base = i32(iz0 / STRIDE) + lo;
    let out_z = i32(params.out_z);
    let out_vox = params.out_x * params.out_y * params.out_z;
    let taps = KSIZE * KSIZE * KSIZE;
    let w_tap_stride = params.c_in_padded / 4u;

    // acc[(q * Z_TILE + j) * 2 + h]: input row iy[q], z iz0 + j, channels 4h..4h+3
    var acc: array<vec4<f32>, 2u * Z_MAX * Y_TILE>;
    for (var i = 0u; i < 2u * Z_TILE * Y_TILE; i++) {
        acc[i] = vec4<f32>(0.0);
    }
    var win: array<f32, WIN_MAX>;
    var w: array<vec4<f32>, 2u * KMAX>;

    for (var co = 0u; co < params.c_out; co++) {
        let gy_chan = (b * params.c_out + co) * out_vox;
        let w_co = co * taps;
        for (var kd = 0u; kd < KSIZE; kd++) {
            let td = i32(ix + PAD) - i32(kd);
            let kd_hits = td >= 0 && (u32(td) % STRIDE) == 0u && u32(td) / STRIDE < params.out_x;
            let od = u32(max(td, 0)) / STRIDE;
            for (var kh = 0u; kh < KSIZE; kh++) {
                // As in the forward: the weights shared before any lane skips.
                let w_row = ((w_co + (kd * KSIZE + kh) * KSIZE) * w_tap_stride) + cb * 2u;
                let mine_t = min(lane % 8u, 2u * KSIZE - 1u);
                let mine = bwi_w[w_row + (mine_t / 2u) * w_tap_stride + mine_t % 2u];
                // subgroupBroadcast takes a constant lane: written out (w[6..8] unused for k3)
                w[0] = subgroupBroadcast(mine, 0u);
                w[1] = subgroupBroadcast(mine, 1u);
                w[2] = subgroupBroadcast(mine, 2u);
                w[3] = subgroupBroadcast(mine, 3u);
                w[4] = subgroupBroadcast(mine, 4u);
                w[5] = subgroupBroadcast(mine, 5u);
                w[6] = subgroupBroadcast(mine, 6u);
                w[7] = subgroupBroadcast(mine, 7u);
                if (!kd_hits) {
                    continue;
                }
                for (var q = 0u; q < Y_TILE; q++) {
                    let th = i32(iy[q] + PAD) - i32(kh);
                    if (y_first + q >= params.in_y || th < 0 || (u32(th) % STRIDE) != 0u
                        || u32(th) / STRIDE >= params.out_y) {
                        continue;
                    }
                    let oh = u32(th) / STRIDE;
                    let row = gy_chan + (od * params.out_y + oh) * params.out_z;
                    for (var t = 0u; t < win_len; t++) {
                        let oz = oz_base + i32(t);
                        let inside = oz >= 0 && oz < out_z;
                        let v = bwi_gy[row + u32(clamp(oz, 0, out_z - 1))];
                        win[t] = select(0.0, v, inside);
                    }
                    for (var kw = 0u; kw < KSIZE; kw++) {
                        for (var j = 0u; j < Z_TILE; j++) {
                            // z offset j + PAD - kw must be a multiple of STRIDE (kept non-negative).
                            let shifted = j + PAD + STRIDE * KSIZE - kw;
                            if (shifted % STRIDE == 0u) {
                                let xv = vec4<f32>(win[u32(i32(shifted / STRIDE) - i32(KSIZE) - lo)]);
                                let a = (q * Z_TILE + j) * 2u;
                                acc[a] = fma(xv, w[2u * kw], acc[a]);
                                acc[a + 1u] = fma(xv, w[2u * kw + 1u], acc[a + 1u]);
                            }
                        }
                    }
                }
            }
        }
    }

    let in_vox = params.in_x * params.in_y * params.in_z;
    for (var q = 0u; q < Y_TILE; q++) {
        if (y_first + q >= params.in_y) {
            break;
        }
        let in_row = (ix * params.in_y + iy[q]) * params.in_z;
        for (var j = 0u; j < Z_TILE; j++) {
            let iz = iz0 + j;
            if (iz >= params.in_z) {
                break;
            }
            for (var c = 0u; c < CO_TILE; c++) {
                let ci = cb * CO_TILE + c;
                if (ci < params.c_in) {
                    let a = acc[(q * Z_TILE + j) * 2u + c / 4u];
                    bwi_gx[(b * params.c_in + ci) * in_vox + in_row + iz] = a[c % 4u];
                }
            }
        }
    }
}

