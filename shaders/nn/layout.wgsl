// Pure data movement, one invocation per output value:
// * `patchify`:      image [c, h, w] -> patches [(h/p)*(w/p), c*p*p], rows ordered (c, ky, kx);
// * `unpatchify`:    blocks [(h/p)*(w/p), c*p*p] -> map [c, h, w] (pixel shuffle);
// * `tokens_to_map`: tokens [n, c] -> map [c, n] (h = n here);
// * `crop`:          [c, h, w] -> top-left [c, oh, ow];
// * `transpose_k`:   a k-contiguous matmul operand to an n-contiguous [batch][k][n] copy, with
//                    k = c, n = h, the source's n stride = w, batch stride = p, offset = oh:
//                    out[(z*k + kk)*n + j] = x[oh + z*p + j*w + kk].
// 1-d grid folded into y past the per-dimension workgroup limit (see `groups_1d`).

// Keep in sync with `LayoutParams` in src/backend/gpu/layout.rs.
struct Params {
    count: u32, c: u32, h: u32, w: u32,
    p: u32, oh: u32, ow: u32, pad0: u32,
}

// Threads per workgroup: set by the backend (`WG_1D` in src/backend/gpu/context.rs).
override WG: u32;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

fn index(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.y * nwg.x + wid.x) * WG + lid;
}

@compute @workgroup_size(WG, 1, 1)
fn patchify(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o = index(wid, nwg, lid);
    if (o >= p.count) {
        return;
    }
    let pp = p.p * p.p;
    let row = p.c * pp;
    let t = o / row;
    let r = o % row;
    let ch = r / pp;
    let ky = (r / p.p) % p.p;
    let kx = r % p.p;
    let wp = p.w / p.p;
    let y = (t / wp) * p.p + ky;
    let xx = (t % wp) * p.p + kx;
    out[o] = x[(ch * p.h + y) * p.w + xx];
}

@compute @workgroup_size(WG, 1, 1)
fn unpatchify(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o = index(wid, nwg, lid);
    if (o >= p.count) {
        return;
    }
    let ch = o / (p.h * p.w);
    let y = (o / p.w) % p.h;
    let xx = o % p.w;
    let wp = p.w / p.p;
    let t = (y / p.p) * wp + xx / p.p;
    out[o] = x[t * (p.c * p.p * p.p) + (ch * p.p + y % p.p) * p.p + xx % p.p];
}

@compute @workgroup_size(WG, 1, 1)
fn tokens_to_map(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o = index(wid, nwg, lid);
    if (o >= p.count) {
        return;
    }
    let ch = o / p.h;
    let t = o % p.h;
    out[o] = x[t * p.c + ch];
}

@compute @workgroup_size(WG, 1, 1)
fn crop(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o = index(wid, nwg, lid);
    if (o >= p.count) {
        return;
    }
    let ch = o / (p.oh * p.ow);
    let y = (o / p.ow) % p.oh;
    let xx = o % p.ow;
    out[o] = x[(ch * p.h + y) * p.w + xx];
}

@compute @workgroup_size(WG, 1, 1)
fn transpose_k(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o = index(wid, nwg, lid);
    if (o >= p.count) {
        return;
    }
    let z = o / (p.c * p.h);
    let kk = (o / p.h) % p.c;
    let j = o % p.h;
    out[o] = x[p.oh + z * p.p + j * p.w + kk];
}

// `copy_range`: out[ow + i] = x[oh + i] for i < count (row blocks of token tensors: the two
// views stacked for the encoder, and split again).
@compute @workgroup_size(WG, 1, 1)
fn copy_range(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = index(wid, nwg, lid);
    if (i >= p.count) {
        return;
    }
    out[p.ow + i] = x[p.oh + i];
}
