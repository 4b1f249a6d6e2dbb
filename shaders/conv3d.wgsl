// Conv3d family: forward, backward-input, backward-weight (split-K + reduce), bias
// gradient, weight repacks, the channels-last pack. The host runs the input gradient of a
// stride-1 conv on the forward entry (gy as x, the backward-input repack with FLIP_TAPS as
// the weight, padding k - 1 - pad), so the backward-input entries run for stride 2 only.
//
// Layouts: activations [batch, channels, x, y, z] contiguous, z fastest; weight
// [c_out, c_in, k, k, k] (PyTorch). The GEMM-like entry points read a repacked weight
// whose innermost axis is a channel block padded to CO_TILE, so 8 channels are two
// vec4 loads. Kernel size, stride and padding are specialization constants: with them
// known at pipeline creation every loop over taps unrolls and all window indices are
// compile-time, which keeps the accumulators and windows in registers.
//
// Each invocation of forward / backward-input owns CO_TILE (8) channels x Y_TILE (2) y
// rows x Z_TILE (16; 8 for extents <= 8; 4 for <= 4) consecutive z positions: up to 256
// independent accumulators; every loaded input value feeds 8 FMAs and every loaded weight
// 2 * Z_TILE. Backward-weight owns BWW_CO channels x KSIZE^2 taps and slides an x window
// along z; convs with at most 8 (ci, tap) pairs (the 1-channel first conv) take
// backward_weight_lanes instead, 8 channels x all pairs per invocation. lavapipe (Mesa 25.0) runs each invocation on a SIMD lane and loads a
// storage value whose index is not a constant lane by lane (a branch and a bounds check
// per lane), so loads per FMA, not arithmetic or register spills, set the speed.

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
    // Element count for the elementwise entry points (repacks, upsample, reduce).
    count: u32,
    _pad0: u32,
    _pad1: u32,
}

override KSIZE: u32 = 3u;
override STRIDE: u32 = 1u;
override PAD: u32 = 1u;
override WG: u32 = 64u;
// Forward without a bias binds another read-only buffer at binding 3 and never reads it.
override HAS_BIAS: bool = true;

const CO_TILE: u32 = 8u;
// z positions per invocation of forward / backward-input: 4, 8 or 16 (the host picks 16
// for extents above 8 and 4 for extents up to 4; a block twice the extent would compute as
// many idle positions as real).
override Z_TILE: u32 = 16u;
// Largest Z_TILE (sizes the private accumulators).
const Z_MAX: u32 = 16u;
// Output (forward) / input (backward-input) y rows per invocation: the weights loaded for
// one (channel, kd, kh) feed both rows, which halves the weight loads per FMA.
const Y_TILE: u32 = 2u;
// Largest KSIZE (sizes the private weight row).
const KMAX: u32 = 4u;
// Capacity of the private z window: (Z_TILE - 1) * STRIDE + KSIZE for forward and the
// gather window of backward-input must fit (KSIZE <= 4, STRIDE <= 2, small PAD); the host
// rejects combinations that do not.
const WIN_MAX: u32 = 34u;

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

// One invocation per 4 neighbouring packed channels (the padded channel counts are
// multiples of 8), stored as one vec4: lavapipe stores lane by lane and divides lane by
// lane, so that is a quarter of the stores and index divisions of one per float.
@group(0) @binding(1) var<storage, read> repack_src: array<f32>;
@group(0) @binding(2) var<storage, read_write> repack_dst4: array<vec4<f32>>;
// (the channels-last pack below writes floats through the same binding)
@group(0) @binding(2) var<storage, read_write> repack_dst: array<f32>;

@compute @workgroup_size(WG)
fn conv3d_repack_weight_forward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    let taps = KSIZE * KSIZE * KSIZE;
    let quads = params.c_out_padded / 4u;
    if (idx >= params.c_in * taps * quads) {
        return;
    }
    let co = 4u * (idx % quads);
    let rest = idx / quads;
    let tap = rest % taps;
    let ci = rest / taps;
    // channels past c_out read the last one's weight and store zero
    let last = params.c_out - 1u;
    let step = params.c_in * taps;
    let first = ci * taps + tap;
    let v = vec4<f32>(
        repack_src[min(co, last) * step + first],
        repack_src[min(co + 1u, last) * step + first],
        repack_src[min(co + 2u, last) * step + first],
        repack_src[min(co + 3u, last) * step + first],
    );
    let keep = vec4<u32>(co, co + 1u, co + 2u, co + 3u) < vec4<u32>(params.c_out);
    repack_dst4[idx] = select(vec4<f32>(0.0), v, keep);
}

// Set where the input gradient runs on the forward kernel (conv3d.rs: transposed_forward).
override FLIP_TAPS: bool = false;

@compute @workgroup_size(WG)
fn conv3d_repack_weight_backward_input(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    let taps = KSIZE * KSIZE * KSIZE;
    let quads = params.c_in_padded / 4u;
    if (idx >= params.c_out * taps * quads) {
        return;
    }
    let ci = 4u * (idx % quads);
    let rest = idx / quads;
    let tap = rest % taps;
    let co = rest / taps;
    // Flipped for the stride-1 input gradient run on the forward kernel: reversing the
    // flat tap index reverses kd, kh and kw.
    let src_tap = select(tap, taps - 1u - tap, FLIP_TAPS);
    // channels past c_in read the last one's weight and store zero
    let last = params.c_in - 1u;
    let first = co * params.c_in * taps + src_tap;
    let v = vec4<f32>(
        repack_src[first + min(ci, last) * taps],
        repack_src[first + min(ci + 1u, last) * taps],
        repack_src[first + min(ci + 2u, last) * taps],
        repack_src[first + min(ci + 3u, last) * taps],
    );
    let keep = vec4<u32>(ci, ci + 1u, ci + 2u, ci + 3u) < vec4<u32>(params.c_in);
    repack_dst4[idx] = select(vec4<f32>(0.0), v, keep);
}

// Activations to channels-last with the channel axis padded:
// dst[(b * voxels + v) * c_padded + c]. Used for the output gradient of backward-weight.
// Here c_out / c_out_padded / out_* describe the tensor being repacked. One invocation
// per (b, v) writes all c_padded channels: integer division by a runtime value runs lane
// by lane on a CPU adapter, so it is done once per voxel, not once per element.
@compute @workgroup_size(WG)
fn conv3d_pack_channels_last(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    let voxels = params.out_x * params.out_y * params.out_z;
    if (idx >= params.batch * voxels) {
        return;
    }
    let v = idx % voxels;
    let b = idx / voxels;
    let src = b * params.c_out * voxels + v;
    let dst = idx * params.c_out_padded;
    for (var c = 0u; c < params.c_out_padded; c++) {
        // padding channels read channel c_out - 1 and store zero
        let value = repack_src[src + min(c, params.c_out - 1u) * voxels];
        repack_dst[dst + c] = select(0.0, value, c < params.c_out);
    }
}

// ---------------------------------------------------------------------------
// Forward: y[b, co, o] = bias[co] + sum_{ci, tap} x[b, ci, o * STRIDE - PAD + tap] w[co, ci, tap]
// bindings: 1 x, 2 packed weight (forward repack, or the flipped backward-input repack), 3 bias
// [c_out], 4 y
// one invocation per (b, 8-channel co block, ox, oy, block of Z_TILE z)
// ---------------------------------------------------------------------------

@group(0) @binding(1) var<storage, read> fwd_x: array<f32>;
@group(0) @binding(2) var<storage, read> fwd_w: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> fwd_bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> fwd_y: array<f32>;

@compute @workgroup_size(WG)
fn conv3d_forward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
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
    // The accumulators start at the bias: 8 loads, not one per stored value.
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
            if (ix < 0 || ix >= i32(params.in_x)) {
                continue;
            }
            for (var kh = 0u; kh < KSIZE; kh++) {
                // The weights of this (ci, kd, kh) serve both output rows: loaded once.
                let w_row = ((w_ci + (kd * KSIZE + kh) * KSIZE) * w_tap_stride) + cb * 2u;
                for (var kw = 0u; kw < KSIZE; kw++) {
                    w[2u * kw] = fwd_w[w_row + kw * w_tap_stride];
                    w[2u * kw + 1u] = fwd_w[w_row + kw * w_tap_stride + 1u];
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
                    fwd_y[(b * params.c_out + co) * out_vox + out_row + oz] = a[c % 4u];
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------
// Backward-input: gx[b, ci, i] = sum_{co, tap : o * STRIDE - PAD + tap = i} gy[b, co, o] w[co, ci, tap]
// (the gather form of the transposed conv: for each input position, the output
// positions whose window covers it). Z_TILE is a multiple of STRIDE, so which taps hit
// which of the 4 z positions is known at compile time.
// bindings: 1 gy, 2 packed weight (backward-input repack), 3 gx
// one invocation per (b, 8-channel ci block, ix, iy, block of Z_TILE z); c_in_padded sets the blocks.
// ---------------------------------------------------------------------------

@group(0) @binding(1) var<storage, read> bwi_gy: array<f32>;
@group(0) @binding(2) var<storage, read> bwi_w: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> bwi_gx: array<f32>;

// floor((PAD + 1 - KSIZE) / STRIDE) without signed division: lowest window offset.
fn bwi_lo() -> i32 {
    return i32((PAD + STRIDE * KSIZE + 1u - KSIZE) / STRIDE) - i32(KSIZE);
}

// With STRIDE 2, which kd/kh taps hit depends on the parity of ix/iy; visiting all even
// positions before all odd ones keeps neighbouring invocations (the SIMD lanes on a CPU)
// on the same branch instead of executing both halves masked.
fn parity_major(i: u32, n: u32) -> u32 {
    if (STRIDE == 1u) {
        return i;
    }
    let evens = (n + 1u) / 2u;
    return select(2u * (i - evens) + 1u, 2u * i, i < evens);
}

@compute @workgroup_size(WG)
fn conv3d_backward_input(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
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
            if (td < 0 || (u32(td) % STRIDE) != 0u || u32(td) / STRIDE >= params.out_x) {
                continue;
            }
            let od = u32(td) / STRIDE;
            for (var kh = 0u; kh < KSIZE; kh++) {
                let w_row = ((w_co + (kd * KSIZE + kh) * KSIZE) * w_tap_stride) + cb * 2u;
                for (var kw = 0u; kw < KSIZE; kw++) {
                    w[2u * kw] = bwi_w[w_row + kw * w_tap_stride];
                    w[2u * kw + 1u] = bwi_w[w_row + kw * w_tap_stride + 1u];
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

// ---------------------------------------------------------------------------
// Backward-weight, split-K: partial[split][co][ci][tap] (co up to c_out_padded)
// = sum over the split's output rows (b, ox, oy) and all oz of gy[b, co, o] x[b, ci, o*S-P+tap].
// bindings: 1 x, 2 gy packed channels-last (conv3d_pack_channels_last, padded to c_out_padded),
// 3 partial [splits * c_out_padded * c_in * K^3]; here c_out_padded is c_out rounded up to BWW_CO.
// one invocation per (split, BWW_CO-channel co block, ci, kd).
// ---------------------------------------------------------------------------

@group(0) @binding(1) var<storage, read> bww_x: array<f32>;
@group(0) @binding(2) var<storage, read> bww_gy: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> bww_partial: array<f32>;

// Channel block of backward-weight: 16 output channels (four vec4 loads of the packed
// gradient), or 8 when c_out <= 8 (no padding channels computed), x KSIZE^2 (kh, kw) taps
// per invocation, so each loaded x value feeds BWW_CO FMAs per tap it meets (KSIZE /
// STRIDE of them as the window slides) and each loaded gradient vec4 feeds KSIZE^2. Only
// 8 or 16.
override BWW_CO: u32 = 16u;

// x at z index iz of the row starting at `row` (zero outside the row or when the row
// itself is outside the input).
fn bww_x_at(row: u32, row_ok: bool, iz: i32, in_z: i32) -> f32 {
    let v = bww_x[row + u32(clamp(iz, 0, in_z - 1))];
    return select(0.0, v, row_ok && iz >= 0 && iz < in_z);
}

@compute @workgroup_size(WG)
fn conv3d_backward_weight(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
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
        let ix = i32(ox * STRIDE + kd) - i32(PAD);
        if (ix < 0 || ix >= i32(params.in_x)) {
            continue;
        }
        // The kh rows of x; a row outside the input reads a clamped row and adds zeros.
        for (var kh = 0u; kh < KSIZE; kh++) {
            let iy = i32(oy * STRIDE + kh) - i32(PAD);
            row_ok[kh] = iy >= 0 && iy < i32(params.in_y);
            let iy_c = u32(clamp(iy, 0, i32(params.in_y) - 1));
            x_row[kh] = (b * params.c_in + ci) * in_vox + (u32(ix) * params.in_y + iy_c) * params.in_z;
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
            let g0 = bww_gy[g];
            let g1 = bww_gy[g + 1u];
            var g2 = vec4<f32>(0.0);
            var g3 = vec4<f32>(0.0);
            if (BWW_CO == 16u) {
                g2 = bww_gy[g + 2u];
                g3 = bww_gy[g + 3u];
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
            for (var c = 0u; c < BWW_CO; c++) {
                let co = cb * BWW_CO + c;
                let a = acc[(kh * KSIZE + kw) * (BWW_CO / 4u) + c / 4u];
                bww_partial[split_base + (co * params.c_in + ci) * taps + tap] = a[c % 4u];
            }
        }
    }
}

// Weight gradient of a conv with at most 8 (ci, tap) pairs (c_in * K^3 <= 8: the
// 1-channel k2 first conv). conv3d_backward_weight gives such a conv c_in * K invocations
// per split, too few for a subgroup to share their gradient loads, and reads gy through a
// channels-last pack that costs as much as the product. Here gy stays channels-first:
// one invocation per (split, 8-channel block) owns every (ci, tap) pair, and the splits
// run fastest in groups of BWL_LANES that share a chunk of output rows, lane l taking
// oz = l, l + BWL_LANES, ... of each row, so neighbouring lanes read neighbouring floats
// of gy and x. Partials as conv3d_backward_weight's (c_out_padded: c_out to CO_TILE;
// splits: BWL_LANES per chunk), summed by conv3d_backward_weight_reduce.
// bindings: 1 x, 2 gy [batch, c_out, out voxels], 3 partial
@group(0) @binding(2) var<storage, read> bwl_gy: array<f32>;

const BWL_LANES: u32 = 8u;
// Most (ci, tap) pairs per invocation.
const BWL_PAIRS: u32 = 8u;

@compute @workgroup_size(WG)
fn conv3d_backward_weight_lanes(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    let co_blocks = params.c_out_padded / CO_TILE;
    if (idx >= params.splits * co_blocks) {
        return;
    }
    let split = idx % params.splits;
    let cb = idx / params.splits;
    let lane = split % BWL_LANES;
    let rows = params.batch * params.out_x * params.out_y;
    let row_begin = (split / BWL_LANES) * params.rows_per_split;
    let row_end = min(row_begin + params.rows_per_split, rows);
    let in_vox = params.in_x * params.in_y * params.in_z;
    let out_vox = params.out_x * params.out_y * params.out_z;
    let taps = KSIZE * KSIZE * KSIZE;
    let pairs = params.c_in * taps;
    let in_z = i32(params.in_z);

    // gy offsets of the block's channels (clamped: channels past c_out are never stored)
    var g_chan: array<u32, CO_TILE>;
    for (var c = 0u; c < CO_TILE; c++) {
        g_chan[c] = min(cb * CO_TILE + c, params.c_out - 1u) * out_vox;
    }
    // acc_lo[t] / acc_hi[t]: pair t, channels 0-3 / 4-7 of the block
    var acc_lo: array<vec4<f32>, BWL_PAIRS>;
    var acc_hi: array<vec4<f32>, BWL_PAIRS>;
    for (var t = 0u; t < BWL_PAIRS; t++) {
        acc_lo[t] = vec4<f32>(0.0);
        acc_hi[t] = vec4<f32>(0.0);
    }
    var x_row: array<u32, BWL_PAIRS>;
    var row_ok: array<bool, BWL_PAIRS>;
    // z offset of each pair's tap (kw - PAD), worked out once: the divisions by the
    // runtime pair count would otherwise run per voxel.
    var z_off: array<i32, BWL_PAIRS>;
    for (var t = 0u; t < BWL_PAIRS; t++) {
        z_off[t] = i32(min(t, pairs - 1u) % KSIZE) - i32(PAD);
    }

    for (var row = row_begin; row < row_end; row++) {
        let oy = row % params.out_y;
        let ox = (row / params.out_y) % params.out_x;
        let b = row / (params.out_x * params.out_y);
        // The x row of each pair (a row outside the input reads row 0 and adds zeros).
        for (var t = 0u; t < BWL_PAIRS; t++) {
            let tc = min(t, pairs - 1u);
            let ci = tc / taps;
            let kd = (tc / (KSIZE * KSIZE)) % KSIZE;
            let kh = (tc / KSIZE) % KSIZE;
            let ix = i32(ox * STRIDE + kd) - i32(PAD);
            let iy = i32(oy * STRIDE + kh) - i32(PAD);
            row_ok[t] = t < pairs && ix >= 0 && ix < i32(params.in_x) && iy >= 0
                && iy < i32(params.in_y);
            x_row[t] = select(0u, (b * params.c_in + ci) * in_vox
                + (u32(ix) * params.in_y + u32(iy)) * params.in_z, row_ok[t]);
        }
        let gy_row = b * params.c_out * out_vox + (ox * params.out_y + oy) * params.out_z;
        for (var oz = lane; oz < params.out_z; oz += BWL_LANES) {
            let g = gy_row + oz;
            let g_lo = vec4<f32>(bwl_gy[g + g_chan[0]], bwl_gy[g + g_chan[1]], bwl_gy[g + g_chan[2]], bwl_gy[g + g_chan[3]]);
            let g_hi = vec4<f32>(bwl_gy[g + g_chan[4]], bwl_gy[g + g_chan[5]], bwl_gy[g + g_chan[6]], bwl_gy[g + g_chan[7]]);
            for (var t = 0u; t < BWL_PAIRS; t++) {
                let iz = i32(oz * STRIDE) + z_off[t];
                var xv: vec4<f32>;
                if (PAD == 0u) {
                    // Unpadded: every tap of an output voxel lies inside the input.
                    xv = vec4<f32>(bww_x[x_row[t] + u32(iz)]);
                } else {
                    let inside = row_ok[t] && iz >= 0 && iz < in_z;
                    xv = vec4<f32>(select(0.0, bww_x[x_row[t] + u32(clamp(iz, 0, in_z - 1))], inside));
                }
                acc_lo[t] = fma(xv, g_lo, acc_lo[t]);
                acc_hi[t] = fma(xv, g_hi, acc_hi[t]);
            }
        }
    }

    let split_base = split * params.c_out_padded * pairs;
    for (var t = 0u; t < BWL_PAIRS; t++) {
        if (t >= pairs) {
            break;
        }
        for (var c = 0u; c < CO_TILE; c++) {
            let co = cb * CO_TILE + c;
            if (co < params.c_out) {
                let a = select(acc_hi[t], acc_lo[t], c < 4u);
                bww_partial[split_base + co * pairs + t] = a[c % 4u];
            }
        }
    }
}

// `conv3d_backward_weight_lanes_x4`: the few-pair weight gradient with 4 output z per lane
// and step, for gy rows that are whole vec4s (host: out_z a multiple of 4, at least
// 4 * BWL_LANES). lavapipe loads lane by lane, a vec4 for about the price of a float: per
// 4 voxels this loads the 8 channels' gy as 8 vec4s (32 floats before) and each of the
// c_in * K * K x rows as one window of 3 * STRIDE + K floats shared by its K taps (8 floats
// per voxel before). Lane l takes z quads l, l + BWL_LANES, ... of each row. The rest is
// `conv3d_backward_weight_lanes`'s, written out again (shared WGSL functions cost lavapipe
// up to 2x); change them together.
@group(0) @binding(2) var<storage, read> bwl_gy4: array<vec4<f32>>;

// x floats under one quad's taps along z, and the window's capacity (KSIZE <= 2 here since
// c_in * K^3 <= 8, STRIDE <= 2 for every conv: conv3d::unsupported).
override BWL_WIN: u32 = 3u * STRIDE + KSIZE;
const BWL_WIN_MAX: u32 = 8u;

@compute @workgroup_size(WG)
fn conv3d_backward_weight_lanes_x4(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    let co_blocks = params.c_out_padded / CO_TILE;
    if (idx >= params.splits * co_blocks) {
        return;
    }
    let split = idx % params.splits;
    let cb = idx / params.splits;
    let lane = split % BWL_LANES;
    let rows = params.batch * params.out_x * params.out_y;
    let row_begin = (split / BWL_LANES) * params.rows_per_split;
    let row_end = min(row_begin + params.rows_per_split, rows);
    let in_vox = params.in_x * params.in_y * params.in_z;
    let out_vox = params.out_x * params.out_y * params.out_z;
    let taps = KSIZE * KSIZE * KSIZE;
    let pairs = params.c_in * taps;
    // x rows per output row: one per (ci, kd, kh), each feeding its K taps along z
    let row_sets = pairs / KSIZE;
    let quads = params.out_z / 4u;
    let in_z = i32(params.in_z);

    // gy offsets (in vec4s) of the block's channels, clamped as in the scalar kernel
    var g_chan: array<u32, CO_TILE>;
    for (var c = 0u; c < CO_TILE; c++) {
        g_chan[c] = min(cb * CO_TILE + c, params.c_out - 1u) * (out_vox / 4u);
    }
    // acc_lo[t] / acc_hi[t]: pair t = row set * K + kw, channels 0-3 / 4-7 of the block
    var acc_lo: array<vec4<f32>, BWL_PAIRS>;
    var acc_hi: array<vec4<f32>, BWL_PAIRS>;
    for (var t = 0u; t < BWL_PAIRS; t++) {
        acc_lo[t] = vec4<f32>(0.0);
        acc_hi[t] = vec4<f32>(0.0);
    }
    var x_row: array<u32, BWL_PAIRS>;
    var row_ok: array<bool, BWL_PAIRS>;
    var win: array<f32, BWL_WIN_MAX>;

    // (b, ox, oy) of the chunk's first row, then stepped: lavapipe divides lane by lane, and
    // with one quad per lane and row the divisions would cost as much as the row's FMAs.
    var oy = row_begin % params.out_y;
    var ox = (row_begin / params.out_y) % params.out_x;
    var b = row_begin / (params.out_x * params.out_y);
    for (var row = row_begin; row < row_end; row++) {
        // The x row of each row set (a row outside the input reads row 0 and adds zeros).
        for (var r = 0u; r < BWL_PAIRS; r++) {
            let rc = min(r, row_sets - 1u);
            let ci = rc / (KSIZE * KSIZE);
            let kd = (rc / KSIZE) % KSIZE;
            let kh = rc % KSIZE;
            let ix = i32(ox * STRIDE + kd) - i32(PAD);
            let iy = i32(oy * STRIDE + kh) - i32(PAD);
            row_ok[r] = r < row_sets && ix >= 0 && ix < i32(params.in_x) && iy >= 0
                && iy < i32(params.in_y);
            x_row[r] = select(0u, (b * params.c_in + ci) * in_vox
                + (u32(ix) * params.in_y + u32(iy)) * params.in_z, row_ok[r]);
        }
        let g_row = (b * params.c_out * out_vox + (ox * params.out_y + oy) * params.out_z) / 4u;
        for (var qd = lane; qd < quads; qd += BWL_LANES) {
            let g = g_row + qd;
            let g0 = bwl_gy4[g + g_chan[0]];
            let g1 = bwl_gy4[g + g_chan[1]];
            let g2 = bwl_gy4[g + g_chan[2]];
            let g3 = bwl_gy4[g + g_chan[3]];
            let g4 = bwl_gy4[g + g_chan[4]];
            let g5 = bwl_gy4[g + g_chan[5]];
            let g6 = bwl_gy4[g + g_chan[6]];
            let g7 = bwl_gy4[g + g_chan[7]];
            // The 8 channels at each of the quad's 4 z (constant components: a transpose)
            let lo0 = vec4<f32>(g0.x, g1.x, g2.x, g3.x);
            let hi0 = vec4<f32>(g4.x, g5.x, g6.x, g7.x);
            let lo1 = vec4<f32>(g0.y, g1.y, g2.y, g3.y);
            let hi1 = vec4<f32>(g4.y, g5.y, g6.y, g7.y);
            let lo2 = vec4<f32>(g0.z, g1.z, g2.z, g3.z);
            let hi2 = vec4<f32>(g4.z, g5.z, g6.z, g7.z);
            let lo3 = vec4<f32>(g0.w, g1.w, g2.w, g3.w);
            let hi3 = vec4<f32>(g4.w, g5.w, g6.w, g7.w);
            let iz0 = i32(qd * 4u * STRIDE) - i32(PAD);
            for (var r = 0u; r < BWL_PAIRS; r++) {
                if (r >= row_sets) {
                    break;
                }
                for (var w = 0u; w < BWL_WIN; w++) {
                    let iz = iz0 + i32(w);
                    if (PAD == 0u) {
                        // Unpadded: every tap of an output voxel lies inside the input.
                        win[w] = bww_x[x_row[r] + u32(iz)];
                    } else {
                        let inside = row_ok[r] && iz >= 0 && iz < in_z;
                        win[w] = select(0.0, bww_x[x_row[r] + u32(clamp(iz, 0, in_z - 1))], inside);
                    }
                }
                for (var kw = 0u; kw < KSIZE; kw++) {
                    let t = r * KSIZE + kw;
                    let x0 = vec4<f32>(win[kw]);
                    let x1 = vec4<f32>(win[STRIDE + kw]);
                    let x2 = vec4<f32>(win[2u * STRIDE + kw]);
                    let x3 = vec4<f32>(win[3u * STRIDE + kw]);
                    acc_lo[t] = fma(x3, lo3, fma(x2, lo2, fma(x1, lo1, fma(x0, lo0, acc_lo[t]))));
                    acc_hi[t] = fma(x3, hi3, fma(x2, hi2, fma(x1, hi1, fma(x0, hi0, acc_hi[t]))));
                }
            }
        }
        oy += 1u;
        if (oy == params.out_y) {
            oy = 0u;
            ox += 1u;
            if (ox == params.out_x) {
                ox = 0u;
                b += 1u;
            }
        }
    }

    let split_base = split * params.c_out_padded * pairs;
    for (var t = 0u; t < BWL_PAIRS; t++) {
        if (t >= pairs) {
            break;
        }
        for (var c = 0u; c < CO_TILE; c++) {
            let co = cb * CO_TILE + c;
            if (co < params.c_out) {
                let a = select(acc_hi[t], acc_lo[t], c < 4u);
                bww_partial[split_base + co * pairs + t] = a[c % 4u];
            }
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

// `conv3d_backward_weight_reduce_vec4`: the same sum on vec4s of 4 neighbouring weights,
// where their count is a multiple of 4 (split sizes are, with c_out_padded a multiple of
// 8): lavapipe loads lane by lane, a vec4 for about twice the price of a float. count is in
// floats; the body is `conv3d_backward_weight_reduce`'s, written out again.
@group(0) @binding(1) var<storage, read> reduce_partial4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> reduce_gw4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn conv3d_backward_weight_reduce_vec4(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    if (idx >= params.count / 4u) {
        return;
    }
    let split_size4 = params.c_out_padded * params.c_in * KSIZE * KSIZE * KSIZE / 4u;
    var s = vec4<f32>(0.0);
    for (var k = 0u; k < params.splits; k++) {
        s += reduce_partial4[k * split_size4 + idx];
    }
    reduce_gw4[idx] = s;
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

// `conv3d_backward_bias_vec4`: the same with gy read as vec4s, where the out voxels are a
// multiple of 4 (every conv of the configs): lavapipe loads lane by lane, a vec4 for about
// twice the price of a float, so it reads gy in half the loads. The body is
// `conv3d_backward_bias`'s, written out again; change them together.
@group(0) @binding(1) var<storage, read> bias_gy4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn conv3d_backward_bias_vec4(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let co = wid.x;
    let voxels4 = params.out_x * params.out_y * params.out_z / 4u;
    var s4 = vec4<f32>(0.0);
    for (var b = 0u; b < params.batch; b++) {
        let base = (b * params.c_out + co) * voxels4;
        for (var v = lid; v < voxels4; v += WG) {
            s4 += bias_gy4[base + v];
        }
    }
    bias_scratch[lid] = (s4.x + s4.y) + (s4.z + s4.w);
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
