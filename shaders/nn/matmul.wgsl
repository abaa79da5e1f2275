// Batched strided matmul with a fused epilogue:
//   out[b][m][n] = act(alpha * sum_k A[b][m][k] * B[b][k][n] + bias) + residual[b][m][n]
// A(m, k) = a[a_off + b*a_bs + m*a_ms + k*a_ks], B(k, n) = b[b_off + b*b_bs + k*b_ks + n*b_ns],
// out(m, n) = out[c_off + b*c_bs + m*c_ms + n] (residual uses the same indexing).
// One of A's strides is 1 (A_K_CONTIG: along k, else along m), likewise for B (along k or n);
// the override constants let the compiler see the unit stride.
// Two kernel shapes: `matmul_reg` (TM x TN outputs per invocation straight from global memory,
// for CPU adapters where workgroup barriers are expensive) and `matmul_tiled` (64x64 tiles staged
// in workgroup memory, for GPUs).

// Keep in sync with `MatmulParams` in src/backend/gpu/matmul.rs.
struct Params {
    m: u32, n: u32, k: u32, flags: u32,
    a_off: u32, a_ms: u32, a_ks: u32, a_bs: u32,
    b_off: u32, b_ks: u32, b_ns: u32, b_bs: u32,
    c_off: u32, c_ms: u32, c_bs: u32, bias_div: u32,
    alpha: f32, act: u32, pad0: u32, pad1: u32,
}

// Bits of `flags` and codes of `act`, set by the backend (src/backend/gpu/matmul.rs).
override HAS_BIAS: u32;
override BIAS_PER_ROW: u32;
override HAS_RESIDUAL: u32;
override ACT_GELU: u32;
override ACT_RELU: u32;

override A_K_CONTIG: bool = true;
override B_K_CONTIG: bool = true;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> residual: array<f32>;
@group(0) @binding(5) var<storage, read_write> out: array<f32>;

// erf(z) for |z| < 1 as z * P(z^2); erfc(z) * exp(z^2) for 1 <= z < 4 as Q(z - 2.5). Least-squares
// fits (near-minimax) made for this file; max error in f32 about 1e-7 (|z| < 1) and 4e-8 (erfc).
// For z >= 4, erfc(z) < 1.6e-8 and is taken as 0.
fn erf_small(z: f32) -> f32 {
    let t = z * z;
    let poly = 1.128379161 + t * (-3.761261242e-1 + t * (1.128347790e-1 + t * (-2.685016836e-2
        + t * (5.182325857e-3 + t * (-7.962757272e-4 + t * 7.709605887e-5)))));
    return z * poly;
}

fn erfc_large(z: f32) -> f32 {
    if (z >= 4.0) {
        return 0.0;
    }
    let u = z - 2.5;
    let q = 2.108063575e-1 + u * (-7.434733646e-2 + u * (2.493820378e-2 + u * (-8.001696409e-3
        + u * (2.465982165e-3 + u * (-7.331466456e-4 + u * (2.129723539e-4 + u * (-5.952961253e-5
        + u * (1.435350619e-5 + u * (-3.744391040e-6 + u * (1.671832676e-6 + u * -4.269412355e-7))))))))));
    return exp(-z * z) * q;
}

// Exact (erf) GELU: x * Phi(x) = 0.5 x (1 + erf(x / sqrt 2)). For x < 0 the bracket is taken as
// erfc(|z|) directly, so it keeps its relative accuracy instead of cancelling.
fn gelu(x: f32) -> f32 {
    let z = x * 0.70710678118654752;
    let az = abs(z);
    var two_phi: f32;
    if (az < 1.0) {
        two_phi = 1.0 + erf_small(z);
    } else if (z > 0.0) {
        two_phi = 2.0 - erfc_large(az);
    } else {
        two_phi = erfc_large(az);
    }
    return 0.5 * x * two_phi;
}

fn epilogue(m: u32, n: u32, bz: u32, acc: f32) {
    if (m >= p.m || n >= p.n) {
        return;
    }
    var v = acc * p.alpha;
    if ((p.flags & HAS_BIAS) != 0u) {
        let i = select(n, m, (p.flags & BIAS_PER_ROW) != 0u);
        v += bias[i / p.bias_div];
    }
    if (p.act == ACT_GELU) {
        v = gelu(v);
    } else if (p.act == ACT_RELU) {
        v = max(v, 0.0);
    }
    let o = p.c_off + bz * p.c_bs + m * p.c_ms + n;
    if ((p.flags & HAS_RESIDUAL) != 0u) {
        v += residual[o];
    }
    out[o] = v;
}

fn a_at(base: u32, m: u32, k: u32) -> f32 {
    if (A_K_CONTIG) {
        return a[base + m * p.a_ms + k];
    }
    return a[base + m + k * p.a_ks];
}

fn b_at(base: u32, k: u32, n: u32) -> f32 {
    if (B_K_CONTIG) {
        return b[base + n * p.b_ns + k];
    }
    return b[base + k * p.b_ks + n];
}

// ---- register-blocked (CPU adapters): each invocation owns TM rows x 4 columns, 64 invocations
// of a workgroup lie side by side along n, so the SIMD lanes of a CPU driver read B contiguously
// and the same A values. B must be n-contiguous (the backend transposes k-contiguous operands
// first). With VEC4 (k, A's offsets and strides, B's offsets and strides all multiples of 4,
// A k-contiguous) A and B are read as vec4 through the `a4`/`b4` views of the same buffers.
const TM: u32 = 16u; // REG_TILE in matmul.rs: (TM, 64 invocations x 4 columns), checked against TM by a test

override VEC4: bool = false;

@group(0) @binding(6) var<storage, read> a4: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read> b4: array<vec4<f32>>;

fn b_row(bbase: u32, k: u32, n0: u32, nlast: u32) -> vec4<f32> {
    let o = bbase + k * p.b_ks;
    return vec4<f32>(b[o + n0], b[o + min(n0 + 1u, nlast)], b[o + min(n0 + 2u, nlast)], b[o + min(n0 + 3u, nlast)]);
}

@compute @workgroup_size(64, 1, 1)
fn matmul_reg(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let n0 = gid.x * 4u;
    let m0 = wid.y * TM;
    let bz = wid.z;
    if (n0 >= p.n) {
        return;
    }
    let abase = p.a_off + bz * p.a_bs;
    let bbase = p.b_off + bz * p.b_bs;
    let nlast = p.n - 1u;
    // Out-of-range rows read the last valid one; their results are not stored.
    var rows: array<u32, TM>;
    for (var i = 0u; i < TM; i++) {
        rows[i] = min(m0 + i, p.m - 1u);
    }
    var acc: array<vec4<f32>, TM>;
    for (var i = 0u; i < TM; i++) {
        acc[i] = vec4<f32>(0.0);
    }
    if (VEC4 && n0 + 3u <= nlast) {
        let k4 = p.k / 4u;
        let bstride4 = p.b_ks / 4u;
        let bcol4 = (bbase + n0) / 4u;
        for (var kq = 0u; kq < k4; kq++) {
            let bo = bcol4 + 4u * kq * bstride4;
            let b0 = b4[bo];
            let b1 = b4[bo + bstride4];
            let b2 = b4[bo + 2u * bstride4];
            let b3 = b4[bo + 3u * bstride4];
            for (var i = 0u; i < TM; i++) {
                let av = a4[(abase + rows[i] * p.a_ms) / 4u + kq];
                acc[i] = fma(vec4<f32>(av.x), b0, acc[i]);
                acc[i] = fma(vec4<f32>(av.y), b1, acc[i]);
                acc[i] = fma(vec4<f32>(av.z), b2, acc[i]);
                acc[i] = fma(vec4<f32>(av.w), b3, acc[i]);
            }
        }
    } else {
        for (var k = 0u; k < p.k; k++) {
            let bv = b_row(bbase, k, n0, nlast);
            for (var i = 0u; i < TM; i++) {
                acc[i] = fma(vec4<f32>(a_at(abase, rows[i], k)), bv, acc[i]);
            }
        }
    }
    for (var i = 0u; i < TM; i++) {
        for (var j = 0u; j < 4u; j++) {
            epilogue(m0 + i, n0 + j, bz, acc[i][j]);
        }
    }
}

// ---- tiled: a 16 x 16 workgroup computes a 64 x 64 tile, 4 x 4 outputs per invocation at
// stride 16 (rows ty + 16 i, columns tx + 16 j), with 64 x 16 slabs of A and B in workgroup memory.
const BM: u32 = 64u;
const BN: u32 = 64u;
const BK: u32 = 16u; // TILED_TILE in matmul.rs is checked against BM, BN by a test

var<workgroup> a_tile: array<f32, 1024>; // [BK][BM]
var<workgroup> b_tile: array<f32, 1024>; // [BK][BN]

@compute @workgroup_size(16, 16, 1)
fn matmul_tiled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let tm0 = wid.y * BM;
    let tn0 = wid.x * BN;
    let bz = wid.z;
    let t = lid.y * 16u + lid.x;
    let abase = p.a_off + bz * p.a_bs;
    let bbase = p.b_off + bz * p.b_bs;
    var acc: array<vec4<f32>, 4>;
    for (var i = 0u; i < 4u; i++) {
        acc[i] = vec4<f32>(0.0);
    }
    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        // 1024 elements per slab, 4 per invocation; consecutive invocations take consecutive
        // addresses along the operand's contiguous axis.
        for (var r = 0u; r < 4u; r++) {
            let idx = t + r * 256u;
            var mk: vec2<u32>; // (m or n within the tile, k within the slab)
            if (A_K_CONTIG) {
                mk = vec2<u32>(idx / BK, idx % BK);
            } else {
                mk = vec2<u32>(idx % BM, idx / BM);
            }
            let gm = tm0 + mk.x;
            let gk = k0 + mk.y;
            var v = 0.0;
            if (gm < p.m && gk < p.k) {
                v = a_at(abase, gm, gk);
            }
            a_tile[mk.y * BM + mk.x] = v;
            var nk: vec2<u32>;
            if (B_K_CONTIG) {
                nk = vec2<u32>(idx / BK, idx % BK);
            } else {
                nk = vec2<u32>(idx % BN, idx / BN);
            }
            let gn = tn0 + nk.x;
            let gk2 = k0 + nk.y;
            var w = 0.0;
            if (gn < p.n && gk2 < p.k) {
                w = b_at(bbase, gk2, gn);
            }
            b_tile[nk.y * BN + nk.x] = w;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            let bv = vec4<f32>(b_tile[kk * BN + lid.x], b_tile[kk * BN + lid.x + 16u], b_tile[kk * BN + lid.x + 32u], b_tile[kk * BN + lid.x + 48u]);
            for (var i = 0u; i < 4u; i++) {
                acc[i] = fma(vec4<f32>(a_tile[kk * BM + lid.y + 16u * i]), bv, acc[i]);
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        for (var j = 0u; j < 4u; j++) {
            epilogue(tm0 + lid.y + 16u * i, tn0 + lid.x + 16u * j, bz, acc[i][j]);
        }
    }
}
