// Shaded mesh previews (src/render/mesh.rs). A depth-only pass from the key light fills a
// shadow map; then the ground plane and the mesh are drawn: Lambert key and fill lights,
// a hemisphere ambient, a rim light, and the key light's shadow on the ground and on the
// mesh itself. Positions are relative to the mesh's bounding-box centre (f32 keeps its
// precision for meshes far from the origin).
//
// Faces are shaded flat, with the normal from the screen-space derivatives of the
// position: facets stay visible, no normals need uploading, and a face wound the wrong
// way cannot turn black (the normal is turned to face the camera).

struct Scene {
    view_proj: mat4x4<f32>,
    light_view_proj: mat4x4<f32>,
    // camera position (xyz)
    eye: vec4<f32>,
    // unit vectors toward the key and the fill light (xyz)
    key_dir: vec4<f32>,
    fill_dir: vec4<f32>,
    // x: ground height, y: half extent of the ground square, z and w: distances from the
    // centre where the ground (its shadow) starts and ends fading into the background
    ground: vec4<f32>,
    // linear RGB of the mesh and of the background (the ground has the background's colour)
    base_color: vec4<f32>,
    background: vec4<f32>,
    // x: shadow-map texel size in uv, y: normal offset of shadow lookups on the mesh
    // (world units), z: darkness of the ground shadow (0..1)
    shadow: vec4<f32>,
}

@group(0) @binding(0) var<uniform> scene: Scene;
@group(0) @binding(1) var shadow_map: texture_depth_2d;
@group(0) @binding(2) var shadow_sampler: sampler_comparison;

struct Surface {
    @builtin(position) clip: vec4<f32>,
    @location(0) world: vec3<f32>,
}

@vertex
fn vs_shadow(@location(0) position: vec3<f32>) -> @builtin(position) vec4<f32> {
    return scene.light_view_proj * vec4(position, 1.0);
}

@vertex
fn vs_mesh(@location(0) position: vec3<f32>) -> Surface {
    var out: Surface;
    out.clip = scene.view_proj * vec4(position, 1.0);
    out.world = position;
    return out;
}

@vertex
fn vs_ground(@builtin(vertex_index) index: u32) -> Surface {
    // two triangles over the ground square, centred under the mesh
    var corners = array(
        vec2(-1.0, -1.0), vec2(1.0, -1.0), vec2(1.0, 1.0),
        vec2(-1.0, -1.0), vec2(1.0, 1.0), vec2(-1.0, 1.0),
    );
    let xz = corners[index % 6u] * scene.ground.y;
    var out: Surface;
    out.world = vec3(xz.x, scene.ground.x, xz.y);
    out.clip = scene.view_proj * vec4(out.world, 1.0);
    return out;
}

// Fraction of the key light that reaches `world` (1 lit, 0 shadowed): 3x3 taps of the
// bilinear comparison filter, for a soft edge. Outside the shadow map nothing casts.
fn key_light_visibility(world: vec3<f32>) -> f32 {
    let p = scene.light_view_proj * vec4(world, 1.0);
    let ndc = p.xyz / p.w;
    let uv = vec2(0.5 + 0.5 * ndc.x, 0.5 - 0.5 * ndc.y);
    if any(uv < vec2(0.0)) || any(uv > vec2(1.0)) {
        return 1.0;
    }
    // ground beyond the light's far plane: compare at the far plane (casters are nearer)
    let depth = clamp(ndc.z, 0.0, 1.0);
    var lit = 0.0;
    for (var dy = -1; dy <= 1; dy++) {
        for (var dx = -1; dx <= 1; dx++) {
            let offset = vec2(f32(dx), f32(dy)) * scene.shadow.x;
            lit += textureSampleCompareLevel(shadow_map, shadow_sampler, uv + offset, depth);
        }
    }
    return lit / 9.0;
}

@fragment
fn fs_mesh(in: Surface) -> @location(0) vec4<f32> {
    // derivatives first: they need uniform control flow
    let face = cross(dpdx(in.world), dpdy(in.world));
    let to_eye = normalize(scene.eye.xyz - in.world);
    var n = normalize(face);
    if dot(n, to_eye) < 0.0 {
        n = -n;
    }
    let visible = key_light_visibility(in.world + n * scene.shadow.y);
    let key = max(dot(n, scene.key_dir.xyz), 0.0) * visible;
    let fill = max(dot(n, scene.fill_dir.xyz), 0.0);
    let sky = 0.5 + 0.5 * n.y;
    let rim = pow(1.0 - max(dot(n, to_eye), 0.0), 3.0);
    let lit = scene.base_color.rgb * (0.85 * key + 0.22 * fill + 0.20 * sky);
    return vec4(lit + vec3(0.30, 0.32, 0.36) * rim, 1.0);
}

@fragment
fn fs_ground(in: Surface) -> @location(0) vec4<f32> {
    let fade = 1.0 - smoothstep(scene.ground.z, scene.ground.w, length(in.world.xz));
    let shade = 1.0 - scene.shadow.z * (1.0 - key_light_visibility(in.world)) * fade;
    return vec4(scene.background.rgb * shade, 1.0);
}
