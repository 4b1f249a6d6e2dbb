// approxmatch EMD (Fan et al.) for a batch of equal-size cloud pairs: the algorithm of
// src/eval/distance.rs `approx_emd_with`, float32, one level per three launches. A metric,
// not a loss: there is no backward.
//
// All clouds sit in one vec4 buffer, cloud c at points [c * N, (c + 1) * N). Pair p matches
// cloud pairs[p].x (the rows, "left") to cloud pairs[p].y (the columns, "right"); its state
// is row p of the [P, N] buffers. Per level (weights e_ij = exp(level * |x_i - y_j|^2),
// recomputed on the fly rather than stored: 16 MB per pair at N = 2048):
//   row_ratio:  ratio_l[i] = remain_l[i] / (1e-9 + sum_j e_ij remain_r[j])
//   col_update: c_j = sum_i e_ij ratio_l[i]; consumed = c_j remain_r[j];
//               ratio_r[j] = min(remain_r[j] / (consumed + 1e-9), 1) remain_r[j];
//               remain_r[j] = max(remain_r[j] - consumed, 0)
//   row_cost:   w_ij = e_ij ratio_l[i] ratio_r[j]; remain_l[i] = max(remain_l[i] - sum_j w_ij, 0);
//               cost[i] += sum_j w_ij |x_i - y_j|
// row_cost also runs the next level's row_ratio in the same sweep (FUSE_NEXT): that sum
// needs only remain_r, already final for this level, and remain_l[i], final at the end of
// the sweep. Consecutive levels differ by a factor 4, so this level's weight is the next
// one's to the 4th power (QUARTER): two exps per weight and level instead of three.
// Used-up points have zero mass and contribute exact zeros, as the skipped ones on the CPU.
//
// Layout: one workgroup covers WG * 8 rows (or columns) of one pair; each invocation keeps
// its 8 points and their sums in registers as two vec4 groups and streams the other cloud
// once. No workgroup memory, no barriers (see shaders/chamfer.wgsl).

struct EmdParams {
    pair_count: u32,
    chunks: u32, // workgroups per pair: ceil(N / (WG * 8))
    n: u32,
    level: f32,
    next_level: f32, // with FUSE_NEXT
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

override WG: u32 = 64u;
// row_cost: also compute the next level's ratio_l (see above)
override FUSE_NEXT: bool = false;
// row_cost with FUSE_NEXT: level == 4 * next_level, so exp(level d²) = exp(next_level d²)^4
override QUARTER: bool = false;

@group(0) @binding(0) var<uniform> params: EmdParams;

// exp(x) for x <= 0: the CPU reference's `exp_neg` (Cody-Waite reduction, degree-6
// polynomial, 2^n from exponent bits), so both backends share the accuracy class of the
// reference's expf instead of depending on each driver's exp.
@group(0) @binding(2) var<storage, read> points: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> pairs: array<vec2<u32>>;

fn exp_neg(x: vec4<f32>) -> vec4<f32> {
    let xc = max(x, vec4<f32>(-87.0));
    let n = round(xc * 1.4426950408889634);
    let r = xc - n * 0.693359375 - n * -2.12194440e-4;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let scale = bitcast<vec4<f32>>(vec4<u32>(vec4<i32>(n) + 127) << vec4<u32>(23u));
    return select(p * scale, vec4<f32>(0.0), x < vec4<f32>(-87.0));
}

struct Block {
    // first of the 8 indices this invocation owns within its cloud (>= n: nothing to do)
    first: u32,
    pair: u32,
    own_cloud: u32,
    other_cloud: u32,
}

// rows == true: the invocation owns left points and streams the right cloud.
fn block_of(wid: vec3<u32>, nwg: vec3<u32>, lid: u32, rows: bool) -> Block {
    let wg = wid.x + wid.y * nwg.x + wid.z * nwg.x * nwg.y;
    var b: Block;
    b.pair = wg / params.chunks;
    b.first = params.n;
    if b.pair >= params.pair_count {
        return b;
    }
    b.first = (wg % params.chunks) * WG * 8u + lid;
    let clouds = pairs[b.pair];
    b.own_cloud = select(clouds.y, clouds.x, rows);
    b.other_cloud = select(clouds.x, clouds.y, rows);
    return b;
}

// Index within the cloud of the k-th owned point; past the end it repeats the last point
// (loads stay in bounds and the loop uniform; those results are not written).
fn owned(b: Block, k: u32) -> u32 {
    return min(b.first + k * WG, params.n - 1u);
}

struct Owned {
    ax: vec4<f32>, ay: vec4<f32>, az: vec4<f32>,
    bx: vec4<f32>, by: vec4<f32>, bz: vec4<f32>,
}

fn load_owned(b: Block) -> Owned {
    let base = b.own_cloud * params.n;
    let p0 = points[base + owned(b, 0u)];
    let p1 = points[base + owned(b, 1u)];
    let p2 = points[base + owned(b, 2u)];
    let p3 = points[base + owned(b, 3u)];
    let p4 = points[base + owned(b, 4u)];
    let p5 = points[base + owned(b, 5u)];
    let p6 = points[base + owned(b, 6u)];
    let p7 = points[base + owned(b, 7u)];
    var o: Owned;
    o.ax = vec4<f32>(p0.x, p1.x, p2.x, p3.x);
    o.ay = vec4<f32>(p0.y, p1.y, p2.y, p3.y);
    o.az = vec4<f32>(p0.z, p1.z, p2.z, p3.z);
    o.bx = vec4<f32>(p4.x, p5.x, p6.x, p7.x);
    o.by = vec4<f32>(p4.y, p5.y, p6.y, p7.y);
    o.bz = vec4<f32>(p4.z, p5.z, p6.z, p7.z);
    return o;
}

fn unpack(v: vec4<f32>, w: vec4<f32>, k: u32) -> f32 {
    let both = array<f32, 8>(v.x, v.y, v.z, v.w, w.x, w.y, w.z, w.w);
    return both[k];
}

// Bindings 2 and 3 (points, pairs) are shared by the three entry points; the state buffers
// change role (and access) between them.
@group(0) @binding(1) var<storage, read_write> ratio_l_out: array<f32>;
@group(0) @binding(4) var<storage, read> remain_l_in: array<f32>;
@group(0) @binding(5) var<storage, read> remain_r_in: array<f32>;

@compute @workgroup_size(WG)
fn row_ratio(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let b = block_of(wid, nwg, lid, true);
    if b.first >= params.n {
        return;
    }
    let o = load_owned(b);
    let level = params.level;
    var sa = vec4<f32>(0.0);
    var sb = vec4<f32>(0.0);
    let other = b.other_cloud * params.n;
    let state = b.pair * params.n;
    for (var j = 0u; j < params.n; j++) {
        let t = points[other + j];
        let rem = remain_r_in[state + j];
        let dax = o.ax - t.x;
        let day = o.ay - t.y;
        let daz = o.az - t.z;
        sa += exp_neg(level * (dax * dax + day * day + daz * daz)) * rem;
        let dbx = o.bx - t.x;
        let dby = o.by - t.y;
        let dbz = o.bz - t.z;
        sb += exp_neg(level * (dbx * dbx + dby * dby + dbz * dbz)) * rem;
    }
    for (var k = 0u; k < 8u; k++) {
        let i = b.first + k * WG;
        if i < params.n {
            ratio_l_out[state + i] = remain_l_in[state + i] / (1e-9 + unpack(sa, sb, k));
        }
    }
}

@group(0) @binding(1) var<storage, read_write> remain_r_io: array<f32>;
@group(0) @binding(4) var<storage, read> ratio_l_in: array<f32>;
@group(0) @binding(5) var<storage, read_write> ratio_r_out: array<f32>;

@compute @workgroup_size(WG)
fn col_update(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let b = block_of(wid, nwg, lid, false);
    if b.first >= params.n {
        return;
    }
    let o = load_owned(b);
    let level = params.level;
    var ca = vec4<f32>(0.0);
    var cb = vec4<f32>(0.0);
    let other = b.other_cloud * params.n;
    let state = b.pair * params.n;
    for (var i = 0u; i < params.n; i++) {
        let t = points[other + i];
        let r = ratio_l_in[state + i];
        let dax = o.ax - t.x;
        let day = o.ay - t.y;
        let daz = o.az - t.z;
        ca += exp_neg(level * (dax * dax + day * day + daz * daz)) * r;
        let dbx = o.bx - t.x;
        let dby = o.by - t.y;
        let dbz = o.bz - t.z;
        cb += exp_neg(level * (dbx * dbx + dby * dby + dbz * dbz)) * r;
    }
    for (var k = 0u; k < 8u; k++) {
        let j = b.first + k * WG;
        if j < params.n {
            let rem = remain_r_io[state + j];
            let consumed = unpack(ca, cb, k) * rem;
            ratio_r_out[state + j] = min(rem / (consumed + 1e-9), 1.0) * rem;
            remain_r_io[state + j] = max(rem - consumed, 0.0);
        }
    }
}

@group(0) @binding(1) var<storage, read_write> remain_l_io: array<f32>;
@group(0) @binding(4) var<storage, read_write> ratio_l_io: array<f32>;
@group(0) @binding(5) var<storage, read> ratio_r_in: array<f32>;
@group(0) @binding(6) var<storage, read_write> cost_rows: array<f32>;
@group(0) @binding(7) var<storage, read> remain_r_next: array<f32>;

// The weights of this level (.cur) and, with FUSE_NEXT, of the next one (.next).
struct Weights {
    cur: vec4<f32>,
    next: vec4<f32>,
}

fn weights(d2: vec4<f32>) -> Weights {
    var w: Weights;
    if FUSE_NEXT {
        w.next = exp_neg(params.next_level * d2);
        if QUARTER {
            let sq = w.next * w.next;
            w.cur = sq * sq;
        } else {
            w.cur = exp_neg(params.level * d2);
        }
    } else {
        w.cur = exp_neg(params.level * d2);
    }
    return w;
}

@compute @workgroup_size(WG)
fn row_cost(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    let b = block_of(wid, nwg, lid, true);
    if b.first >= params.n {
        return;
    }
    let o = load_owned(b);
    let state = b.pair * params.n;
    var ra: vec4<f32>;
    var rb: vec4<f32>;
    for (var k = 0u; k < 4u; k++) {
        ra[k] = ratio_l_io[state + owned(b, k)];
        rb[k] = ratio_l_io[state + owned(b, k + 4u)];
    }
    var ua = vec4<f32>(0.0);
    var ub = vec4<f32>(0.0);
    var costa = vec4<f32>(0.0);
    var costb = vec4<f32>(0.0);
    var sa = vec4<f32>(0.0);
    var sb = vec4<f32>(0.0);
    let other = b.other_cloud * params.n;
    for (var j = 0u; j < params.n; j++) {
        let t = points[other + j];
        let rr = ratio_r_in[state + j];
        let dax = o.ax - t.x;
        let day = o.ay - t.y;
        let daz = o.az - t.z;
        let da = dax * dax + day * day + daz * daz;
        let ea = weights(da);
        let wa = ea.cur * ra * rr;
        ua += wa;
        costa += wa * sqrt(da);
        let dbx = o.bx - t.x;
        let dby = o.by - t.y;
        let dbz = o.bz - t.z;
        let db = dbx * dbx + dby * dby + dbz * dbz;
        let eb = weights(db);
        let wb = eb.cur * rb * rr;
        ub += wb;
        costb += wb * sqrt(db);
        if FUSE_NEXT {
            let rem = remain_r_next[state + j];
            sa += ea.next * rem;
            sb += eb.next * rem;
        }
    }
    for (var k = 0u; k < 8u; k++) {
        let i = b.first + k * WG;
        if i < params.n {
            let remain = max(remain_l_io[state + i] - unpack(ua, ub, k), 0.0);
            remain_l_io[state + i] = remain;
            cost_rows[state + i] += unpack(costa, costb, k);
            if FUSE_NEXT {
                ratio_l_io[state + i] = remain / (1e-9 + unpack(sa, sb, k));
            }
        }
    }
}
