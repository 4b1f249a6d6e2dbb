// Chamfer nearest-neighbour minima for many cloud pairs in one launch. A metric, not a loss:
// there is no backward.
//
// All clouds of a matrix sit in one vec4 buffer (xyz, w unused); `spans` gives each cloud's
// first point and point count. Each entry of `pairs` is one direction of one pair: for every
// point of the query cloud, the squared distance to its nearest point of the target cloud is
// written at `out_offset + i`. The host sums them in f64, like the CPU reference.
//
// Layout: one workgroup covers WG * 8 query points of one entry; each invocation keeps its 8
// query points and 8 running minima in registers (two vec4 groups, structure of arrays) and
// streams the target cloud once, so one vec4 load feeds 8 distance evaluations. No
// workgroup memory and no barriers: on lavapipe loads and barriers are what costs, and on
// GPUs every invocation of a workgroup reads the same target point (a cache broadcast).

struct ChamferParams {
    entry_count: u32,
    chunks: u32, // workgroups per entry: ceil(longest query cloud / (WG * 8))
    _pad0: u32,
    _pad1: u32,
}

override WG: u32 = 64u;

@group(0) @binding(0) var<uniform> params: ChamferParams;
@group(0) @binding(1) var<storage, read_write> minima: array<f32>;
@group(0) @binding(2) var<storage, read> points: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> spans: array<vec2<u32>>;
// (query cloud, target cloud, output offset, unused)
@group(0) @binding(4) var<storage, read> pairs: array<vec4<u32>>;

@compute @workgroup_size(WG)
fn nearest_sq(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let wg = wid.x + wid.y * nwg.x + wid.z * nwg.x * nwg.y;
    let entry = wg / params.chunks;
    if entry >= params.entry_count {
        return;
    }
    let chunk = wg % params.chunks;
    let pair = pairs[entry];
    let query = spans[pair.x];
    let target_span = spans[pair.y];
    let first = chunk * WG * 8u + lid;
    if first >= query.y {
        return;
    }
    // Query points spaced WG apart; the ones past the end repeat the last point (loads stay
    // in bounds, the loop stays uniform) and are not written.
    let last = query.y - 1u;
    var qa: array<u32, 8>;
    for (var k = 0u; k < 8u; k++) {
        qa[k] = query.x + min(first + k * WG, last);
    }
    let p0 = points[qa[0]];
    let p1 = points[qa[1]];
    let p2 = points[qa[2]];
    let p3 = points[qa[3]];
    let p4 = points[qa[4]];
    let p5 = points[qa[5]];
    let p6 = points[qa[6]];
    let p7 = points[qa[7]];
    let ax = vec4<f32>(p0.x, p1.x, p2.x, p3.x);
    let ay = vec4<f32>(p0.y, p1.y, p2.y, p3.y);
    let az = vec4<f32>(p0.z, p1.z, p2.z, p3.z);
    let bx = vec4<f32>(p4.x, p5.x, p6.x, p7.x);
    let by = vec4<f32>(p4.y, p5.y, p6.y, p7.y);
    let bz = vec4<f32>(p4.z, p5.z, p6.z, p7.z);
    let inf = bitcast<f32>(0x7f800000u);
    var ma = vec4<f32>(inf);
    var mb = vec4<f32>(inf);
    let end = target_span.x + target_span.y;
    for (var j = target_span.x; j < end; j++) {
        let t = points[j];
        let dax = ax - t.x;
        let day = ay - t.y;
        let daz = az - t.z;
        ma = min(ma, dax * dax + day * day + daz * daz);
        let dbx = bx - t.x;
        let dby = by - t.y;
        let dbz = bz - t.z;
        mb = min(mb, dbx * dbx + dby * dby + dbz * dbz);
    }
    let found = array<f32, 8>(ma.x, ma.y, ma.z, ma.w, mb.x, mb.y, mb.z, mb.w);
    for (var k = 0u; k < 8u; k++) {
        let i = first + k * WG;
        if i < query.y {
            minima[pair.z + i] = found[k];
        }
    }
}
