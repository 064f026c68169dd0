// Draws one mesh part into one 120×120 tile of the render atlas: Lambert diffuse plus ambient
// light, from a directional light fixed relative to the camera, times the part's diffuse colour
// and texture. Both faces of open surfaces are lit: a back face uses the flipped normal.

struct View {
    // Projection × view matrix of this tile's camera.
    view_proj: mat4x4<f32>,
    // Unit direction towards the light, world space (xyz); w unused.
    light_dir: vec4<f32>,
    // x: ambient strength, y: diffuse strength; zw unused.
    lighting: vec4<f32>,
};

struct MaterialUniform {
    // rgb: diffuse colour; a unused.
    diffuse: vec4<f32>,
};

// Whether this pipeline samples the diffuse texture (parts without one use the plain colour and
// skip the sampling, which is a large share of a software rasteriser's fragment cost).
override TEXTURED: bool = true;

// The far plane (world units) and the largest packed depth, for the depth output.
override FAR: f32 = 10.0;
override DEPTH_UNITS: f32 = 16777215.0;

@group(0) @binding(0) var<uniform> view: View;
@group(1) @binding(0) var<uniform> material: MaterialUniform;
@group(1) @binding(1) var diffuse_texture: texture_2d<f32>;
@group(1) @binding(2) var diffuse_sampler: sampler;

struct VertexInput {
    @location(0) position: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) uv: vec2<f32>,
};

struct VertexOutput {
    @builtin(position) clip_position: vec4<f32>,
    @location(0) normal: vec3<f32>,
    @location(1) uv: vec2<f32>,
};

@vertex
fn vs_main(in: VertexInput) -> VertexOutput {
    var out: VertexOutput;
    out.clip_position = view.view_proj * vec4<f32>(in.position, 1.0);
    out.normal = in.normal;
    out.uv = in.uv;
    return out;
}

@fragment
fn fs_main(in: VertexOutput, @builtin(front_facing) front_facing: bool) -> @location(0) vec4<f32> {
    var n = normalize(in.normal);
    if (!front_facing) {
        n = -n;
    }
    let lambert = max(dot(n, view.light_dir.xyz), 0.0);
    let shade = view.lighting.x + view.lighting.y * lambert;
    var albedo = material.diffuse.rgb;
    if (TEXTURED) {
        albedo = albedo * textureSample(diffuse_texture, diffuse_sampler, in.uv).rgb;
    }
    return vec4<f32>(clamp(albedo * shade, vec3<f32>(0.0), vec3<f32>(1.0)), 1.0);
}

// The depth output: the same geometry and camera, each pixel the depth of its surface along the
// optical axis (clip-space w of a perspective projection is the camera-space distance in front of
// the camera), packed as a 24-bit fraction of FAR over r, g, b (8 bits each, exact in Rgba8Unorm).

struct DepthOutput {
    @builtin(position) clip_position: vec4<f32>,
    @location(0) depth: f32,
};

@vertex
fn vs_depth(in: VertexInput) -> DepthOutput {
    var out: DepthOutput;
    out.clip_position = view.view_proj * vec4<f32>(in.position, 1.0);
    out.depth = out.clip_position.w;
    return out;
}

@fragment
fn fs_depth(in: DepthOutput) -> @location(0) vec4<f32> {
    let units = u32(clamp(in.depth / FAR, 0.0, 1.0) * DEPTH_UNITS + 0.5);
    let bytes = vec3<u32>((units >> 16u) & 255u, (units >> 8u) & 255u, units & 255u);
    return vec4<f32>(vec3<f32>(bytes) / 255.0, 1.0);
}
