// Copies the views of a resolved render atlas into a planar f32 buffer laid out as the trainer's
// tensors: [view, channel, row, column], 3 × 120 × 120 floats per view, values in [0, 1].

struct Pack {
    // Number of tile columns in the atlas.
    columns: u32,
    // Number of views in this atlas.
    views: u32,
    // Side of one square view in pixels.
    size: u32,
    _pad: u32,
};

@group(0) @binding(0) var atlas: texture_2d<f32>;
@group(0) @binding(1) var<storage, read_write> out: array<f32>;
@group(0) @binding(2) var<uniform> pack: Pack;

@compute @workgroup_size(8, 8, 1)
fn cs_main(@builtin(global_invocation_id) id: vec3<u32>) {
    let x = id.x;
    let y = id.y;
    let v = id.z;
    if (x >= pack.size || y >= pack.size || v >= pack.views) {
        return;
    }
    let tile = vec2<u32>(v % pack.columns, v / pack.columns);
    let texel = textureLoad(atlas, vec2<i32>(tile * pack.size + vec2<u32>(x, y)), 0);
    let plane = pack.size * pack.size;
    let base = v * 3u * plane + y * pack.size + x;
    out[base] = texel.r;
    out[base + plane] = texel.g;
    out[base + 2u * plane] = texel.b;
}
