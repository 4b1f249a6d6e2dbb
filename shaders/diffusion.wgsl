// Kernels of the diffusion U-Net that no other family covers: the sinusoidal timestep
// embedding and the dropout mask. Neither has learned inputs: the embedding is a function
// of the (integer) timestep, and the mask is a constant the caller multiplies by, so the
// autograd of that product gives dropout's backward.

struct DiffusionParams {
    // embedding: rows (batch) and half the embedding width; mask: elements in n, rows 1.
    rows: u32,
    half: u32,
    // embedding: ln(max period); mask: drop probability.
    a: f32,
    // mask: the kept values' scale 1 / (1 - p).
    b: f32,
}

override WG: u32 = 64u;

@group(0) @binding(0) var<uniform> params: DiffusionParams;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

// The engine folds large linear dispatches into y and z (Workgroups::Linear).
fn flat_index(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return ((wid.z * nwg.y + wid.y) * nwg.x + wid.x) * WG + lid;
}

// dst [rows, 2·half]: [cos(t f_i) | sin(t f_i)], f_i = exp(-ln(max period) · i / half), t
// from src [rows]. The phase is reduced to whole turns first so sin and cos only ever see
// arguments in [-π, π] (t f reaches 1000 rad, where adapters' builtins lose accuracy).
@compute @workgroup_size(WG)
fn timestep_embedding(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    let width = 2u * params.half;
    if (idx >= params.rows * width) {
        return;
    }
    let row = idx / width;
    let j = idx % width;
    let i = j % params.half;
    let freq = exp(-params.a * f32(i) / f32(params.half));
    let turns = src[row] * (freq * 0.15915494);
    let angle = 6.2831855 * (turns - round(turns));
    dst[idx] = select(sin(angle), cos(angle), j < params.half);
}

// dst = (u >= p) / (1 - p) for uniform u in [0, 1) from src: an element is kept with
// probability 1 - p and scaled so the expectation is unchanged.
@compute @workgroup_size(WG)
fn dropout_mask(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    if (idx >= params.rows) {
        return;
    }
    dst[idx] = select(0.0, params.b, src[idx] >= params.a);
}
