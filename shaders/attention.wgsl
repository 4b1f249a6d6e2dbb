// Multi-head scaled dot-product self-attention over q, k, v laid out [B, T, E] with
// E = H · DH: head h of token t is the channel slice [h·DH, (h+1)·DH) of row (b, t).
// Forward: online (flash-style) softmax, one invocation per QB consecutive queries of one
// (b, h), its q rows and output accumulators in registers, one pass over the keys with
// running max m and running sum l; it also stores the row's log-sum-exp L = m + log l.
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
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

override WG: u32 = 64u;
override DH: u32 = 8u;  // head dim, ≤ DMAX
override QB: u32 = 1u;  // rows per invocation, ≤ RMAX
const DMAX: u32 = 64u;
const RMAX: u32 = 4u;
// Finite stand-in for −∞: exp(LOWEST − s) is 0 without inf − inf = NaN on the first key.
const LOWEST: f32 = -3.0e38;

@group(0) @binding(0) var<uniform> params: AttentionParams;

struct Block {
    bh_row0: u32, // row index (b·T + t) of token 0 of this batch, times E, plus h·DH
    first: u32,   // first token of the block
    count: u32,   // valid rows in the block (≤ QB)
    lse_row0: u32, // (b·H + h)·T: index of token 0 of this (b, h) in lse and D
}

// Element (b, t, h, d) is at ((b·T + t)·E + h·DH + d); a block's base is (b·T)·E + h·DH.
fn block_of(wid: vec3<u32>, nwg: vec3<u32>, lid: u32, ok: ptr<function, bool>) -> Block {
    let inv = (wid.x + wid.y * nwg.x + wid.z * nwg.x * nwg.y) * WG + lid;
    let total = params.batch * params.heads * params.blocks;
    *ok = inv < total;
    let blk = inv % params.blocks;
    let bh = inv / params.blocks;
    let b = bh / params.heads;
    let h = bh % params.heads;
    var out: Block;
    out.bh_row0 = b * params.tokens * params.heads * DH + h * DH;
    out.first = blk * QB;
    out.count = min(QB, params.tokens - min(out.first, params.tokens));
    out.lse_row0 = bh * params.tokens;
    return out;
}

fn row_base(blk: Block, t: u32) -> u32 {
    return blk.bh_row0 + t * params.heads * DH;
}

// ---- forward: out O [B, T, E], lse [B, H, T]
@group(0) @binding(1) var<storage, read_write> fw_o: array<f32>;
@group(0) @binding(2) var<storage, read_write> fw_lse: array<f32>;
@group(0) @binding(3) var<storage, read> fw_q: array<f32>;
@group(0) @binding(4) var<storage, read> fw_k: array<f32>;
@group(0) @binding(5) var<storage, read> fw_v: array<f32>;

fn lse_index(blk: Block, t: u32) -> u32 {
    return blk.lse_row0 + t;
}

@compute @workgroup_size(WG)
fn attn_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    var ok: bool;
    let blk = block_of(wid, nwg, lid, &ok);
    if (!ok) { return; }
    var q: array<array<f32, DMAX>, RMAX>;
    var acc: array<array<f32, DMAX>, RMAX>;
    var m: array<f32, RMAX>;
    var l: array<f32, RMAX>;
    for (var r = 0u; r < QB; r++) {
        // Rows past the end repeat the last valid row; they are computed, never stored.
        let t = blk.first + min(r, blk.count - 1u);
        let base = row_base(blk, t);
        for (var d = 0u; d < DH; d++) {
            q[r][d] = fw_q[base + d] * params.scale;
            acc[r][d] = 0.0;
        }
        m[r] = LOWEST;
        l[r] = 0.0;
    }
    // Declared outside the loop: WGSL zero-initializes every `var` at its declaration.
    var kr: array<f32, DMAX>;
    var p: array<f32, RMAX>;
    var corr: array<f32, RMAX>;
    for (var j = 0u; j < params.tokens; j++) {
        let kb = row_base(blk, j);
        for (var d = 0u; d < DH; d++) { kr[d] = fw_k[kb + d]; }
        for (var r = 0u; r < QB; r++) {
            var s = 0.0;
            for (var d = 0u; d < DH; d++) { s += q[r][d] * kr[d]; }
            let m_new = max(m[r], s);
            corr[r] = exp(m[r] - m_new);
            p[r] = exp(s - m_new);
            l[r] = l[r] * corr[r] + p[r];
            m[r] = m_new;
        }
        for (var d = 0u; d < DH; d++) {
            let vd = fw_v[kb + d];
            for (var r = 0u; r < QB; r++) {
                acc[r][d] = acc[r][d] * corr[r] + p[r] * vd;
            }
        }
    }
    for (var r = 0u; r < blk.count; r++) {
        let t = blk.first + r;
        let base = row_base(blk, t);
        let inv_l = 1.0 / l[r];
        for (var d = 0u; d < DH; d++) { fw_o[base + d] = acc[r][d] * inv_l; }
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

@compute @workgroup_size(WG)
fn attn_grad_q(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    var ok: bool;
    let blk = block_of(wid, nwg, lid, &ok);
    if (!ok) { return; }
    var q: array<array<f32, DMAX>, RMAX>;
    var g: array<array<f32, DMAX>, RMAX>;
    var dq: array<array<f32, DMAX>, RMAX>;
    var lse: array<f32, RMAX>;
    var delta: array<f32, RMAX>;
    for (var r = 0u; r < QB; r++) {
        let t = blk.first + min(r, blk.count - 1u);
        let base = row_base(blk, t);
        var dd = 0.0;
        for (var d = 0u; d < DH; d++) {
            q[r][d] = gq_q[base + d] * params.scale;
            g[r][d] = gq_do[base + d];
            dq[r][d] = 0.0;
            dd += g[r][d] * gq_o[base + d];
        }
        delta[r] = dd;
        lse[r] = gq_lse[lse_index(blk, t)];
    }
    var kr: array<f32, DMAX>;
    var vr: array<f32, DMAX>;
    for (var j = 0u; j < params.tokens; j++) {
        let kb = row_base(blk, j);
        for (var d = 0u; d < DH; d++) { kr[d] = gq_k[kb + d]; vr[d] = gq_v[kb + d]; }
        for (var r = 0u; r < QB; r++) {
            var s = 0.0;
            var dp = 0.0;
            for (var d = 0u; d < DH; d++) { s += q[r][d] * kr[d]; dp += g[r][d] * vr[d]; }
            let ds = exp(s - lse[r]) * (dp - delta[r]);
            for (var d = 0u; d < DH; d++) { dq[r][d] += ds * kr[d]; }
        }
    }
    for (var r = 0u; r < blk.count; r++) {
        let t = blk.first + r;
        let base = row_base(blk, t);
        for (var d = 0u; d < DH; d++) { gq_dq[base + d] = dq[r][d] * params.scale; }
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

@compute @workgroup_size(WG)
fn attn_grad_kv(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    var ok: bool;
    let blk = block_of(wid, nwg, lid, &ok);
    if (!ok) { return; }
    var k: array<array<f32, DMAX>, RMAX>;
    var v: array<array<f32, DMAX>, RMAX>;
    var dk: array<array<f32, DMAX>, RMAX>;
    var dv: array<array<f32, DMAX>, RMAX>;
    for (var r = 0u; r < QB; r++) {
        let t = blk.first + min(r, blk.count - 1u);
        let base = row_base(blk, t);
        for (var d = 0u; d < DH; d++) {
            k[r][d] = gk_k[base + d] * params.scale;
            v[r][d] = gk_v[base + d];
            dk[r][d] = 0.0;
            dv[r][d] = 0.0;
        }
    }
    var qr: array<f32, DMAX>;
    var gr: array<f32, DMAX>;
    for (var i = 0u; i < params.tokens; i++) {
        let qb = row_base(blk, i);
        for (var d = 0u; d < DH; d++) { qr[d] = gk_q[qb + d]; gr[d] = gk_do[qb + d]; }
        let li = lse_index(blk, i);
        let lse = gk_lse[li];
        let delta = gk_delta[li];
        for (var r = 0u; r < QB; r++) {
            var s = 0.0;
            var dp = 0.0;
            for (var d = 0u; d < DH; d++) { s += qr[d] * k[r][d]; dp += gr[d] * v[r][d]; }
            let p = exp(s - lse);
            let ds = p * (dp - delta);
            for (var d = 0u; d < DH; d++) {
                dv[r][d] += p * gr[d];
                dk[r][d] += ds * qr[d];
            }
        }
    }
    for (var r = 0u; r < blk.count; r++) {
        let t = blk.first + r;
        let base = row_base(blk, t);
        for (var d = 0u; d < DH; d++) {
            gk_dk[base + d] = dk[r][d] * params.scale;
            gk_dv[base + d] = dv[r][d];
        }
    }
}
