// In-place softmax over each row of [rows, n] (max-subtracted, like torch):
// * `softmax_row`: one invocation per row (CPU adapters);
// * `softmax_wg`:  one 256-invocation workgroup per row, tree reductions in workgroup memory.
// Rows past the x limit of a dispatch continue in y (see `groups_1d`).

// Keep in sync with `SoftmaxParams` in src/backend/gpu/attention.rs.
struct Params {
    rows: u32, n: u32, pad0: u32, pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> s: array<f32>;

@compute @workgroup_size(256, 1, 1)
fn softmax_row(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let row = (wid.y * nwg.x + wid.x) * 256u + lid;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.n;
    var mx = s[base];
    for (var j = 1u; j < p.n; j++) {
        mx = max(mx, s[base + j]);
    }
    var sum = 0.0;
    for (var j = 0u; j < p.n; j++) {
        let e = exp(s[base + j] - mx);
        s[base + j] = e;
        sum += e;
    }
    let inv = 1.0 / sum;
    for (var j = 0u; j < p.n; j++) {
        s[base + j] *= inv;
    }
}

var<workgroup> red: array<f32, 256>;

@compute @workgroup_size(256, 1, 1)
fn softmax_wg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let row = wid.y * nwg.x + wid.x;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.n;
    var mx = s[base];
    for (var j = lid; j < p.n; j += 256u) {
        mx = max(mx, s[base + j]);
    }
    red[lid] = mx;
    workgroupBarrier();
    for (var h = 128u; h > 0u; h >>= 1u) {
        if (lid < h) {
            red[lid] = max(red[lid], red[lid + h]);
        }
        workgroupBarrier();
    }
    mx = red[0];
    workgroupBarrier();
    var sum = 0.0;
    for (var j = lid; j < p.n; j += 256u) {
        let e = exp(s[base + j] - mx);
        s[base + j] = e;
        sum += e;
    }
    red[lid] = sum;
    workgroupBarrier();
    for (var h = 128u; h > 0u; h >>= 1u) {
        if (lid < h) {
            red[lid] += red[lid + h];
        }
        workgroupBarrier();
    }
    let inv = 1.0 / red[0];
    for (var j = lid; j < p.n; j += 256u) {
        s[base + j] *= inv;
    }
}
