// Conv2d as an implicit GEMM (no im2col buffer): out[co][pix] = sum_r w[co][r] * X[r][pix] with
// r = (ci, ky, kx) and X[r][(oy, ox)] = x[ci][oy*stride + ky - pad][ox*stride + kx - pad]
// (zero outside the image, ReLU'd first when RELU_INPUT), then + bias[co] + residual[co][pix].
// * `conv2d_reg`:   16 output channels x 4 pixels per invocation straight from global memory
//                   (CPU adapters);
// * `conv2d_tiled`: 64 x 64 output tiles with 16-deep slabs of w and X in workgroup memory (GPUs).

// Keep in sync with `ConvParams` in src/backend/gpu/conv.rs.
struct Params {
    ci: u32, h: u32, w: u32, co: u32,
    kh: u32, kw: u32, stride: u32, pad: u32,
    ho: u32, wo: u32, flags: u32, kk: u32,
}

// Bits of `flags`, set by the backend (src/backend/gpu/conv.rs).
override HAS_BIAS: u32;
override HAS_RESIDUAL: u32;
override RELU_INPUT: u32;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> wt: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> residual: array<f32>;
@group(0) @binding(5) var<storage, read_write> out: array<f32>;

fn input(v: f32) -> f32 {
    if ((p.flags & RELU_INPUT) != 0u) {
        return max(v, 0.0);
    }
    return v;
}

fn epilogue(co: u32, pix: u32, acc: f32) {
    let npix = p.ho * p.wo;
    if (co >= p.co || pix >= npix) {
        return;
    }
    var v = acc;
    if ((p.flags & HAS_BIAS) != 0u) {
        v += bias[co];
    }
    let o = co * npix + pix;
    if ((p.flags & HAS_RESIDUAL) != 0u) {
        v += residual[o];
    }
    out[o] = v;
}

// ---- register-blocked (CPU adapters): each invocation owns TM output channels x 4 consecutive
// pixels, the 64 invocations of a workgroup lie side by side along the pixels, so the SIMD lanes
// of a CPU driver read neighbouring inputs and the same (workgroup-uniform) weights.
const TM: u32 = 16u; // REG_TILE in conv.rs: (TM, 64 invocations x 4 pixels), checked against TM by a test

@compute @workgroup_size(64, 1, 1)
fn conv2d_reg(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let p0 = gid.x * 4u;
    let c0 = wid.y * TM;
    let npix = p.ho * p.wo;
    if (p0 >= npix) {
        return;
    }
    // Out-of-range pixels and channels compute on the last valid one; they are not stored.
    let pix = min(vec4<u32>(p0, p0 + 1u, p0 + 2u, p0 + 3u), vec4<u32>(npix - 1u));
    let oy = vec4<i32>(pix / p.wo);
    let ox = vec4<i32>(pix % p.wo);
    let iy0 = oy * i32(p.stride) - i32(p.pad);
    let ix0 = ox * i32(p.stride) - i32(p.pad);
    var wrow: array<u32, TM>;
    var acc: array<vec4<f32>, TM>;
    for (var i = 0u; i < TM; i++) {
        wrow[i] = min(c0 + i, p.co - 1u) * p.kk;
        acc[i] = vec4<f32>(0.0);
    }
    let h = i32(p.h);
    let w = i32(p.w);
    var r = 0u;
    for (var ci = 0u; ci < p.ci; ci++) {
        let plane = i32(ci * p.h * p.w);
        for (var ky = 0u; ky < p.kh; ky++) {
            let iy = iy0 + vec4<i32>(i32(ky));
            let row_ok = (iy >= vec4<i32>(0)) & (iy < vec4<i32>(h));
            let row = vec4<i32>(plane) + iy * w;
            for (var kx = 0u; kx < p.kw; kx++) {
                let ix = ix0 + vec4<i32>(i32(kx));
                let ok = row_ok & (ix >= vec4<i32>(0)) & (ix < vec4<i32>(w));
                let idx = vec4<u32>(select(vec4<i32>(0), row + ix, ok));
                let xv = select(vec4<f32>(0.0), vec4<f32>(input(x[idx.x]), input(x[idx.y]), input(x[idx.z]), input(x[idx.w])), ok);
                for (var i = 0u; i < TM; i++) {
                    acc[i] = fma(vec4<f32>(wt[wrow[i] + r]), xv, acc[i]);
                }
                r++;
            }
        }
    }
    for (var i = 0u; i < TM; i++) {
        for (var j = 0u; j < 4u; j++) {
            epilogue(c0 + i, p0 + j, acc[i][j]);
        }
    }
}

// ---- tiled: a 16 x 16 workgroup computes 64 channels x 64 pixels, 4 x 4 per invocation at
// stride 16 (TILED_TILE in conv.rs is checked against BM, BN by a test).
const BM: u32 = 64u;
const BN: u32 = 64u;
const BK: u32 = 16u;

var<workgroup> w_tile: array<f32, 1024>; // [BK][BM]
var<workgroup> x_tile: array<f32, 1024>; // [BK][BN]

@compute @workgroup_size(16, 16, 1)
fn conv2d_tiled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let tc0 = wid.y * BM;
    let tp0 = wid.x * BN;
    let t = lid.y * 16u + lid.x;
    let npix = p.ho * p.wo;
    let khw = p.kh * p.kw;
    var acc: array<vec4<f32>, 4>;
    for (var i = 0u; i < 4u; i++) {
        acc[i] = vec4<f32>(0.0);
    }
    for (var k0 = 0u; k0 < p.kk; k0 += BK) {
        for (var q = 0u; q < 4u; q++) {
            let idx = t + q * 256u;
            // Weights: consecutive invocations read consecutive r of one channel.
            let wm = idx / BK;
            let wk = idx % BK;
            var wv = 0.0;
            if (tc0 + wm < p.co && k0 + wk < p.kk) {
                wv = wt[(tc0 + wm) * p.kk + k0 + wk];
            }
            w_tile[wk * BM + wm] = wv;
            // Input: consecutive invocations read consecutive pixels of one r.
            let xn = idx % BN;
            let xk = idx / BN;
            let gp = tp0 + xn;
            let gr = k0 + xk;
            var xv = 0.0;
            if (gp < npix && gr < p.kk) {
                let ci = gr / khw;
                let ky = (gr / p.kw) % p.kh;
                let kx = gr % p.kw;
                let iy = i32((gp / p.wo) * p.stride + ky) - i32(p.pad);
                let ix = i32((gp % p.wo) * p.stride + kx) - i32(p.pad);
                if (iy >= 0 && iy < i32(p.h) && ix >= 0 && ix < i32(p.w)) {
                    xv = input(x[(ci * p.h + u32(iy)) * p.w + u32(ix)]);
                }
            }
            x_tile[xk * BN + xn] = xv;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            let xr = vec4<f32>(x_tile[kk * BN + lid.x], x_tile[kk * BN + lid.x + 16u], x_tile[kk * BN + lid.x + 32u], x_tile[kk * BN + lid.x + 48u]);
            for (var i = 0u; i < 4u; i++) {
                acc[i] = fma(vec4<f32>(w_tile[kk * BM + lid.y + 16u * i]), xr, acc[i]);
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        for (var j = 0u; j < 4u; j++) {
            epilogue(tc0 + lid.y + 16u * i, tp0 + lid.x + 16u * j, acc[i][j]);
        }
    }
}
