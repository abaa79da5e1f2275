// RoPE2D on [n, heads*d], rotate-half within each half of every head: the first half of a head
// rotates with the token's row y = t / grid_w, the second with its column x = t % grid_w.
// `table` is [positions, d/2]: row p = cos(p f_k) for k < d/4, then sin(p f_k) (built on the
// host). One invocation per rotated pair (t, head, half, k), i.e. n*c/2 invocations.
// 1-d grid folded into y past the per-dimension workgroup limit (see `groups_1d`).

// Keep in sync with `RopeParams` in src/backend/gpu/rope.rs.
struct Params {
    pairs: u32, c: u32, d: u32, grid_w: u32,
}

// Threads per workgroup: set by the backend (`WG_1D` in src/backend/gpu/context.rs).
override WG: u32;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> table: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn rope2d(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = (wid.y * nwg.x + wid.x) * WG + lid;
    if (i >= p.pairs) {
        return;
    }
    let half = p.d / 2u;
    let nf = half / 2u;
    let per_token = p.c / 2u;
    let t = i / per_token;
    let r = i % per_token; // = head * half + side * nf + k
    let head = r / half;
    let side = (r / nf) % 2u;
    let k = r % nf;
    let pos = select(t / p.grid_w, t % p.grid_w, side == 1u);
    let cs = table[pos * half + k];
    let sn = table[pos * half + nf + k];
    let a = t * p.c + head * p.d + side * half + k;
    let u = x[a];
    let v = x[a + nf];
    out[a] = u * cs - v * sn;
    out[a + nf] = v * cs + u * sn;
}
