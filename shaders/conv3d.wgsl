// Conv3d family: zero-halo padding of activations, forward, backward-input (gather
// form), backward-weight (split-K + reduce), bias gradient and the weight repacks.
//
// Layouts: activations [batch, channels, x, y, z] contiguous, z fastest; weight
// [c_out, c_in, k, k, k] (PyTorch). Kernel size and stride are specialization constants,
// so every loop over taps unrolls and all window indices are compile-time.
//
// Written for lavapipe, where each invocation is one SIMD lane and what costs is loads
// whose address differs between lanes (gathers): every channel block and batch index
// comes from the workgroup id, so weight (forward, backward-input) and output-gradient
// (backward-weight) loads have one address per workgroup and compile to scalar loads;
// activations are first copied into a zero halo (conv3d_pad), so the inner loops read
// without bounds checks, clamps or branches on the position. Each invocation of forward /
// backward-input owns CO_TILE (8) channels x Z_TILE (8) consecutive z positions (64
// accumulators; every gathered value feeds up to 8 x KSIZE FMAs); backward-weight owns
// 16 output channels x KSIZE kw taps for one (ci, kd, kh) and walks the z axis in
// windows of Z_TILE.

struct Conv3dParams {
    batch: u32,
    c_in: u32,
    c_out: u32,
    // c_out rounded up to CO_TILE (forward, its repack) or to BWW_CO (channels-last pack,
    // backward-weight, its reduce); c_in_padded: c_in rounded up to CO_TILE (input grad).
    c_out_padded: u32,
    in_x: u32,
    in_y: u32,
    in_z: u32,
    c_in_padded: u32,
    out_x: u32,
    out_y: u32,
    out_z: u32,
    // Weight-grad split-K: output rows (b, x, y) per split and the number of splits.
    rows_per_split: u32,
    splits: u32,
    // Element (or row) count for the elementwise entry points.
    count: u32,
    // First batch index of the chunk a launch works on (tensors over the binding cap run
    // in batch chunks; padded copies hold only the chunk).
    batch_offset: u32,
    // Zero halo in front of every axis of the padded copy (conv3d_pad).
    halo: u32,
    // conv3d_pad: source dims and channels.
    src_x: u32,
    src_y: u32,
    src_z: u32,
    src_c: u32,
    // Dims of the padded copy the main kernels read (x, y, z per channel).
    pad_x: u32,
    pad_y: u32,
    pad_z: u32,
    // backward-weight: first split of this chunk's launch in the partial buffer.
    split_offset: u32,
}

override KSIZE: u32 = 3u;
override STRIDE: u32 = 1u;
override PAD: u32 = 1u;
override WG: u32 = 64u;
// Forward without a bias binds another read-only buffer at binding 3 and never reads it.
override HAS_BIAS: bool = true;

const CO_TILE: u32 = 8u;
const Z_TILE: u32 = 8u;
// Capacity of the private z window: (Z_TILE - 1) * STRIDE + KSIZE for forward and the
// gather window of backward-input must fit (KSIZE <= 4, STRIDE <= 2, small PAD); the host
// rejects combinations that do not.
const WIN_MAX: u32 = 20u;
// The windows are read as vec4 (one load per 4 values): the padded copies put every
// window start on a multiple of 4 and hold whole vec4s past every window's end.
const WIN_VEC4: u32 = WIN_MAX / 4u;

@group(0) @binding(0) var<uniform> params: Conv3dParams;

// The engine folds large linear dispatches into y and z (Workgroups::Linear).
fn flat_index(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return ((wid.z * nwg.y + wid.y) * nwg.x + wid.x) * WG + lid;
}

// ---------------------------------------------------------------------------
// Weight repacks (run once per step; cheap).
// forward:  packed[((ci * K^3 + tap) * c_out_padded + co]  (zero for co >= c_out)
// backward-input: packed[((co * K^3 + tap) * c_in_padded + ci]  (zero for ci >= c_in)
// ---------------------------------------------------------------------------

@group(0) @binding(1) var<storage, read> repack_src: array<f32>;
@group(0) @binding(2) var<storage, read_write> repack_dst: array<f32>;

@compute @workgroup_size(WG)
fn conv3d_repack_weight_forward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    let taps = KSIZE * KSIZE * KSIZE;
    if (idx >= params.c_in * taps * params.c_out_padded) {
        return;
    }
    let co = idx % params.c_out_padded;
    let rest = idx / params.c_out_padded;
    let tap = rest % taps;
    let ci = rest / taps;
    var v = 0.0;
    if (co < params.c_out) {
        v = repack_src[(co * params.c_in + ci) * taps + tap];
    }
    repack_dst[idx] = v;
}

@compute @workgroup_size(WG)
fn conv3d_repack_weight_backward_input(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    let taps = KSIZE * KSIZE * KSIZE;
    if (idx >= params.c_out * taps * params.c_in_padded) {
        return;
    }
    let ci = idx % params.c_in_padded;
    let rest = idx / params.c_in_padded;
    let tap = rest % taps;
    let co = rest / taps;
    var v = 0.0;
    if (ci < params.c_in) {
        v = repack_src[(co * params.c_in + ci) * taps + tap];
    }
    repack_dst[idx] = v;
}

// Zero-halo copy: dst[b, c, u, v, w] = src[batch_offset + b, c, u - halo, v - halo,
// w - halo], zero outside the source; dst is [chunk, src_c, pad_x, pad_y, pad_z]. One
// invocation per z row (count = rows), so the index arithmetic is per row, not per value.
@compute @workgroup_size(WG)
fn conv3d_pad(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let row = flat_index(wid, nwg, lid);
    if (row >= params.count) {
        return;
    }
    let v = row % params.pad_y;
    let u = (row / params.pad_y) % params.pad_x;
    let bc = row / (params.pad_y * params.pad_x);
    let su = i32(u) - i32(params.halo);
    let sv = i32(v) - i32(params.halo);
    let row_inside = su >= 0 && su < i32(params.src_x) && sv >= 0 && sv < i32(params.src_y);
    let src_row = ((params.batch_offset * params.src_c + bc) * params.src_x
        + u32(clamp(su, 0, i32(params.src_x) - 1))) * params.src_y
        + u32(clamp(sv, 0, i32(params.src_y) - 1));
    let src_base = src_row * params.src_z;
    let dst_base = row * params.pad_z;
    let last = i32(params.src_z) - 1;
    for (var w = 0u; w < params.pad_z; w++) {
        let sw = i32(w) - i32(params.halo);
        let inside = row_inside && sw >= 0 && sw <= last;
        let value = repack_src[src_base + u32(clamp(sw, 0, last))];
        repack_dst[dst_base + w] = select(0.0, value, inside);
    }
}

// Output gradient to channels-last with the channel axis padded to c_out_padded and z
// padded with zeros to pad_z (a multiple of Z_TILE): dst[((b * out_x * out_y + row) *
// pad_z + z) * c_out_padded + c] for the chunk's batches. One invocation per (b, x, y, z)
// voxel (count = voxels of the chunk, padded z included).
@compute @workgroup_size(WG)
fn conv3d_pack_channels_last(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    if (idx >= params.count) {
        return;
    }
    let z = idx % params.pad_z;
    let row = idx / params.pad_z;
    let xy = params.out_x * params.out_y;
    let b = params.batch_offset + row / xy;
    let voxels = xy * params.out_z;
    let src = (b * params.c_out * params.out_x * params.out_y + row % xy) * params.out_z
        + min(z, params.out_z - 1u);
    let dst = idx * params.c_out_padded;
    for (var c = 0u; c < params.c_out_padded; c++) {
        var value = 0.0;
        if (c < params.c_out && z < params.out_z) {
            value = repack_src[src + c * voxels];
        }
        repack_dst[dst + c] = value;
    }
}

// ---------------------------------------------------------------------------
// Forward: y[b, co, o] = bias[co] + sum_{ci, tap} x[b, ci, o * STRIDE - PAD + tap] w[co, ci, tap]
// on the padded copy xp (halo PAD, pad_z covering every z block), so the window of output
// (ox, oy, z block) at tap (kd, kh) is xp[ox * STRIDE + kd, oy * STRIDE + kh, z0 * STRIDE ..].
// bindings: 1 xp (the chunk), 2 packed weight (forward repack), 3 bias [c_out], 4 y
// grid: x over (ox, oy, z block) lanes, y = 8-channel co block, z = batch within the chunk.
// ---------------------------------------------------------------------------

@group(0) @binding(1) var<storage, read> fwd_x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> fwd_w: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> fwd_bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> fwd_y: array<f32>;

@compute @workgroup_size(WG)
fn conv3d_forward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let z_blocks = (params.out_z + Z_TILE - 1u) / Z_TILE;
    let lanes = params.out_x * params.out_y * z_blocks;
    let lane = wid.x * WG + lid;
    // Lanes past the end compute a valid position's values and do not store them.
    let l = min(lane, lanes - 1u);
    let zb = l % z_blocks;
    let oy = (l / z_blocks) % params.out_y;
    let ox = l / (z_blocks * params.out_y);
    let cb = wid.y;
    let bl = wid.z;

    let py = params.pad_y;
    let pz = params.pad_z;
    let chan = params.pad_x * py * pz;
    let x_base = bl * params.c_in * chan + ((ox * STRIDE) * py + oy * STRIDE) * pz
        + zb * Z_TILE * STRIDE;
    let taps = KSIZE * KSIZE * KSIZE;
    // vec4 units per tap row of the packed weight
    let w_tap_stride = params.c_out_padded / 4u;

    var acc: array<vec4<f32>, 2u * Z_TILE>;
    for (var i = 0u; i < 2u * Z_TILE; i++) {
        acc[i] = vec4<f32>(0.0);
    }
    var win: array<vec4<f32>, WIN_VEC4>;

    for (var ci = 0u; ci < params.c_in; ci++) {
        for (var kd = 0u; kd < KSIZE; kd++) {
            for (var kh = 0u; kh < KSIZE; kh++) {
                let row = x_base + ci * chan + (kd * py + kh) * pz;
                for (var t = 0u; t < ((Z_TILE - 1u) * STRIDE + KSIZE + 3u) / 4u; t++) {
                    win[t] = fwd_x[row / 4u + t];
                }
                let w_row = ((ci * taps + (kd * KSIZE + kh) * KSIZE) * w_tap_stride) + cb * 2u;
                for (var kw = 0u; kw < KSIZE; kw++) {
                    let w0 = fwd_w[w_row + kw * w_tap_stride];
                    let w1 = fwd_w[w_row + kw * w_tap_stride + 1u];
                    for (var j = 0u; j < Z_TILE; j++) {
                        let xv = vec4<f32>(win[(j * STRIDE + kw) / 4u][(j * STRIDE + kw) % 4u]);
                        acc[2u * j] = fma(xv, w0, acc[2u * j]);
                        acc[2u * j + 1u] = fma(xv, w1, acc[2u * j + 1u]);
                    }
                }
            }
        }
    }

    if (lane >= lanes) {
        return;
    }
    let b = params.batch_offset + bl;
    let out_vox = params.out_x * params.out_y * params.out_z;
    let out_row = (ox * params.out_y + oy) * params.out_z;
    let oz0 = zb * Z_TILE;
    for (var j = 0u; j < Z_TILE; j++) {
        let oz = oz0 + j;
        if (oz >= params.out_z) {
            break;
        }
        for (var c = 0u; c < CO_TILE; c++) {
            let co = cb * CO_TILE + c;
            if (co < params.c_out) {
                let a = acc[2u * j + c / 4u];
                var v = a[c % 4u];
                if (HAS_BIAS) {
                    v += fwd_bias[co];
                }
                fwd_y[(b * params.c_out + co) * out_vox + out_row + oz] = v;
            }
        }
    }
}

// ---------------------------------------------------------------------------
// Backward-input: gx[b, ci, i] = sum_{co, tap : o * STRIDE - PAD + tap = i} gy[b, co, o] w[co, ci, tap]
// (the gather form of the transposed conv). The input positions are split by their
// phase (ix mod STRIDE, iy mod STRIDE), taken from the workgroup id, so which kd / kh taps
// hit is the same for every lane; Z_TILE is a multiple of STRIDE, so which taps hit which
// z position is known at compile time. gy is read from a padded copy gyp with halo
// params.halo and dims covering every window, so nothing is bounds-checked.
// bindings: 1 gyp (the chunk), 2 packed weight (backward-input repack), 3 gx
// grid: x over (ix / STRIDE, iy / STRIDE, z block) lanes, y = 8-channel ci block,
// z = batch within the chunk x STRIDE^2 phases.
// ---------------------------------------------------------------------------

@group(0) @binding(1) var<storage, read> bwi_gy: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> bwi_w: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> bwi_gx: array<f32>;

// floor((PAD + 1 - KSIZE) / STRIDE) without signed division: lowest window offset.
fn bwi_lo() -> i32 {
    return i32((PAD + STRIDE * KSIZE + 1u - KSIZE) / STRIDE) - i32(KSIZE);
}

@compute @workgroup_size(WG)
fn conv3d_backward_input(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let z_blocks = (params.in_z + Z_TILE - 1u) / Z_TILE;
    let hx = (params.in_x + STRIDE - 1u) / STRIDE;
    let hy = (params.in_y + STRIDE - 1u) / STRIDE;
    let lanes = hx * hy * z_blocks;
    let lane = wid.x * WG + lid;
    let l = min(lane, lanes - 1u);
    let zb = l % z_blocks;
    let iyh = (l / z_blocks) % hy;
    let ixh = l / (z_blocks * hy);
    let phase = wid.z % (STRIDE * STRIDE);
    let phase_x = phase / STRIDE;
    let phase_y = phase % STRIDE;
    let bl = wid.z / (STRIDE * STRIDE);
    let cb = wid.y;
    let ix = ixh * STRIDE + phase_x;
    let iy = iyh * STRIDE + phase_y;

    let iz0 = zb * Z_TILE;
    let lo = bwi_lo();
    // halo >= -lo, chosen by the host so that every window start is a multiple of 4
    let halo = params.halo;
    let hi = i32((Z_TILE - 1u + PAD) / STRIDE);
    let win_len = u32(hi - lo + 1);
    let py = params.pad_y;
    let pz = params.pad_z;
    let chan = params.pad_x * py * pz;
    let z_start = u32(i32(iz0 / STRIDE) + lo + i32(halo));
    let taps = KSIZE * KSIZE * KSIZE;
    let w_tap_stride = params.c_in_padded / 4u;

    var acc: array<vec4<f32>, 2u * Z_TILE>;
    for (var i = 0u; i < 2u * Z_TILE; i++) {
        acc[i] = vec4<f32>(0.0);
    }
    var win: array<vec4<f32>, WIN_VEC4>;

    for (var co = 0u; co < params.c_out; co++) {
        let chan_base = (bl * params.c_out + co) * chan;
        for (var kd = 0u; kd < KSIZE; kd++) {
            // ix + PAD - kd must be a multiple of STRIDE: the same for every lane (phase).
            if ((phase_x + PAD + STRIDE * KSIZE - kd) % STRIDE != 0u) {
                continue;
            }
            let od = (ix + PAD + STRIDE * halo - kd) / STRIDE;
            for (var kh = 0u; kh < KSIZE; kh++) {
                if ((phase_y + PAD + STRIDE * KSIZE - kh) % STRIDE != 0u) {
                    continue;
                }
                let oh = (iy + PAD + STRIDE * halo - kh) / STRIDE;
                let row = chan_base + (od * py + oh) * pz + z_start;
                for (var t = 0u; t < (win_len + 3u) / 4u; t++) {
                    win[t] = bwi_gy[row / 4u + t];
                }
                let w_row = ((co * taps + (kd * KSIZE + kh) * KSIZE) * w_tap_stride) + cb * 2u;
                for (var kw = 0u; kw < KSIZE; kw++) {
                    let w0 = bwi_w[w_row + kw * w_tap_stride];
                    let w1 = bwi_w[w_row + kw * w_tap_stride + 1u];
                    for (var j = 0u; j < Z_TILE; j++) {
                        // z offset j + PAD - kw must be a multiple of STRIDE (kept non-negative).
                        let shifted = j + PAD + STRIDE * KSIZE - kw;
                        if (shifted % STRIDE == 0u) {
                            let at = u32(i32(shifted / STRIDE) - i32(KSIZE) - lo);
                            let xv = vec4<f32>(win[at / 4u][at % 4u]);
                            acc[2u * j] = fma(xv, w0, acc[2u * j]);
                            acc[2u * j + 1u] = fma(xv, w1, acc[2u * j + 1u]);
                        }
                    }
                }
            }
        }
    }

    if (lane >= lanes || ix >= params.in_x || iy >= params.in_y) {
        return;
    }
    let b = params.batch_offset + bl;
    let in_vox = params.in_x * params.in_y * params.in_z;
    let in_row = (ix * params.in_y + iy) * params.in_z;
    for (var j = 0u; j < Z_TILE; j++) {
        let iz = iz0 + j;
        if (iz >= params.in_z) {
            break;
        }
        for (var c = 0u; c < CO_TILE; c++) {
            let ci = cb * CO_TILE + c;
            if (ci < params.c_in) {
                let a = acc[2u * j + c / 4u];
                bwi_gx[(b * params.c_in + ci) * in_vox + in_row + iz] = a[c % 4u];
            }
        }
    }
}

// ---------------------------------------------------------------------------
// Backward-weight, split-K: partial[split][co][ci][tap] (co up to c_out_padded)
// = sum over the split's output rows (b, ox, oy) and all oz of gy[b, co, o] xp[b, ci, o*S+tap]
// with xp the forward's padded copy of x (halo PAD) and gy packed channels-last with z
// padded by zeros to pad_z_gy = z_blocks * Z_TILE (conv3d_pack_channels_last).
// bindings: 1 xp (the chunk), 2 packed gy (the chunk), 3 partial
// [splits * c_out_padded * c_in * K^3]; here c_out_padded is c_out rounded up to BWW_CO.
// grid: x over (ci, kd, kh) lanes, y = 16-channel co block, z = split within the chunk.
// Every lane of a workgroup walks the same output voxels, so the gy loads are scalar.
// ---------------------------------------------------------------------------

@group(0) @binding(1) var<storage, read> bww_x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> bww_gy: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> bww_partial: array<f32>;

// Channel block of backward-weight: 16 output channels (four vec4 loads of the packed
// gradient) x KSIZE kw taps per invocation.
const BWW_CO: u32 = 16u;

@compute @workgroup_size(WG)
fn conv3d_backward_weight(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let lanes = params.c_in * KSIZE * KSIZE;
    let lane = wid.x * WG + lid;
    let l = min(lane, lanes - 1u);
    let kh = l % KSIZE;
    let kd = (l / KSIZE) % KSIZE;
    let ci = l / (KSIZE * KSIZE);
    let cb = wid.y;
    let split = wid.z;

    // Rows of this chunk: (b within the chunk, ox, oy).
    let rows = params.batch * params.out_x * params.out_y;
    let row_begin = split * params.rows_per_split;
    let row_end = min(row_begin + params.rows_per_split, rows);
    let py = params.pad_y;
    let pz = params.pad_z;
    let chan = params.pad_x * py * pz;
    let z_blocks = (params.out_z + Z_TILE - 1u) / Z_TILE;
    let gy_stride = params.c_out_padded / 4u;

    var acc: array<vec4<f32>, 16>;
    for (var i = 0u; i < 16u; i++) {
        acc[i] = vec4<f32>(0.0);
    }
    var win: array<vec4<f32>, WIN_VEC4>;

    for (var row = row_begin; row < row_end; row++) {
        let oy = row % params.out_y;
        let ox = (row / params.out_y) % params.out_x;
        let bl = row / (params.out_x * params.out_y);
        let x_row = (bl * params.c_in + ci) * chan + (ox * STRIDE + kd) * py * pz
            + (oy * STRIDE + kh) * pz;
        let gy_row = row * z_blocks * Z_TILE * gy_stride + cb * 4u;
        for (var zb = 0u; zb < z_blocks; zb++) {
            let x_z = x_row + zb * Z_TILE * STRIDE;
            for (var t = 0u; t < ((Z_TILE - 1u) * STRIDE + KSIZE + 3u) / 4u; t++) {
                win[t] = bww_x[x_z / 4u + t];
            }
            for (var j = 0u; j < Z_TILE; j++) {
                let g = gy_row + (zb * Z_TILE + j) * gy_stride;
                let g0 = bww_gy[g];
                let g1 = bww_gy[g + 1u];
                let g2 = bww_gy[g + 2u];
                let g3 = bww_gy[g + 3u];
                for (var kw = 0u; kw < KSIZE; kw++) {
                    let xv = vec4<f32>(win[(j * STRIDE + kw) / 4u][(j * STRIDE + kw) % 4u]);
                    acc[4u * kw] = fma(xv, g0, acc[4u * kw]);
                    acc[4u * kw + 1u] = fma(xv, g1, acc[4u * kw + 1u]);
                    acc[4u * kw + 2u] = fma(xv, g2, acc[4u * kw + 2u]);
                    acc[4u * kw + 3u] = fma(xv, g3, acc[4u * kw + 3u]);
                }
            }
        }
    }

    if (lane >= lanes) {
        return;
    }
    let taps = KSIZE * KSIZE * KSIZE;
    let split_base = (params.split_offset + split) * params.c_out_padded * params.c_in * taps;
    for (var kw = 0u; kw < KSIZE; kw++) {
        let tap = (kd * KSIZE + kh) * KSIZE + kw;
        for (var c = 0u; c < BWW_CO; c++) {
            let co = cb * BWW_CO + c;
            let a = acc[4u * kw + c / 4u];
            bww_partial[split_base + (co * params.c_in + ci) * taps + tap] = a[c % 4u];
        }
    }
}

// Sums the split-K partials into the PyTorch-layout weight gradient [c_out, c_in, K^3].
// bindings: 1 partial, 2 gw. count = c_out * c_in * K^3.
@group(0) @binding(1) var<storage, read> reduce_partial: array<f32>;
@group(0) @binding(2) var<storage, read_write> reduce_gw: array<f32>;

@compute @workgroup_size(WG)
fn conv3d_backward_weight_reduce(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    if (idx >= params.count) {
        return;
    }
    // Partials are laid out with c_out_padded rows; idx's co-major layout matches for co < c_out.
    let split_size = params.c_out_padded * params.c_in * KSIZE * KSIZE * KSIZE;
    var s = 0.0;
    for (var k = 0u; k < params.splits; k++) {
        s += reduce_partial[k * split_size + idx];
    }
    reduce_gw[idx] = s;
}

// Bias gradient gb[co] = sum over batch and voxels of gy[b, co, :]; one workgroup per co
// (dispatch x = c_out), a tree reduction in workgroup memory (WG must be a power of two).
// bindings: 1 gy, 2 gb
@group(0) @binding(1) var<storage, read> bias_gy: array<f32>;
@group(0) @binding(2) var<storage, read_write> bias_gb: array<f32>;
var<workgroup> bias_scratch: array<f32, 256>;

@compute @workgroup_size(WG)
fn conv3d_backward_bias(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let co = wid.x;
    let voxels = params.out_x * params.out_y * params.out_z;
    var s = 0.0;
    for (var b = 0u; b < params.batch; b++) {
        let base = (b * params.c_out + co) * voxels;
        for (var v = lid; v < voxels; v += WG) {
            s += bias_gy[base + v];
        }
    }
    bias_scratch[lid] = s;
    workgroupBarrier();
    for (var half = WG / 2u; half > 0u; half = half / 2u) {
        if (lid < half) {
            bias_scratch[lid] += bias_scratch[lid + half];
        }
        workgroupBarrier();
    }
    if (lid == 0u) {
        bias_gb[co] = bias_scratch[0];
    }
}
