// LayerNorm over the last axis of [rows, c] (biased variance, two passes: mean, then the mean
// of squared deviations), affine w, b [c].
// * `layer_norm_row`: one invocation per row (CPU adapters);
// * `layer_norm_wg`:  one 256-invocation workgroup per row, tree reductions in workgroup memory.
// Rows past the x limit of a dispatch continue in y (see `groups_1d`).

// Keep in sync with `LayerNormParams` in src/backend/gpu/norm.rs.
struct Params {
    rows: u32, c: u32, eps: f32, pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<f32>;
@group(0) @binding(3) var<storage, read> b: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(256, 1, 1)
fn layer_norm_row(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let row = (wid.y * nwg.x + wid.x) * 256u + lid;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.c;
    var sum = 0.0;
    for (var j = 0u; j < p.c; j++) {
        sum += x[base + j];
    }
    let mean = sum / f32(p.c);
    var sq = 0.0;
    for (var j = 0u; j < p.c; j++) {
        let d = x[base + j] - mean;
        sq += d * d;
    }
    let inv = inverseSqrt(sq / f32(p.c) + p.eps);
    for (var j = 0u; j < p.c; j++) {
        out[base + j] = (x[base + j] - mean) * inv * w[j] + b[j];
    }
}

var<workgroup> red: array<f32, 256>;

fn reduce_sum(lid: u32, v: f32) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var s = 128u; s > 0u; s >>= 1u) {
        if (lid < s) {
            red[lid] += red[lid + s];
        }
        workgroupBarrier();
    }
    let total = red[0];
    workgroupBarrier();
    return total;
}

@compute @workgroup_size(256, 1, 1)
fn layer_norm_wg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let row = wid.y * nwg.x + wid.x;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.c;
    var sum = 0.0;
    for (var j = lid; j < p.c; j += 256u) {
        sum += x[base + j];
    }
    let mean = reduce_sum(lid, sum) / f32(p.c);
    var sq = 0.0;
    for (var j = lid; j < p.c; j += 256u) {
        let d = x[base + j] - mean;
        sq += d * d;
    }
    let inv = inverseSqrt(reduce_sum(lid, sq) / f32(p.c) + p.eps);
    for (var j = lid; j < p.c; j += 256u) {
        out[base + j] = (x[base + j] - mean) * inv * w[j] + b[j];
    }
}
