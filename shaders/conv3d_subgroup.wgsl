// prelude: conv3d.wgsl
// conv3d_subgroup: conv3d.wgsl's forward, backward-input and backward-weight with their
// lane-uniform loads shared across a subgroup. Appended to conv3d.wgsl (its params,
// bindings and helpers) as a family of its own, compiled only where the device has
// SUBGROUP.
//
// lavapipe loads every storage value lane by lane, even when all 8 lanes of a subgroup read
// the same address. In forward / backward-input the lanes of a subgroup are neighbouring
// (z block, y pair, x) positions of one batch entry and one 8-channel block, so all of them
// load the same 2 * KSIZE weight vec4s per (channel, kd, kh); in backward-weight they are
// neighbouring (kd, ci) of one split and one channel block, so all of them load the same
// BWW_CO / 4 output-gradient vec4s per voxel. Here lane l loads the l-th and
// subgroupBroadcast (a register shuffle) hands it to the others (docs/benchmarks.md).
// Since every lane must reach the broadcasts, taps outside the volume are skipped after
// them (forward / backward-input) or computed as zeros (backward-weight), not skipped
// before.
//
// The forward twin comes in two: `conv3d_forward_subgroup_x4` (below it) loads its z
// windows as vec4s where the input's z extent allows.
//
// The host launches these only where whole subgroups share that block: a fixed subgroup
// size S dividing WG, subgroups of consecutive invocations, and the invocations per block
// a multiple of S (so whole subgroups also return together). The bodies are conv3d.wgsl's
// with that change, written out again because shared WGSL functions cost lavapipe up to
// 2x (docs/benchmarks.md); change them together.

// The forward twin's output as vec4s (same binding as fwd_y).
@group(0) @binding(4) var<storage, read_write> fwd_y4: array<vec4<f32>>;
// The input as vec4s (same binding as fwd_x): both twins read their z windows through it.
@group(0) @binding(1) var<storage, read> fwd_x4: array<vec4<f32>>;

// `conv3d_forward_subgroup` runs where x's z rows are not whole vec4s (the first conv's 33
// corners). lavapipe loads lane by lane, a vec4 for about the price of a float, so it loads
// the XA_LOADS aligned vec4s that cover a window and picks the window out of them by its
// start's offset (three selects per float): 3 loads instead of 9 per 8-z window of the
// first conv, whose forward this made 4-7 % faster (three interleaved runs; its vec4 stores
// are about 30 % of its time, docs/benchmarks.md). The host binds x rounded up to whole vec4s (`Storage::vec4_view_covers`), so
// the view reaches the last float of a tensor whose length is not a multiple of 4.
override XA_LOADS: u32 = ((Z_TILE - 1u) * STRIDE + KSIZE + 6u) / 4u;
// Capacity: the longest window (34) plus 3 floats of offset, in whole vec4s.
const XA_MAX: u32 = 40u;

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
    // The accumulators start at the bias: 8 loads, not one per stored vec4.
    var bias_lo = vec4<f32>(0.0);
    var bias_hi = vec4<f32>(0.0);
    if (HAS_BIAS) {
        let last = params.c_out - 1u;
        let c0 = cb * CO_TILE;
        bias_lo = vec4<f32>(fwd_bias[min(c0, last)], fwd_bias[min(c0 + 1u, last)], fwd_bias[min(c0 + 2u, last)], fwd_bias[min(c0 + 3u, last)]);
        bias_hi = vec4<f32>(fwd_bias[min(c0 + 4u, last)], fwd_bias[min(c0 + 5u, last)], fwd_bias[min(c0 + 6u, last)], fwd_bias[min(c0 + 7u, last)]);
    }
    var acc: array<vec4<f32>, 2u * Z_MAX * Y_TILE>;
    for (var i = 0u; i < Z_TILE * Y_TILE; i++) {
        acc[2u * i] = bias_lo;
        acc[2u * i + 1u] = bias_hi;
    }
    var win: array<f32, WIN_MAX>;
    var w: array<vec4<f32>, 2u * KMAX>;
    var xa: array<f32, XA_MAX>;
    let n4 = i32(arrayLength(&fwd_x4));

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
                    // The vec4s covering the window, then the window shifted out of them by
                    // its start's offset into the first (a lane's own: lanes hold other rows).
                    let first = i32(row) + iz_base;
                    let a0 = first >> 2u;
                    let off = u32(first & 3);
                    for (var k = 0u; k < XA_LOADS; k++) {
                        let v = fwd_x4[u32(clamp(a0 + i32(k), 0, n4 - 1))];
                        xa[4u * k] = v.x;
                        xa[4u * k + 1u] = v.y;
                        xa[4u * k + 2u] = v.z;
                        xa[4u * k + 3u] = v.w;
                    }
                    for (var t = 0u; t < (Z_TILE - 1u) * STRIDE + KSIZE; t++) {
                        let iz = iz_base + i32(t);
                        let inside = iz >= 0 && iz < in_z;
                        let v = select(select(xa[t], xa[t + 1u], off == 1u), select(xa[t + 2u], xa[t + 3u], off == 3u), off >= 2u);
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

    // Stored as vec4s along z (the host runs this entry only where out_z is a multiple
    // of 4): lavapipe stores lane by lane, and with few FMAs per output (the 1->8 k2
    // first conv: 8) the stores are most of the work.
    let out_vox = params.out_x * params.out_y * params.out_z;
    for (var q = 0u; q < Y_TILE; q++) {
        let oy = oy0 + q;
        if (oy >= params.out_y) {
            break;
        }
        let out_row = (ox * params.out_y + oy) * params.out_z;
        for (var j = 0u; j < Z_TILE; j += 4u) {
            let oz = oz0 + j;
            if (oz >= params.out_z) {
                break;
            }
            let a = (q * Z_TILE + j) * 2u;
            // The 4 z positions of 4 channels: a 4 x 4 transpose with constant components.
            let stride4 = out_vox / 4u;
            let first = cb * CO_TILE;
            for (var h = 0u; h < 2u; h++) {
                let p0 = acc[a + h];
                let p1 = acc[a + 2u + h];
                let p2 = acc[a + 4u + h];
                let p3 = acc[a + 6u + h];
                let c0 = first + 4u * h;
                let at = ((b * params.c_out + c0) * out_vox + out_row + oz) / 4u;
                if (c0 < params.c_out) {
                    fwd_y4[at] = vec4<f32>(p0.x, p1.x, p2.x, p3.x);
                }
                if (c0 + 1u < params.c_out) {
                    fwd_y4[at + stride4] = vec4<f32>(p0.y, p1.y, p2.y, p3.y);
                }
                if (c0 + 2u < params.c_out) {
                    fwd_y4[at + 2u * stride4] = vec4<f32>(p0.z, p1.z, p2.z, p3.z);
                }
                if (c0 + 3u < params.c_out) {
                    fwd_y4[at + 3u * stride4] = vec4<f32>(p0.w, p1.w, p2.w, p3.w);
                }
            }
        }
    }
}

// `conv3d_forward_subgroup_x4`: the forward twin with its z windows loaded as vec4s, for
// inputs whose z extent is a multiple of 4 (every layer of the configs but the first conv,
// whose 33 corners leave rows unaligned). lavapipe loads lane by lane, so a vec4 load
// costs about what a scalar one does: 6 loads instead of 18 per window of a 16-z block
// (9 instead of 33 with stride 2). Forward +25-30 % on the k3 layers, the stride-1 input
// gradients (which run on it) +33 % (docs/benchmarks.md). The rest is
// `conv3d_forward_subgroup`'s, written out again for the reason given above; change them
// together.
// The window starts X4_OFF floats into its first vec4 (oz0 * STRIDE is a multiple of 4
// since Z_TILE is), and spans X4_LOADS vec4s. The last of them may write up to 3 floats
// past the window: win holds WIN_MAX (34), the longest window + 3 is 21.
override X4_OFF: u32 = (4u - PAD % 4u) % 4u;
override X4_LOADS: u32 = ((Z_TILE - 1u) * STRIDE + KSIZE + X4_OFF + 3u) / 4u;

@compute @workgroup_size(WG)
fn conv3d_forward_subgroup_x4(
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
    let in_z4 = i32(params.in_z / 4u);
    // The window starts X4_OFF floats into its first vec4 (oz0 * STRIDE is a multiple of 4).
    let b4 = (iz_base - i32(X4_OFF)) / 4;
    let in_vox = params.in_x * params.in_y * params.in_z;
    let taps = KSIZE * KSIZE * KSIZE;
    // vec4 units per tap row of the packed weight
    let w_tap_stride = params.c_out_padded / 4u;

    // acc[(q * Z_TILE + j) * 2 + h]: output row oy0 + q, z oz0 + j, channels 4h..4h+3
    // The accumulators start at the bias: 8 loads, not one per stored vec4.
    var bias_lo = vec4<f32>(0.0);
    var bias_hi = vec4<f32>(0.0);
    if (HAS_BIAS) {
        let last = params.c_out - 1u;
        let c0 = cb * CO_TILE;
        bias_lo = vec4<f32>(fwd_bias[min(c0, last)], fwd_bias[min(c0 + 1u, last)], fwd_bias[min(c0 + 2u, last)], fwd_bias[min(c0 + 3u, last)]);
        bias_hi = vec4<f32>(fwd_bias[min(c0 + 4u, last)], fwd_bias[min(c0 + 5u, last)], fwd_bias[min(c0 + 6u, last)], fwd_bias[min(c0 + 7u, last)]);
    }
    var acc: array<vec4<f32>, 2u * Z_MAX * Y_TILE>;
    for (var i = 0u; i < Z_TILE * Y_TILE; i++) {
        acc[2u * i] = bias_lo;
        acc[2u * i + 1u] = bias_hi;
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
                    let row4 = (x_chan + (u32(ix) * params.in_y + u32(iy)) * params.in_z) / 4u;
                    for (var i = 0u; i < X4_LOADS; i++) {
                        // vec4s lie wholly inside or outside the row (in_z a multiple of 4)
                        let c4 = b4 + i32(i);
                        let inside = c4 >= 0 && c4 < in_z4;
                        let v = select(vec4<f32>(0.0), fwd_x4[row4 + u32(clamp(c4, 0, in_z4 - 1))], inside);
                        // window position of v.x (constant once the loop unrolls)
                        let t0 = i32(4u * i) - i32(X4_OFF);
                        if (t0 >= 0) {
                            win[t0] = v.x;
                        }
                        if (t0 + 1 >= 0) {
                            win[t0 + 1] = v.y;
                        }
                        if (t0 + 2 >= 0) {
                            win[t0 + 2] = v.z;
                        }
                        win[t0 + 3] = v.w;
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

    // Stored as vec4s along z (the host runs this entry only where out_z is a multiple
    // of 4): lavapipe stores lane by lane, and with few FMAs per output (the 1->8 k2
    // first conv: 8) the stores are most of the work.
    let out_vox = params.out_x * params.out_y * params.out_z;
    for (var q = 0u; q < Y_TILE; q++) {
        let oy = oy0 + q;
        if (oy >= params.out_y) {
            break;
        }
        let out_row = (ox * params.out_y + oy) * params.out_z;
        for (var j = 0u; j < Z_TILE; j += 4u) {
            let oz = oz0 + j;
            if (oz >= params.out_z) {
                break;
            }
            let a = (q * Z_TILE + j) * 2u;
            // The 4 z positions of 4 channels: a 4 x 4 transpose with constant components.
            let stride4 = out_vox / 4u;
            let first = cb * CO_TILE;
            for (var h = 0u; h < 2u; h++) {
                let p0 = acc[a + h];
                let p1 = acc[a + 2u + h];
                let p2 = acc[a + 4u + h];
                let p3 = acc[a + 6u + h];
                let c0 = first + 4u * h;
                let at = ((b * params.c_out + c0) * out_vox + out_row + oz) / 4u;
                if (c0 < params.c_out) {
                    fwd_y4[at] = vec4<f32>(p0.x, p1.x, p2.x, p3.x);
                }
                if (c0 + 1u < params.c_out) {
                    fwd_y4[at + stride4] = vec4<f32>(p0.y, p1.y, p2.y, p3.y);
                }
                if (c0 + 2u < params.c_out) {
                    fwd_y4[at + 2u * stride4] = vec4<f32>(p0.z, p1.z, p2.z, p3.z);
                }
                if (c0 + 3u < params.c_out) {
                    fwd_y4[at + 3u * stride4] = vec4<f32>(p0.w, p1.w, p2.w, p3.w);
                }
            }
        }
    }
}

// The input-gradient twin's output as vec4s (same binding as bwi_gx).
@group(0) @binding(3) var<storage, read_write> bwi_gx4: array<vec4<f32>>;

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
        // vec4 stores along z, as in the forward twin (in_z a multiple of 4).
        for (var j = 0u; j < Z_TILE; j += 4u) {
            let iz = iz0 + j;
            if (iz >= params.in_z) {
                break;
            }
            let a = (q * Z_TILE + j) * 2u;
            for (var c = 0u; c < CO_TILE; c++) {
                let ci = cb * CO_TILE + c;
                if (ci < params.c_in) {
                    let h = c / 4u;
                    let v = vec4<f32>(acc[a + h][c % 4u], acc[a + 2u + h][c % 4u], acc[a + 4u + h][c % 4u], acc[a + 6u + h][c % 4u]);
                    bwi_gx4[((b * params.c_in + ci) * in_vox + in_row + iz) / 4u] = v;
                }
            }
        }
    }
}

@compute @workgroup_size(WG)
fn conv3d_backward_weight_subgroup(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    let co_blocks = params.c_out_padded / BWW_CO;
    let per_split = co_blocks * params.c_in * KSIZE;
    if (idx >= params.splits * per_split) {
        return;
    }
    var r = idx;
    let kd = r % KSIZE;
    r = r / KSIZE;
    let ci = r % params.c_in;
    r = r / params.c_in;
    let cb = r % co_blocks;
    let split = r / co_blocks;

    let rows = params.batch * params.out_x * params.out_y;
    let row_begin = split * params.rows_per_split;
    let row_end = min(row_begin + params.rows_per_split, rows);
    let in_vox = params.in_x * params.in_y * params.in_z;
    let out_vox = params.out_x * params.out_y * params.out_z;
    let in_z = i32(params.in_z);
    let gy_stride = params.c_out_padded / 4u;

    // acc[(kh * KSIZE + kw) * BWW_CO / 4 + h]: tap (kd, kh, kw), channels 4h..4h+3 of the block
    var acc: array<vec4<f32>, 4u * KMAX * KMAX>;
    for (var i = 0u; i < (BWW_CO / 4u) * KSIZE * KSIZE; i++) {
        acc[i] = vec4<f32>(0.0);
    }
    var x_row: array<u32, KMAX>;
    var row_ok: array<bool, KMAX>;

    for (var row = row_begin; row < row_end; row++) {
        let oy = row % params.out_y;
        let ox = (row / params.out_y) % params.out_x;
        let b = row / (params.out_x * params.out_y);
        // Lanes of other kd share this row's gradient loads, so a kd tap outside the input
        // is not skipped: its rows read clamped and add zeros.
        let ix = i32(ox * STRIDE + kd) - i32(PAD);
        let ix_inside = ix >= 0 && ix < i32(params.in_x);
        let ix_c = u32(clamp(ix, 0, i32(params.in_x) - 1));
        // The kh rows of x; a row outside the input reads a clamped row and adds zeros.
        for (var kh = 0u; kh < KSIZE; kh++) {
            let iy = i32(oy * STRIDE + kh) - i32(PAD);
            row_ok[kh] = ix_inside && iy >= 0 && iy < i32(params.in_y);
            let iy_c = u32(clamp(iy, 0, i32(params.in_y) - 1));
            x_row[kh] = (b * params.c_in + ci) * in_vox + (ix_c * params.in_y + iy_c) * params.in_z;
        }
        let gy_row = ((b * out_vox) + (ox * params.out_y + oy) * params.out_z) * gy_stride
            + cb * (BWW_CO / 4u);
        // The x window of each kh row, x[iz0 + kw], slides along z with oz: each step keeps
        // the KSIZE - STRIDE values it shares with the last one and loads STRIDE new ones
        // (a third of the loads for kernel 3, stride 1).
        var win: array<array<f32, KMAX>, KMAX>;
        for (var kh = 0u; kh < KSIZE; kh++) {
            for (var kw = 0u; kw < KSIZE; kw++) {
                win[kh][kw] = bww_x_at(x_row[kh], row_ok[kh], i32(kw) - i32(PAD), in_z);
            }
        }
        for (var oz = 0u; oz < params.out_z; oz++) {
            // The BWW_CO channels of gy at this voxel feed all KSIZE^2 (kh, kw) taps.
            let g = gy_row + oz * gy_stride;
            // Lane l loads vec4 l of them; the subgroup shares all.
            let mine = bww_gy[g + min(lane % 4u, BWW_CO / 4u - 1u)];
            let g0 = subgroupBroadcast(mine, 0u);
            let g1 = subgroupBroadcast(mine, 1u);
            var g2 = vec4<f32>(0.0);
            var g3 = vec4<f32>(0.0);
            if (BWW_CO == 16u) {
                g2 = subgroupBroadcast(mine, 2u);
                g3 = subgroupBroadcast(mine, 3u);
            }
            for (var kh = 0u; kh < KSIZE; kh++) {
                for (var kw = 0u; kw < KSIZE; kw++) {
                    let xv = vec4<f32>(win[kh][kw]);
                    let a = (kh * KSIZE + kw) * (BWW_CO / 4u);
                    acc[a] = fma(xv, g0, acc[a]);
                    acc[a + 1u] = fma(xv, g1, acc[a + 1u]);
                    if (BWW_CO == 16u) {
                        acc[a + 2u] = fma(xv, g2, acc[a + 2u]);
                        acc[a + 3u] = fma(xv, g3, acc[a + 3u]);
                    }
                }
            }
            // Slide to oz + 1 (after the last oz this reads clamped, unused values).
            let iz_next = i32((oz + 1u) * STRIDE) - i32(PAD);
            for (var kh = 0u; kh < KSIZE; kh++) {
                for (var kw = 0u; kw < KSIZE; kw++) {
                    if (kw + STRIDE < KSIZE) {
                        win[kh][kw] = win[kh][kw + STRIDE];
                    } else {
                        win[kh][kw] = bww_x_at(x_row[kh], row_ok[kh], iz_next + i32(kw), in_z);
                    }
                }
            }
        }
    }

    let taps = KSIZE * KSIZE * KSIZE;
    let split_base = split * params.c_out_padded * params.c_in * taps;
    for (var kh = 0u; kh < KSIZE; kh++) {
        for (var kw = 0u; kw < KSIZE; kw++) {
            let tap = (kd * KSIZE + kh) * KSIZE + kw;
            // Constant components (an indexed one cost the forward twin 16-36 %).
            let co_stride = params.c_in * taps;
            for (var h = 0u; h < BWW_CO / 4u; h++) {
                let a = acc[(kh * KSIZE + kw) * (BWW_CO / 4u) + h];
                let at = split_base + ((cb * BWW_CO + 4u * h) * params.c_in + ci) * taps + tap;
                bww_partial[at] = a.x;
                bww_partial[at + co_stride] = a.y;
                bww_partial[at + 2u * co_stride] = a.z;
                bww_partial[at + 3u * co_stride] = a.w;
            }
        }
    }
}
