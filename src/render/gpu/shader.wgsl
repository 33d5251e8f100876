// SMIRK's shaded face render on the GPU (src/gpu_render.rs draws with it). Every convention
// comes from the Rust side: the pixel-centre frame (the vertex stage maps screen space so that
// the hardware's pixel centres are camera::pixel_center_ndc), the raster depth offset, the
// light directions, albedo and intensity (render.rs) arrive in `params`; NUM_LIGHTS is
// prepended by gpu_render.rs from render::LIGHT_DIRECTIONS.

struct Params {
    // Unit directions towards the lights (xyz; w unused).
    lights: array<vec4<f32>, NUM_LIGHTS>,
    albedo: f32,
    light_intensity: f32,
    // camera::RASTER_DEPTH_OFFSET, and 1 / the raster depth mapped to the far plane.
    depth_offset: f32,
    depth_scale: f32,
}

@group(0) @binding(0) var<uniform> params: Params;

struct VertexIn {
    // Screen space (src/camera.rs): x right and y down in [-1, 1], smaller z nearer.
    @location(0) screen: vec3<f32>,
    // The vertex normal (render::vertex_normals).
    @location(1) normal: vec3<f32>,
    // Index into the mesh's faces of the triangle this corner belongs to.
    @location(2) face: u32,
    @builtin(vertex_index) index: u32,
}

struct VertexOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) normal: vec3<f32>,
    // One-hot per corner, so the fragment receives the barycentrics of its pixel centre.
    @location(1) bary: vec3<f32>,
    @location(2) @interpolate(flat) face: u32,
}

@vertex
fn vs_main(v: VertexIn) -> VertexOut {
    var out: VertexOut;
    // Screen y points down and clip y up; the depth test keeps the smallest raster depth.
    let depth = (v.screen.z + params.depth_offset) * params.depth_scale;
    out.clip = vec4<f32>(v.screen.x, -v.screen.y, depth, 1.0);
    out.normal = v.normal;
    let corner = v.index % 3u;
    out.bary = vec3<f32>(f32(corner == 0u), f32(corner == 1u), f32(corner == 2u));
    out.face = v.face;
    return out;
}

struct FragmentOut {
    // (b0, b1, b2, shaded value).
    @location(0) shade: vec4<f32>,
    @location(1) face: i32,
}

// render::shade: the mean over the lights of clamp(n . l, 0, 1) * intensity.
fn shade(n: vec3<f32>) -> f32 {
    var sum = 0.0;
    for (var k = 0u; k < NUM_LIGHTS; k++) {
        sum += clamp(dot(n, params.lights[k].xyz), 0.0, 1.0) * params.light_intensity;
    }
    return sum / f32(NUM_LIGHTS);
}

@fragment
fn fs_main(f: VertexOut) -> FragmentOut {
    var out: FragmentOut;
    let albedo = (f.bary.x + f.bary.y + f.bary.z) * params.albedo;
    out.shade = vec4<f32>(f.bary, albedo * shade(f.normal));
    out.face = i32(f.face);
    return out;
}
