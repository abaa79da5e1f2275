// Line segments: one screen-space quad per segment, spanned in the vertex shader, depth-tested
// against the points. Keep in sync with src/render/lines.rs (`LineUniforms`, `GpuSegment`).

struct Uniforms {
    view_proj: mat4x4<f32>,
    viewport: vec2<f32>,
    _pad0: f32,
    _pad1: f32,
};

struct Segment {
    a: vec3<f32>,
    width_px: f32,
    b: vec3<f32>,
    // RGBA8, sRGB.
    rgba: u32,
};

@group(0) @binding(0) var<uniform> u: Uniforms;
@group(0) @binding(1) var<storage, read> segments: array<Segment>;

struct VsOut {
    @builtin(position) pos: vec4<f32>,
    @location(0) color: vec4<f32>,
};

@vertex
fn vs_main(@builtin(vertex_index) vi: u32, @builtin(instance_index) ii: u32) -> VsOut {
    // (end, side) per corner: end 0 = a, 1 = b.
    var corners = array<vec2<f32>, 6>(
        vec2<f32>(0.0, -1.0), vec2<f32>(1.0, -1.0), vec2<f32>(1.0, 1.0),
        vec2<f32>(0.0, -1.0), vec2<f32>(1.0, 1.0), vec2<f32>(0.0, 1.0),
    );
    let s = segments[ii];
    let ca = u.view_proj * vec4<f32>(s.a, 1.0);
    let cb = u.view_proj * vec4<f32>(s.b, 1.0);
    var out: VsOut;
    let c = s.rgba;
    out.color = vec4<f32>(f32(c & 0xffu), f32((c >> 8u) & 0xffu), f32((c >> 16u) & 0xffu), f32(c >> 24u)) / 255.0;
    if ca.w <= 0.0 || cb.w <= 0.0 {
        out.pos = vec4<f32>(0.0, 0.0, -2.0, 1.0);
        return out;
    }
    let pa = ca.xy / ca.w * u.viewport;
    let pb = cb.xy / cb.w * u.viewport;
    let d = pb - pa;
    let dir = select(vec2<f32>(1.0, 0.0), normalize(d), dot(d, d) > 1e-12);
    let normal = vec2<f32>(-dir.y, dir.x);
    let corner = corners[vi];
    let base = select(ca, cb, corner.x > 0.5);
    let offset = normal * corner.y * s.width_px / u.viewport * base.w;
    out.pos = base + vec4<f32>(offset, 0.0, 0.0);
    return out;
}

@fragment
fn fs_main(in: VsOut) -> @location(0) vec4<f32> {
    return in.color;
}
