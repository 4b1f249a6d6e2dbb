// Elementwise kernels: binary arithmetic with numpy broadcasting, unary functions and their
// derivatives, fill. The op is an override constant, so each op is its own specialized
// pipeline. Each invocation handles ITEMS elements spaced WG apart (neighbouring invocations
// touch neighbouring elements: coalesced on GPUs, vectorized across lanes on lavapipe).
// The *_vec4 entries do the same on vec4 elements where the sizes allow (elementwise.rs
// decides): lavapipe loads storage one lane at a time, with a bounds check per load, so a
// vec4 load costs about a third of four scalar ones per element.

struct ElementwiseParams {
    n: u32,
    rank: u32,
    alpha: f32,
    beta: f32,
    a_strides: array<vec4<u32>, 2>, // strides of a per output dim, innermost first (0: broadcast)
    b_strides: array<vec4<u32>, 2>,
}

override WG: u32 = 256u;
override ITEMS: u32 = 4u;
override OP: u32 = 0u;
override BROADCAST: bool = true;
// Output dims as override constants, innermost first (E0 is the last axis): the compiler
// turns `/` and `%` into multiply-shifts; integer division dominates on CPU adapters.
override RANK: u32 = 0u;
// vec4 binary with broadcasting: an operand whose innermost stride is 0 is read as one
// scalar splat over the 4 lanes (its innermost stride is 1 otherwise).
override A_SPLAT: bool = false;
override B_SPLAT: bool = false;
override E0: u32 = 1u;
override E1: u32 = 1u;
override E2: u32 = 1u;
override E3: u32 = 1u;
override E4: u32 = 1u;
override E5: u32 = 1u;
override E6: u32 = 1u;
override E7: u32 = 1u;

fn split(rest: ptr<function, u32>, size: u32, d: u32, ia: ptr<function, u32>, ib: ptr<function, u32>) {
    let c = *rest % size;
    *rest = *rest / size;
    *ia += c * dim(params.a_strides, d);
    *ib += c * dim(params.b_strides, d);
}

// The element offsets (a, b) of output element i of a broadcasting binary op.
fn operand_offsets(i: u32) -> vec2<u32> {
    var ia = 0u;
    var ib = 0u;
    var rest = i;
    if (RANK > 0u) { split(&rest, E0, 0u, &ia, &ib); }
    if (RANK > 1u) { split(&rest, E1, 1u, &ia, &ib); }
    if (RANK > 2u) { split(&rest, E2, 2u, &ia, &ib); }
    if (RANK > 3u) { split(&rest, E3, 3u, &ia, &ib); }
    if (RANK > 4u) { split(&rest, E4, 4u, &ia, &ib); }
    if (RANK > 5u) { split(&rest, E5, 5u, &ia, &ib); }
    if (RANK > 6u) { split(&rest, E6, 6u, &ia, &ib); }
    if (RANK > 7u) { split(&rest, E7, 7u, &ia, &ib); }
    return vec2<u32>(ia, ib);
}

@group(0) @binding(0) var<uniform> params: ElementwiseParams;
// The output comes first so that every entry point uses bindings 1..n without gaps.
@group(0) @binding(1) var<storage, read_write> out0: array<f32>;
@group(0) @binding(2) var<storage, read> in0: array<f32>;
@group(0) @binding(3) var<storage, read> in1: array<f32>;

fn dim(a: array<vec4<u32>, 2>, d: u32) -> u32 {
    return a[d / 4u][d % 4u];
}

fn first_item(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    let wg = wid.x + wid.y * nwg.x + wid.z * nwg.x * nwg.y;
    return wg * WG * ITEMS + lid;
}

fn binary_op(a: f32, b: f32) -> f32 {
    switch OP {
        case 0u: { return a + b; }
        case 1u: { return a - b; }
        case 2u: { return a * b; }
        case 3u: { return a / b; }
        case 4u: { return max(a, b); }
        case 5u: { return min(a, b); }
        default: { return select(0.0, 1.0, a >= b); }   // the mask max / min backward use
    }
}

@compute @workgroup_size(WG)
fn binary(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let base = first_item(wid, nwg, lid);
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        var ia = i;
        var ib = i;
        if (BROADCAST) {
            let o = operand_offsets(i);
            ia = o.x;
            ib = o.y;
        }
        out0[i] = binary_op(in0[ia], in1[ib]);
    }
}

fn sigmoid(x: f32) -> f32 {
    if (x >= 0.0) { return 1.0 / (1.0 + exp(-x)); }
    let e = exp(x);
    return e / (1.0 + e);
}

fn stable_tanh(x: f32) -> f32 {
    let t = exp(-2.0 * abs(x));
    return sign(x) * (1.0 - t) / (1.0 + t);
}

// OP codes shared with elementwise.rs `Unary`.
fn unary_op(x: f32) -> f32 {
    switch OP {
        case 0u: { return x * sigmoid(x); }                          // silu
        case 1u: { return select(params.alpha * x, x, x > 0.0); }    // leaky_relu(alpha)
        case 2u: { return sigmoid(x); }
        case 3u: { return stable_tanh(x); }
        case 4u: { return max(x, 0.0) + log(1.0 + exp(-abs(x))); }   // softplus
        case 5u: { return exp(x); }
        case 6u: { return log(x); }
        case 7u: { return sqrt(x); }
        case 8u: { return x * x; }
        case 9u: { return -x; }
        case 10u: { return abs(x); }
        case 11u: { return x + params.alpha; }                       // add_scalar
        default: { return x * params.alpha; }                        // mul_scalar
    }
}

// d op / dx, given x and y = op(x).
fn unary_derivative(x: f32, y: f32) -> f32 {
    switch OP {
        case 0u: { let s = sigmoid(x); return s * (1.0 + x * (1.0 - s)); }
        case 1u: { return select(params.alpha, 1.0, x > 0.0); }
        case 2u: { return y * (1.0 - y); }
        case 3u: { return 1.0 - y * y; }
        case 4u: { return sigmoid(x); }
        case 5u: { return y; }
        case 6u: { return 1.0 / x; }
        case 7u: { return 0.5 / y; }
        case 8u: { return 2.0 * x; }
        case 9u: { return -1.0; }
        case 10u: { return sign(x); }
        case 11u: { return 1.0; }
        default: { return params.alpha; }
    }
}

// out0 = y, in0 = x.
@compute @workgroup_size(WG)
fn unary(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let base = first_item(wid, nwg, lid);
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        out0[i] = unary_op(in0[i]);
    }
}

// out0 = grad_x, in0 = x, in1 = y, grad_y.
@group(0) @binding(4) var<storage, read> grad_y: array<f32>;

@compute @workgroup_size(WG)
fn unary_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_index) lid: u32) {
    let base = first_item(wid, nwg, lid);
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        out0[i] = grad_y[i] * unary_derivative(in0[i], in1[i]);
    }
}

// out0[i] = alpha.
@compute @workgroup_size(WG)
fn fill(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let base = first_item(wid, nwg, lid);
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        out0[i] = params.alpha;
    }
}

// ---- vec4 variants: params.n counts vec4 elements -------------------------------------

@group(0) @binding(1) var<storage, read_write> out4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> in4_0: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> in4_1: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> grad4: array<vec4<f32>>;

fn binary_op4(a: vec4<f32>, b: vec4<f32>) -> vec4<f32> {
    switch OP {
        case 0u: { return a + b; }
        case 1u: { return a - b; }
        case 2u: { return a * b; }
        case 3u: { return a / b; }
        case 4u: { return max(a, b); }
        case 5u: { return min(a, b); }
        default: { return select(vec4<f32>(0.0), vec4<f32>(1.0), a >= b); }
    }
}

// The 4 lanes at element index e (a multiple of 4) of a flat operand, or its scalar at e
// splatted.
fn load_a(e: u32, splat: bool) -> vec4<f32> {
    if (splat) { return vec4<f32>(in4_0[e / 4u][e % 4u]); }
    return in4_0[e / 4u];
}
fn load_b(e: u32, splat: bool) -> vec4<f32> {
    if (splat) { return vec4<f32>(in4_1[e / 4u][e % 4u]); }
    return in4_1[e / 4u];
}

@compute @workgroup_size(WG)
fn binary_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let base = first_item(wid, nwg, lid);
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        if (!BROADCAST) {
            out4[i] = binary_op4(in4_0[i], in4_1[i]);
            continue;
        }
        let o = operand_offsets(i * 4u);
        out4[i] = binary_op4(load_a(o.x, A_SPLAT), load_b(o.y, B_SPLAT));
    }
}

fn unary_op4(x: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(unary_op(x.x), unary_op(x.y), unary_op(x.z), unary_op(x.w));
}

// Whether the derivative reads y = op(x) (sigmoid, tanh, exp, sqrt); the others skip the
// load.
override NEEDS_Y: bool = OP == 2u || OP == 3u || OP == 5u || OP == 7u;

fn derivative4(x: vec4<f32>, y: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(unary_derivative(x.x, y.x), unary_derivative(x.y, y.y),
                     unary_derivative(x.z, y.z), unary_derivative(x.w, y.w));
}

@compute @workgroup_size(WG)
fn unary_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let base = first_item(wid, nwg, lid);
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        out4[i] = unary_op4(in4_0[i]);
    }
}

// out4 = alpha: `fill` as vec4 stores (lavapipe stores lane by lane, a vec4 for a little
// more than a float).
@compute @workgroup_size(WG)
fn fill_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let base = first_item(wid, nwg, lid);
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        out4[i] = vec4<f32>(params.alpha);
    }
}

// out4 = grad_x, in4_0 = x, in4_1 = y, grad4 = grad_y.
@compute @workgroup_size(WG)
fn unary_backward_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                       @builtin(local_invocation_index) lid: u32) {
    let base = first_item(wid, nwg, lid);
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        var y = vec4<f32>(0.0);
        if (NEEDS_Y) { y = in4_1[i]; }
        out4[i] = grad4[i] * derivative4(in4_0[i], y);
    }
}
