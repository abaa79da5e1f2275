// Elementwise ops over `count` values: `add` (out = x + y) and `relu` (out = max(x, 0)).
// `relu` leaves `y` unbound (the backend binds a placeholder). 1-d grid folded into y past the per-dimension workgroup limit (see `groups_1d`).

// Keep in sync with `ElementwiseParams` in src/backend/gpu/elementwise.rs.
struct Params {
    count: u32, pad0: u32, pad1: u32, pad2: u32,
}

// Threads per workgroup: set by the backend (`WG_1D` in src/backend/gpu/context.rs).
override WG: u32;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> y: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

fn index(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.y * nwg.x + wid.x) * WG + lid;
}

@compute @workgroup_size(WG, 1, 1)
fn add(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = index(wid, nwg, lid);
    if (i < p.count) {
        out[i] = x[i] + y[i];
    }
}

@compute @workgroup_size(WG, 1, 1)
fn relu(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = index(wid, nwg, lid);
    if (i < p.count) {
        out[i] = max(x[i], 0.0);
    }
}
