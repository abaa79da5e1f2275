// Point cloud: one screen-space quad per point, spanned in the vertex shader (no vertex buffer).
// Keep in sync with src/render/points.rs (`PointUniforms`, `GpuPoint`).

struct Uniforms {
    view_proj: mat4x4<f32>,
    // Target size in pixels.
    viewport: vec2<f32>,
    radius_px: f32,
    conf_bound: f32,
    // 0 rgb, 1 view, 2 confidence, 3 depth, 4 mask.
    color_mode: u32,
    colormap: u32,
    value_min: f32,
    value_max: f32,
    // Bit v set: view v is drawn.
    view_mask: u32,
    // Draw every stride-th point (a lighter cloud while the camera moves).
    stride: u32,
    // 0 every point, 1 "4D": dynamic points of `frame` only, 2 the points of `frame` only.
    frame_mode: u32,
    frame: u32,
};

struct Point {
    pos: vec3<f32>,
    conf: f32,
    // sRGB bytes in r, g, b; the view index (0 or 1) in the top byte.
    rgbv: u32,
    // Dynamic-mask probability, negative when there is none.
    mask: f32,
    // Its frame in a sequence, and bit 0 of `flags` set for a dynamic point.
    frame: u32,
    flags: u32,
};

@group(0) @binding(0) var<uniform> u: Uniforms;
@group(0) @binding(1) var<storage, read> points: array<Point>;
// 256 packed RGBA8 colours per colour map (see src/render/colormap.rs).
@group(0) @binding(2) var<storage, read> lut: array<u32>;

struct VsOut {
    @builtin(position) pos: vec4<f32>,
    @location(0) color: vec4<f32>,
    @location(1) corner: vec2<f32>,
};

fn unpack(c: u32) -> vec3<f32> {
    return vec3<f32>(f32(c & 0xffu), f32((c >> 8u) & 0xffu), f32((c >> 16u) & 0xffu)) / 255.0;
}

fn colormap(t: f32) -> vec3<f32> {
    let i = u32(clamp(t, 0.0, 1.0) * 255.0 + 0.5);
    return unpack(lut[u.colormap * 256u + i]);
}

fn scaled(v: f32) -> f32 {
    let span = u.value_max - u.value_min;
    return select(0.5, (v - u.value_min) / span, span > 0.0);
}

@vertex
fn vs_main(@builtin(vertex_index) vi: u32, @builtin(instance_index) ii: u32) -> VsOut {
    var corners = array<vec2<f32>, 6>(
        vec2<f32>(-1.0, -1.0), vec2<f32>(1.0, -1.0), vec2<f32>(1.0, 1.0),
        vec2<f32>(-1.0, -1.0), vec2<f32>(1.0, 1.0), vec2<f32>(-1.0, 1.0),
    );
    let p = points[ii * u.stride];
    let view = (p.rgbv >> 24u) & 1u;
    let clip = u.view_proj * vec4<f32>(p.pos, 1.0);
    var out: VsOut;
    out.corner = corners[vi];
    let dynamic = (p.flags & 1u) == 1u;
    let in_frames = u.frame_mode == 0u || (u.frame_mode == 1u && (!dynamic || p.frame == u.frame)) || (u.frame_mode == 2u && p.frame == u.frame);
    let visible = ((u.view_mask >> view) & 1u) == 1u && p.conf > u.conf_bound && clip.w > 0.0 && in_frames;
    if !visible {
        // Outside the clip volume: the quad is dropped before rasterisation.
        out.pos = vec4<f32>(0.0, 0.0, -2.0, 1.0);
        out.color = vec4<f32>(0.0);
        return out;
    }
    let offset = out.corner * u.radius_px * 2.0 / u.viewport * clip.w;
    out.pos = clip + vec4<f32>(offset, 0.0, 0.0);
    var rgb = unpack(p.rgbv);
    switch u.color_mode {
        case 1u: {
            rgb = select(vec3<f32>(0.96, 0.56, 0.16), vec3<f32>(0.18, 0.55, 0.96), view == 1u);
        }
        case 2u: {
            rgb = colormap(scaled(p.conf));
        }
        case 3u: {
            rgb = colormap(scaled(p.pos.z));
        }
        case 4u: {
            if p.mask >= 0.0 {
                let grey = vec3<f32>(dot(rgb, vec3<f32>(0.299, 0.587, 0.114)) * 0.6 + 0.2);
                rgb = mix(grey, vec3<f32>(0.95, 0.12, 0.1), clamp(p.mask, 0.0, 1.0));
            }
        }
        default: {}
    }
    out.color = vec4<f32>(rgb, 1.0);
    return out;
}

@fragment
fn fs_main(in: VsOut) -> @location(0) vec4<f32> {
    if dot(in.corner, in.corner) > 1.0 {
        discard;
    }
    return in.color;
}
