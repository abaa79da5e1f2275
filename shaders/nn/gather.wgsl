// `gather_rows`: out[r][k] = x[rows[r]][k] for the `count = len(rows)·c` output values of a
// [n, c] tensor, one invocation each (the kept keys and values of a masked cross-attention).
// 1-d grid folded into y past the per-dimension workgroup limit (see `groups_1d`).

// Keep in sync with `GatherParams` in src/backend/gpu/gather.rs.
struct Params {
    count: u32, c: u32, pad0: u32, pad1: u32,
}

// Threads per workgroup: set by the backend (`WG_1D` in src/backend/gpu/context.rs).
override WG: u32;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> rows: array<u32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn gather_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o = (wid.y * nwg.x + wid.x) * WG + lid;
    if (o >= p.count) {
        return;
    }
    out[o] = x[rows[o / p.c] * p.c + o % p.c];
}
