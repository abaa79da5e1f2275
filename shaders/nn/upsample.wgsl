// Bilinear x2 upsampling with align_corners=True: [c, h, w] -> [c, 2h, 2w], one invocation per
// output value. Source coordinates are `scale * dst` in f32 with scale = (in-1)/(out-1) computed
// on the host, as torch computes them; the weights are `src - floor(src)` and its complement.
// 1-d grid folded into y past the per-dimension workgroup limit (see `groups_1d`).

// Keep in sync with `UpsampleParams` in src/backend/gpu/upsample.rs.
struct Params {
    count: u32, h: u32, w: u32, pad0: u32,
    scale_y: f32, scale_x: f32, pad1: u32, pad2: u32,
}

// Threads per workgroup: set by the backend (`WG_1D` in src/backend/gpu/context.rs).
override WG: u32;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn upsample2x(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o = (wid.y * nwg.x + wid.x) * WG + lid;
    if (o >= p.count) {
        return;
    }
    let wo = 2u * p.w;
    let ho = 2u * p.h;
    let ch = o / (ho * wo);
    let oy = (o / wo) % ho;
    let ox = o % wo;
    let sy = p.scale_y * f32(oy);
    let sx = p.scale_x * f32(ox);
    let y0 = min(u32(sy), p.h - 1u);
    let x0 = min(u32(sx), p.w - 1u);
    let y1 = min(y0 + 1u, p.h - 1u);
    let x1 = min(x0 + 1u, p.w - 1u);
    let ly1 = sy - f32(y0);
    let lx1 = sx - f32(x0);
    let ly0 = 1.0 - ly1;
    let lx0 = 1.0 - lx1;
    let base = ch * p.h * p.w;
    let top = lx0 * x[base + y0 * p.w + x0] + lx1 * x[base + y0 * p.w + x1];
    let bottom = lx0 * x[base + y1 * p.w + x0] + lx1 * x[base + y1 * p.w + x1];
    out[o] = ly0 * top + ly1 * bottom;
}
