// Copies a view's offscreen colour target into egui's render pass, pixel for pixel (egui has
// already set the viewport to the view's rectangle).

@group(0) @binding(0) var tex: texture_2d<f32>;

struct VsOut {
    @builtin(position) pos: vec4<f32>,
    @location(0) uv: vec2<f32>,
};

@vertex
fn vs_main(@builtin(vertex_index) vi: u32) -> VsOut {
    // One triangle covering the viewport.
    let uv = vec2<f32>(f32((vi << 1u) & 2u), f32(vi & 2u));
    var out: VsOut;
    out.pos = vec4<f32>(uv.x * 2.0 - 1.0, 1.0 - uv.y * 2.0, 0.0, 1.0);
    out.uv = uv;
    return out;
}

fn texel(uv: vec2<f32>) -> vec4<f32> {
    let dims = vec2<f32>(textureDimensions(tex));
    let p = vec2<u32>(clamp(uv * dims, vec2<f32>(0.0), dims - 1.0));
    return textureLoad(tex, p, 0);
}

// The target stores gamma-encoded colours, like egui.
@fragment
fn fs_main(in: VsOut) -> @location(0) vec4<f32> {
    return texel(in.uv);
}

// For an sRGB render target the hardware encodes on write: decode first.
@fragment
fn fs_main_srgb(in: VsOut) -> @location(0) vec4<f32> {
    let c = texel(in.uv);
    let lo = c.rgb / 12.92;
    let hi = pow((c.rgb + 0.055) / 1.055, vec3<f32>(2.4));
    return vec4<f32>(select(hi, lo, c.rgb <= vec3<f32>(0.04045)), c.a);
}
