// The example's own mesh shader: Lambert shading of qemesh's interleaved vertices
// (position at location 0, normal at location 1; see qemesh::MeshBuffers::vertex_layout).

struct Scene {
    view_proj: mat4x4<f32>,
    // unit vector toward the light (w unused)
    light: vec4<f32>,
    // linear RGB of the surface, and in w the ambient share of the light
    color: vec4<f32>,
}

@group(0) @binding(0) var<uniform> scene: Scene;

struct VertexOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) normal: vec3<f32>,
}

@vertex
fn vs_main(@location(0) position: vec3<f32>, @location(1) normal: vec3<f32>) -> VertexOut {
    var out: VertexOut;
    out.clip = scene.view_proj * vec4<f32>(position, 1.0);
    // the mesh is drawn in its own frame (no model matrix), so normals need no transform
    out.normal = normal;
    return out;
}

@fragment
fn fs_main(in: VertexOut) -> @location(0) vec4<f32> {
    let n = normalize(in.normal);
    let lambert = max(dot(n, scene.light.xyz), 0.0);
    let ambient = scene.color.w;
    return vec4<f32>(scene.color.rgb * (ambient + (1.0 - ambient) * lambert), 1.0);
}
