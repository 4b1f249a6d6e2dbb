// Multi-head scaled dot-product self-attention over q, k, v laid out [B, T, E] with
// E = H · DH: head h of token t is the channel slice [h·DH, (h+1)·DH) of row (b, t).
// Forward: online (flash-style) softmax, one invocation per QB consecutive queries of one
// (b, h), its q rows and output accumulators in registers, one pass over the keys with
// running max m and running sum l; it also stores the row's log-sum-exp L = m + log l.
// Every workgroup serves one (b, h): the rows all its invocations stream (k and v in the
// forward and dq, q and dO in dk/dv) are staged in workgroup tiles by all of them together,
// so each global row is loaded, clamped and masked once per workgroup instead of once per
// invocation (docs/benchmarks.md: 1.75–2.7× faster forwards on lavapipe).
// Backward (the standard recompute): P_ij = exp(s_ij − L_i) is recomputed from q, k and L;
//   D_i = Σ_d dO_i · O_i,  dS_ij = P_ij (dO_i · v_j − D_i),
//   dq_i = scale Σ_j dS_ij k_j  (per query, attn_grad_q, which also stores D),
//   dk_j = scale Σ_i dS_ij q_i,  dv_j = Σ_i P_ij dO_i  (per key, attn_grad_kv).
// No atomics: each invocation owns the rows it writes.

struct AttentionParams {
    batch: u32,
    tokens: u32,  // T
    heads: u32,   // H
    blocks: u32,  // ceil(T / QB): row blocks per (b, h)
    scale: f32,
    groups: u32,  // ceil(blocks / WG): workgroups per (b, h)
    pad1: u32,
    pad2: u32,
}

override WG: u32 = 64u;
override DH: u32 = 8u;  // head dim, ≤ DMAX
override QB: u32 = 1u;  // rows per invocation, ≤ RMAX
// Rows are held as DH4 = ceil(DH / 4) vec4 chunks (lanes past DH are 0): a quarter of the
// loop trips and array elements of scalar rows, which keeps lavapipe's compile time sane.
override DH4: u32 = (DH + 3u) / 4u;
const D4MAX: u32 = 16u; // 64 channels
const RMAX: u32 = 4u;
// Finite stand-in for −∞: exp(LOWEST − s) is 0 without inf − inf = NaN on the first key.
const LOWEST: f32 = -3.0e38;
// Workgroup tiles: two of TILE4 vec4 chunks and two of TILE4 scalars, 15 KiB in all (under
// WebGPU's guaranteed 16 KiB, so a host's default-limits device runs them too). A tile
// holds TK rows of the streamed tensors.
const TILE4: u32 = 384u;
override TK: u32 = TILE4 / DH4;

var<workgroup> tile_a: array<vec4<f32>, TILE4>;
var<workgroup> tile_b: array<vec4<f32>, TILE4>;
var<workgroup> tile_s: array<f32, TILE4>;
var<workgroup> tile_t: array<f32, TILE4>;

@group(0) @binding(0) var<uniform> params: AttentionParams;

struct Block {
    bh_row0: u32, // row index (b·T + t) of token 0 of this batch, times E, plus h·DH
    first: u32,   // first token of the block (of the last block past the end, see `count`)
    count: u32,   // rows of the block to store (0 for an invocation past the last block)
    lse_row0: u32, // (b·H + h)·T: index of token 0 of this (b, h) in lse and D
}

// Workgroup w serves (b, h) = w / groups and its row blocks [(w % groups)·WG, +WG). An
// invocation past the last block computes the last block again and stores nothing: every
// invocation must reach the barriers. `ok` is false for whole workgroups past the grid
// (a 2-D dispatch rounds up), a uniform condition.
fn block_of(wid: vec3<u32>, nwg: vec3<u32>, lid: u32, ok: ptr<function, bool>) -> Block {
    let w = wid.x + wid.y * nwg.x + wid.z * nwg.x * nwg.y;
    let bh = w / params.groups;
    *ok = bh < params.batch * params.heads;
    let blk = (w % params.groups) * WG + lid;
    let b = bh / params.heads;
    let h = bh % params.heads;
    var out: Block;
    out.bh_row0 = b * params.tokens * params.heads * DH + h * DH;
    out.first = min(blk, params.blocks - 1u) * QB;
    out.count = select(0u, min(QB, params.tokens - out.first), blk < params.blocks);
    out.lse_row0 = bh * params.tokens;
    return out;
}

fn row_base(blk: Block, t: u32) -> u32 {
    return blk.bh_row0 + t * params.heads * DH;
}
// Rows of the block past its end repeat its last row; they are computed, never stored.
fn block_row(blk: Block, r: u32) -> u32 {
    return blk.first + min(r, min(QB, params.tokens - blk.first) - 1u);
}

// Element indices of chunk c of the row at `base`, clamped into the row (so every load is
// in bounds), and the mask of the lanes that are inside the head dim.
fn chunk_index(base: u32, c: u32) -> vec4<u32> {
    return base + min(4u * c + vec4<u32>(0u, 1u, 2u, 3u), vec4<u32>(DH - 1u));
}
fn chunk_mask(c: u32, v: vec4<f32>) -> vec4<f32> {
    return select(vec4<f32>(0.0), v, 4u * c + vec4<u32>(0u, 1u, 2u, 3u) < vec4<u32>(DH));
}
fn lse_index(blk: Block, t: u32) -> u32 {
    return blk.lse_row0 + t;
}

fn chunk_lanes(c: u32) -> u32 {
    return min(4u, DH - 4u * c);
}

// Rows of the tile starting at token j0.
fn tile_rows(j0: u32) -> u32 {
    return min(TK, params.tokens - j0);
}

// ---- forward: out O [B, T, E], lse [B, H, T]
@group(0) @binding(1) var<storage, read_write> fw_o: array<f32>;
@group(0) @binding(2) var<storage, read_write> fw_lse: array<f32>;
@group(0) @binding(3) var<storage, read> fw_q: array<f32>;
@group(0) @binding(4) var<storage, read> fw_k: array<f32>;
@group(0) @binding(5) var<storage, read> fw_v: array<f32>;

fn fw_q4(base: u32, c: u32) -> vec4<f32> {
    let i = chunk_index(base, c);
    return chunk_mask(c, vec4<f32>(fw_q[i.x], fw_q[i.y], fw_q[i.z], fw_q[i.w]));
}
fn fw_k4(base: u32, c: u32) -> vec4<f32> {
    let i = chunk_index(base, c);
    return chunk_mask(c, vec4<f32>(fw_k[i.x], fw_k[i.y], fw_k[i.z], fw_k[i.w]));
}
fn fw_v4(base: u32, c: u32) -> vec4<f32> {
    let i = chunk_index(base, c);
    return chunk_mask(c, vec4<f32>(fw_v[i.x], fw_v[i.y], fw_v[i.z], fw_v[i.w]));
}

@compute @workgroup_size(WG)
fn attn_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    var ok: bool;
    let blk = block_of(wid, nwg, lid, &ok);
    if (!ok) { return; }
    var q: array<array<vec4<f32>, D4MAX>, RMAX>;
    var acc: array<array<vec4<f32>, D4MAX>, RMAX>;
    var m: array<f32, RMAX>;
    var l: array<f32, RMAX>;
    for (var r = 0u; r < QB; r++) {
        let base = row_base(blk, block_row(blk, r));
        for (var c = 0u; c < DH4; c++) {
            q[r][c] = fw_q4(base, c) * params.scale;
            acc[r][c] = vec4<f32>(0.0);
        }
        m[r] = LOWEST;
        l[r] = 0.0;
    }
    // Declared outside the loop: WGSL zero-initializes every `var` at its declaration.
    var kr: array<vec4<f32>, D4MAX>;
    var p: array<f32, RMAX>;
    var corr: array<f32, RMAX>;
    for (var j0 = 0u; j0 < params.tokens; j0 += TK) {
        let n = tile_rows(j0);
        workgroupBarrier(); // the previous tile is consumed
        for (var i = lid; i < n * DH4; i += WG) {
            let kb = row_base(blk, j0 + i / DH4);
            tile_a[i] = fw_k4(kb, i % DH4);
            tile_b[i] = fw_v4(kb, i % DH4);
        }
        workgroupBarrier();
        for (var j = 0u; j < n; j++) {
            for (var c = 0u; c < DH4; c++) { kr[c] = tile_a[j * DH4 + c]; }
            for (var r = 0u; r < QB; r++) {
                var s = 0.0;
                for (var c = 0u; c < DH4; c++) { s += dot(q[r][c], kr[c]); }
                // One exp instead of two: the factor of whichever of m and s is smaller.
                let d = s - m[r];
                let e = exp(-abs(d));
                corr[r] = select(1.0, e, d > 0.0);
                p[r] = select(e, 1.0, d > 0.0);
                l[r] = l[r] * corr[r] + p[r];
                m[r] = max(m[r], s);
            }
            for (var c = 0u; c < DH4; c++) {
                let vc = tile_b[j * DH4 + c];
                for (var r = 0u; r < QB; r++) {
                    acc[r][c] = acc[r][c] * corr[r] + p[r] * vc;
                }
            }
        }
    }
    for (var r = 0u; r < blk.count; r++) {
        let t = blk.first + r;
        let base = row_base(blk, t);
        let inv_l = 1.0 / l[r];
        for (var c = 0u; c < DH4; c++) {
            let o = acc[r][c] * inv_l;
            for (var e = 0u; e < chunk_lanes(c); e++) { fw_o[base + 4u * c + e] = o[e]; }
        }
        fw_lse[lse_index(blk, t)] = m[r] + log(l[r]);
    }
}

// ---- backward, per query block: dq and D
@group(0) @binding(1) var<storage, read_write> gq_dq: array<f32>;
@group(0) @binding(2) var<storage, read_write> gq_delta: array<f32>;
@group(0) @binding(3) var<storage, read> gq_q: array<f32>;
@group(0) @binding(4) var<storage, read> gq_k: array<f32>;
@group(0) @binding(5) var<storage, read> gq_v: array<f32>;
@group(0) @binding(6) var<storage, read> gq_do: array<f32>;
@group(0) @binding(7) var<storage, read> gq_lse: array<f32>;
@group(0) @binding(8) var<storage, read> gq_o: array<f32>;

fn gq_q4(base: u32, c: u32) -> vec4<f32> {
    let i = chunk_index(base, c);
    return chunk_mask(c, vec4<f32>(gq_q[i.x], gq_q[i.y], gq_q[i.z], gq_q[i.w]));
}
fn gq_k4(base: u32, c: u32) -> vec4<f32> {
    let i = chunk_index(base, c);
    return chunk_mask(c, vec4<f32>(gq_k[i.x], gq_k[i.y], gq_k[i.z], gq_k[i.w]));
}
fn gq_v4(base: u32, c: u32) -> vec4<f32> {
    let i = chunk_index(base, c);
    return chunk_mask(c, vec4<f32>(gq_v[i.x], gq_v[i.y], gq_v[i.z], gq_v[i.w]));
}
fn gq_do4(base: u32, c: u32) -> vec4<f32> {
    let i = chunk_index(base, c);
    return chunk_mask(c, vec4<f32>(gq_do[i.x], gq_do[i.y], gq_do[i.z], gq_do[i.w]));
}
fn gq_o4(base: u32, c: u32) -> vec4<f32> {
    let i = chunk_index(base, c);
    return chunk_mask(c, vec4<f32>(gq_o[i.x], gq_o[i.y], gq_o[i.z], gq_o[i.w]));
}

@compute @workgroup_size(WG)
fn attn_grad_q(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    var ok: bool;
    let blk = block_of(wid, nwg, lid, &ok);
    if (!ok) { return; }
    var q: array<array<vec4<f32>, D4MAX>, RMAX>;
    var g: array<array<vec4<f32>, D4MAX>, RMAX>;
    var dq: array<array<vec4<f32>, D4MAX>, RMAX>;
    var lse: array<f32, RMAX>;
    var delta: array<f32, RMAX>;
    for (var r = 0u; r < QB; r++) {
        let t = block_row(blk, r);
        let base = row_base(blk, t);
        var dd = 0.0;
        for (var c = 0u; c < DH4; c++) {
            q[r][c] = gq_q4(base, c) * params.scale;
            g[r][c] = gq_do4(base, c);
            dq[r][c] = vec4<f32>(0.0);
            dd += dot(g[r][c], gq_o4(base, c));
        }
        delta[r] = dd;
        lse[r] = gq_lse[lse_index(blk, t)];
    }
    var kr: array<vec4<f32>, D4MAX>;
    var vr: array<vec4<f32>, D4MAX>;
    for (var j0 = 0u; j0 < params.tokens; j0 += TK) {
        let n = tile_rows(j0);
        workgroupBarrier();
        for (var i = lid; i < n * DH4; i += WG) {
            let kb = row_base(blk, j0 + i / DH4);
            tile_a[i] = gq_k4(kb, i % DH4);
            tile_b[i] = gq_v4(kb, i % DH4);
        }
        workgroupBarrier();
        for (var j = 0u; j < n; j++) {
            for (var c = 0u; c < DH4; c++) {
                kr[c] = tile_a[j * DH4 + c];
                vr[c] = tile_b[j * DH4 + c];
            }
            for (var r = 0u; r < QB; r++) {
                var s = 0.0;
                var dp = 0.0;
                for (var c = 0u; c < DH4; c++) { s += dot(q[r][c], kr[c]); dp += dot(g[r][c], vr[c]); }
                let ds = exp(s - lse[r]) * (dp - delta[r]);
                for (var c = 0u; c < DH4; c++) { dq[r][c] += ds * kr[c]; }
            }
        }
    }
    for (var r = 0u; r < blk.count; r++) {
        let t = blk.first + r;
        let base = row_base(blk, t);
        for (var c = 0u; c < DH4; c++) {
            let v = dq[r][c] * params.scale;
            for (var e = 0u; e < chunk_lanes(c); e++) { gq_dq[base + 4u * c + e] = v[e]; }
        }
        gq_delta[lse_index(blk, t)] = delta[r];
    }
}

// ---- backward, per key block: dk and dv
@group(0) @binding(1) var<storage, read_write> gk_dk: array<f32>;
@group(0) @binding(2) var<storage, read_write> gk_dv: array<f32>;
@group(0) @binding(3) var<storage, read> gk_q: array<f32>;
@group(0) @binding(4) var<storage, read> gk_k: array<f32>;
@group(0) @binding(5) var<storage, read> gk_v: array<f32>;
@group(0) @binding(6) var<storage, read> gk_do: array<f32>;
@group(0) @binding(7) var<storage, read> gk_lse: array<f32>;
@group(0) @binding(8) var<storage, read> gk_delta: array<f32>;

fn gk_q4(base: u32, c: u32) -> vec4<f32> {
    let i = chunk_index(base, c);
    return chunk_mask(c, vec4<f32>(gk_q[i.x], gk_q[i.y], gk_q[i.z], gk_q[i.w]));
}
fn gk_k4(base: u32, c: u32) -> vec4<f32> {
    let i = chunk_index(base, c);
    return chunk_mask(c, vec4<f32>(gk_k[i.x], gk_k[i.y], gk_k[i.z], gk_k[i.w]));
}
fn gk_v4(base: u32, c: u32) -> vec4<f32> {
    let i = chunk_index(base, c);
    return chunk_mask(c, vec4<f32>(gk_v[i.x], gk_v[i.y], gk_v[i.z], gk_v[i.w]));
}
fn gk_do4(base: u32, c: u32) -> vec4<f32> {
    let i = chunk_index(base, c);
    return chunk_mask(c, vec4<f32>(gk_do[i.x], gk_do[i.y], gk_do[i.z], gk_do[i.w]));
}

@compute @workgroup_size(WG)
fn attn_grad_kv(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    var ok: bool;
    let blk = block_of(wid, nwg, lid, &ok);
    if (!ok) { return; }
    var k: array<array<vec4<f32>, D4MAX>, RMAX>;
    var v: array<array<vec4<f32>, D4MAX>, RMAX>;
    var dk: array<array<vec4<f32>, D4MAX>, RMAX>;
    var dv: array<array<vec4<f32>, D4MAX>, RMAX>;
    for (var r = 0u; r < QB; r++) {
        let base = row_base(blk, block_row(blk, r));
        for (var c = 0u; c < DH4; c++) {
            k[r][c] = gk_k4(base, c) * params.scale;
            v[r][c] = gk_v4(base, c);
            dk[r][c] = vec4<f32>(0.0);
            dv[r][c] = vec4<f32>(0.0);
        }
    }
    var qr: array<vec4<f32>, D4MAX>;
    var gr: array<vec4<f32>, D4MAX>;
    for (var i0 = 0u; i0 < params.tokens; i0 += TK) {
        let n = tile_rows(i0);
        workgroupBarrier();
        for (var x = lid; x < n * DH4; x += WG) {
            let qb = row_base(blk, i0 + x / DH4);
            tile_a[x] = gk_q4(qb, x % DH4);
            tile_b[x] = gk_do4(qb, x % DH4);
        }
        for (var x = lid; x < n; x += WG) {
            let li = lse_index(blk, i0 + x);
            tile_s[x] = gk_lse[li];
            tile_t[x] = gk_delta[li];
        }
        workgroupBarrier();
        for (var i = 0u; i < n; i++) {
            for (var c = 0u; c < DH4; c++) {
                qr[c] = tile_a[i * DH4 + c];
                gr[c] = tile_b[i * DH4 + c];
            }
            let lse = tile_s[i];
            let delta = tile_t[i];
            for (var r = 0u; r < QB; r++) {
                var s = 0.0;
                var dp = 0.0;
                for (var c = 0u; c < DH4; c++) { s += dot(qr[c], k[r][c]); dp += dot(gr[c], v[r][c]); }
                let p = exp(s - lse);
                let ds = p * (dp - delta);
                for (var c = 0u; c < DH4; c++) {
                    dv[r][c] += p * gr[c];
                    dk[r][c] += ds * qr[c];
                }
            }
        }
    }
    for (var r = 0u; r < blk.count; r++) {
        let base = row_base(blk, blk.first + r);
        for (var c = 0u; c < DH4; c++) {
            let a = dk[r][c] * params.scale;
            let b = dv[r][c];
            for (var e = 0u; e < chunk_lanes(c); e++) {
                gk_dk[base + 4u * c + e] = a[e];
                gk_dv[base + 4u * c + e] = b[e];
            }
        }
    }
}
