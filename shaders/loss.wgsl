// Scalar losses with mean reduction: an elementwise loss term, optionally weighted, summed
// in two stages (per-workgroup partial sums, then one workgroup), and the elementwise
// gradient. The loss kind is an override constant, so each kind is its own pipeline.
//   KIND 0 MSE (a - b)^2, 1 L1 |a - b|, 2 BCE with logits a, targets b,
//   3 KL of N(a, exp(b)) to N(0, 1): 0.5 (a^2 + exp(b) - 1 - b).
// Mean = sum(w * term) / sum(w) (weighted) or sum(term) / n.

struct LossParams {
    n: u32,
    partials: u32,
    pad0: u32,
    pad1: u32,
}

override WG: u32 = 256u;
override ITEMS: u32 = 8u;
override KIND: u32 = 0u;
override WEIGHTED: bool = false;
// loss_grad: 0 = gradient wrt a, 1 = wrt b.
override WHICH: u32 = 0u;

@group(0) @binding(0) var<uniform> params: LossParams;

fn linear_wg(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x + wid.z * nwg.x * nwg.y;
}

fn term(a: f32, b: f32) -> f32 {
    switch KIND {
        case 0u: { let d = a - b; return d * d; }
        case 1u: { return abs(a - b); }
        // max(a, 0) - a b + log(1 + exp(-|a|)): no overflow for any logit.
        case 2u: { return max(a, 0.0) - a * b + log(1.0 + exp(-abs(a))); }
        default: { return 0.5 * (a * a + exp(b) - 1.0 - b); }
    }
}

fn term_grad(a: f32, b: f32) -> f32 {
    if (WHICH == 0u) {
        switch KIND {
            case 0u: { return 2.0 * (a - b); }
            case 1u: { return sign(a - b); } // subgradient 0 at a == b
            case 2u: { return 1.0 / (1.0 + exp(-a)) - b; }
            default: { return a; }
        }
    }
    switch KIND {
        case 0u: { return -2.0 * (a - b); }
        case 1u: { return -sign(a - b); }
        case 2u: { return -a; }
        default: { return 0.5 * (exp(b) - 1.0); }
    }
}

// ---- stage 1: partial sums (numerator, denominator) per workgroup
@group(0) @binding(1) var<storage, read_write> partial_out: array<vec2<f32>>;
@group(0) @binding(2) var<storage, read> pa: array<f32>;
@group(0) @binding(3) var<storage, read> pb: array<f32>;
@group(0) @binding(4) var<storage, read> pw: array<f32>;

var<workgroup> shared_sums: array<vec2<f32>, 256>;

@compute @workgroup_size(WG)
fn loss_partials(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_index) lid: u32) {
    let wg = linear_wg(wid, nwg);
    if (wg >= params.partials) { return; }
    let base = wg * WG * ITEMS + lid;
    var acc = vec2<f32>(0.0);
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i < params.n) {
            let t = term(pa[i], pb[i]);
            if (WEIGHTED) {
                let w = pw[i];
                acc += vec2<f32>(w * t, w);
            } else {
                acc.x += t;
            }
        }
    }
    shared_sums[lid] = acc;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s / 2u) {
        if (lid < s) {
            shared_sums[lid] += shared_sums[lid + s];
        }
        workgroupBarrier();
    }
    if (lid == 0u) {
        partial_out[wg] = shared_sums[0];
    }
}

// ---- stage 2: one workgroup sums the partials; result = (mean, denominator)
@group(0) @binding(1) var<storage, read_write> result: array<f32>;
@group(0) @binding(2) var<storage, read> partial_in: array<vec2<f32>>;

@compute @workgroup_size(WG)
fn loss_finish(@builtin(local_invocation_index) lid: u32) {
    var acc = vec2<f32>(0.0);
    for (var i = lid; i < params.partials; i += WG) {
        acc += partial_in[i];
    }
    shared_sums[lid] = acc;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s / 2u) {
        if (lid < s) {
            shared_sums[lid] += shared_sums[lid + s];
        }
        workgroupBarrier();
    }
    if (lid == 0u) {
        let total = shared_sums[0];
        var den = f32(params.n);
        if (WEIGHTED) { den = total.y; }
        // An all-zero mask gives loss 0 (and gradient 0), not NaN.
        result[0] = select(0.0, total.x / den, den != 0.0);
        result[1] = den;
    }
}

// ---- gradient: d loss / d a (or b) = g * w * term'(a, b) / den
@group(0) @binding(1) var<storage, read_write> grad_out: array<f32>;
@group(0) @binding(2) var<storage, read> ga: array<f32>;
@group(0) @binding(3) var<storage, read> gb: array<f32>;
@group(0) @binding(4) var<storage, read> gw: array<f32>;
// [loss, den] of the forward
@group(0) @binding(5) var<storage, read> forward_result: array<f32>;
// the incoming scalar gradient
@group(0) @binding(6) var<storage, read> upstream: array<f32>;

@compute @workgroup_size(WG)
fn loss_grad(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let base = linear_wg(wid, nwg) * WG * ITEMS + lid;
    let den = forward_result[1];
    let scale = select(0.0, upstream[0] / den, den != 0.0);
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        var s = scale;
        if (WEIGHTED) { s *= gw[i]; }
        grad_out[i] = s * term_grad(ga[i], gb[i]);
    }
}
