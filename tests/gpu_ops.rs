//! Every op of the `gpu` backend against the `cpu` backend (the reference for the ops'
//! semantics) on random inputs of awkward shapes: sizes that are not multiples of the kernels'
//! tiles (32 for the register kernels, 64 for the tiled ones), K not a multiple of 4, odd grids,
//! both convolution paths (1×1 matmul and implicit GEMM). Both kernel styles run on whatever
//! adapter is present (lavapipe in CI): the register-blocked kernels that CPU adapters get and
//! the shared-memory tiled kernels that real GPUs get.
//!
//! Tolerances: `u = 2^-24` is the f32 unit roundoff. A K-term dot product summed in any order
//! has a rounding error of at most `K·u·Σ|aᵢbᵢ|` (Higham's γ_K bound), both backends have such an
//! error, so sums are compared within `2·K·u·Σ|aᵢbᵢ|` per element, with `Σ|aᵢbᵢ|` computed by the
//! CPU backend on the absolute values of the operands. Data movement must be exact.

use std::sync::OnceLock;

use d2viz::backend::cpu::CpuBackend;
use d2viz::backend::gpu::{GpuBackend, GpuOptions, KernelStyle};
use d2viz::backend::{Act, Backend};
use d2viz::tensor::HostTensor;

mod common;
use common::random;

const U: f32 = 1.0 / (1 << 24) as f32;

fn gpu(style: KernelStyle) -> &'static GpuBackend {
    static REG: OnceLock<GpuBackend> = OnceLock::new();
    static TILED: OnceLock<GpuBackend> = OnceLock::new();
    let cell = match style {
        KernelStyle::Register => &REG,
        KernelStyle::Tiled => &TILED,
    };
    cell.get_or_init(|| match GpuBackend::with_options(GpuOptions { allow_software: true, kernels: Some(style) }) {
        Ok(b) => b,
        Err(e) => panic!("no GPU adapter (lavapipe is required for these tests): {e}"),
    })
}

const STYLES: [KernelStyle; 2] = [KernelStyle::Register, KernelStyle::Tiled];

fn abs(t: &HostTensor) -> HostTensor {
    HostTensor { shape: t.shape.clone(), data: t.data.iter().map(|v| v.abs()).collect() }
}

/// Uploads `inputs` to `$backend`, runs `$body` with `$t` the uploaded tensors, downloads.
macro_rules! run_on {
    ($backend:expr, [$($input:expr),* $(,)?], |$b:ident, $t:ident| $body:expr) => {{
        let $b = $backend;
        let $t: Vec<_> = [$($input),*].iter().map(|x: &&HostTensor| $b.upload(x.view()).unwrap()).collect();
        $b.download(&$body.unwrap()).unwrap()
    }};
}

/// `(cpu result, gpu result)` of one op; the body is expanded once per backend type.
macro_rules! both {
    ($style:expr, [$($input:expr),* $(,)?], |$b:ident, $t:ident| $body:expr) => {
        (run_on!(&CpuBackend::new(), [$($input),*], |$b, $t| $body), run_on!(gpu($style), [$($input),*], |$b, $t| $body))
    };
}

/// Asserts `|gpu - cpu| <= tol[i]` elementwise and equal shapes.
fn assert_close(what: &str, cpu: &HostTensor, gpu: &HostTensor, tol: impl Fn(usize) -> f32) {
    assert_eq!(cpu.shape, gpu.shape, "{what}: shapes");
    let mut worst = (0.0f32, 0usize);
    for (i, (a, b)) in cpu.data.iter().zip(&gpu.data).enumerate() {
        let err = (a - b).abs();
        assert!(err <= tol(i), "{what}: element {i}: cpu {a} vs gpu {b} (|diff| {err} > tol {})", tol(i));
        if err > worst.0 {
            worst = (err, i);
        }
    }
    eprintln!("{what}: max |diff| {:.3e} at {}", worst.0, worst.1);
}

fn assert_equal(what: &str, cpu: &HostTensor, gpu: &HostTensor) {
    assert_close(what, cpu, gpu, |_| 0.0);
}

/// Per-element `2·K·u·Σ|aᵢbᵢ|` (see the module doc), plus `extra`.
fn dot_tol(k: usize, abs_sum: &HostTensor, extra: f32) -> impl Fn(usize) -> f32 + '_ {
    move |i| 2.0 * k as f32 * U * abs_sum.data[i] + extra
}

#[test]
fn linear_with_bias_act_and_residual() {
    // (N, K, M): K not a multiple of 4, N and M across tile edges, a single row, and K, M
    // multiples of 4 (the register kernel's vec4 path) with M past one 256-column workgroup.
    for (n, k, m) in [(37, 53, 70), (130, 96, 67), (1, 7, 3), (50, 64, 260)] {
        let x = random(&[n, k], 1, -1.0, 1.0);
        let w = random(&[m, k], 2, -1.0, 1.0);
        let b = random(&[m], 3, -1.0, 1.0);
        let r = random(&[n, m], 4, -1.0, 1.0);
        let cpu_abs = run_on!(&CpuBackend::new(), [&abs(&x), &abs(&w), &abs(&b)], |be, t| be.linear(&t[0], &t[1], Some(&t[2]), Act::None, None));
        for style in STYLES {
            for act in [Act::None, Act::Gelu, Act::Relu] {
                let (c, g) = both!(style, [&x, &w, &b, &r], |be, t| be.linear(&t[0], &t[1], Some(&t[2]), act, Some(&t[3])));
                // GELU and ReLU are 1-Lipschitz (|GELU'| < 1.13), the residual adds one rounding
                // of |r| ≤ 1, and the erf approximation adds at most 1e-7·|x|/2 ≤ 2e-6 here.
                let tol = |i: usize| 1.13 * dot_tol(k, &cpu_abs, 0.0)(i) + 2.0 * U * 2.0 + 2e-6;
                assert_close(&format!("linear {n}x{k}x{m} {act:?} {style:?}"), &c, &g, tol);
            }
            let (c, g) = both!(style, [&x, &w], |be, t| be.linear(&t[0], &t[1], None, Act::None, None));
            let cpu_abs_nb = run_on!(&CpuBackend::new(), [&abs(&x), &abs(&w)], |be, t| be.linear(&t[0], &t[1], None, Act::None, None));
            assert_close(&format!("linear {n}x{k}x{m} no bias {style:?}"), &c, &g, dot_tol(k, &cpu_abs_nb, 0.0));
        }
    }
}

#[test]
fn gelu_matches_exact_erf_gelu() {
    // x·1 + 0 through a 1-wide linear isolates the activation. The reference is erf in f64,
    // rounded once; ours is an f32 erf approximation accurate to ~1e-7, so the GELU error is at
    // most 0.5·|x|·1e-7 plus a few roundings of the result (4 ulp).
    let n = 4001;
    let x = HostTensor { shape: vec![n, 1], data: (0..n).map(|i| -10.0 + 20.0 * i as f32 / (n - 1) as f32).collect() };
    let exact = HostTensor {
        shape: vec![n, 1],
        data: x.data.iter().map(|&v| (0.5 * v as f64 * (1.0 + libm::erf(v as f64 * std::f64::consts::FRAC_1_SQRT_2))) as f32).collect(),
    };
    let one = HostTensor { shape: vec![1, 1], data: vec![1.0] };
    for style in STYLES {
        let g = run_on!(gpu(style), [&x, &one], |be, t| be.linear(&t[0], &t[1], None, Act::Gelu, None));
        assert_close(&format!("gelu {style:?}"), &exact, &g, |i| 0.5 * x.data[i].abs() * 1e-7 + 4.0 * U * exact.data[i].abs() + 1e-12);
    }
}

#[test]
fn layer_norm_rows() {
    for (n, c) in [(19, 37), (5, 1000), (300, 8)] {
        let x = random(&[n, c], 5, -2.0, 3.0);
        let w = random(&[c], 6, 0.5, 1.5);
        let b = random(&[c], 7, -0.5, 0.5);
        for style in STYLES {
            let (cr, g) = both!(style, [&x, &w, &b], |be, t| be.layer_norm(&t[0], &t[1], &t[2], 1e-6));
            // The reference is f64; ours sums c values in f32 twice (mean, variance): relative
            // error of the normalised value ≤ ~2·c·u, times |w|·|x̂| ≤ |out| + |b|.
            let tol = |i: usize| 4.0 * c as f32 * U * (cr.data[i].abs() + 1.0);
            assert_close(&format!("layer_norm {n}x{c} {style:?}"), &cr, &g, tol);
        }
    }
}

#[test]
fn rope2d_odd_grid() {
    // 35 tokens on a 7-wide grid (5 rows), 2 heads of 8 (half 4, 2 frequencies), table of 7 rows.
    let (n, heads, d, grid_w) = (35, 2, 8, 7);
    let x = random(&[n, heads * d], 8, -1.0, 1.0);
    let table = d2viz::model::rope::table(d, 100.0, 7);
    for style in STYLES {
        let (c, g) = both!(style, [&x, &table], |be, t| be.rope2d(&t[0], heads, grid_w, &t[1]));
        // Each output is a 2-term sum of products of values ≤ 1: a few roundings of ≤ 2, whether
        // or not the compiler fuses them into an fma.
        assert_close(&format!("rope2d {style:?}"), &c, &g, |_| 4.0 * U * 2.0);
    }
}

#[test]
fn attention_self_and_cross() {
    // (Nq, Nk, heads, d): cross-attention with different token counts, tile-crossing sizes,
    // a single query, and Nk a multiple of 4 (vec4 path of both products).
    for (nq, nk, heads, d) in [(45, 61, 3, 8), (70, 70, 2, 16), (1, 5, 1, 4), (33, 44, 2, 8)] {
        let c = heads * d;
        let q = random(&[nq, c], 9, -1.5, 1.5);
        let k = random(&[nk, c], 10, -1.5, 1.5);
        let v = random(&[nk, c], 11, -1.0, 1.0);
        for style in STYLES {
            let (cr, g) = both!(style, [&q, &k, &v], |be, t| be.attention(&t[0], &t[1], &t[2], heads));
            // Scores |s| ≤ d·1.5²/√d carry dot-product errors ≤ 2·d·u·|s|max, which perturb each
            // softmax weight relatively by as much; exp's own error (WGSL allows 3 + 2|x| ulp,
            // |x| ≤ 2·|s|max) adds to that, and the weighted sum of |v| ≤ 1 adds Nk·u.
            let smax = d as f32 * 2.25 / (d as f32).sqrt();
            let tol = 2.0 * (2.0 * d as f32 * U * smax + (3.0 + 4.0 * smax) * U) + 2.0 * nk as f32 * U;
            assert_close(&format!("attention {nq}x{nk} h{heads} d{d} {style:?}"), &cr, &g, |_| tol);
        }
    }
}

#[test]
fn add_and_relu_are_exact() {
    let a = random(&[3, 7, 11], 12, -1.0, 1.0);
    let b = random(&[3, 7, 11], 13, -1.0, 1.0);
    for style in STYLES {
        let (c, g) = both!(style, [&a, &b], |be, t| be.add(&t[0], &t[1]));
        assert_equal("add", &c, &g);
        let (c, g) = both!(style, [&a], |be, t| be.relu(&t[0]));
        assert_equal("relu", &c, &g);
    }
}

#[test]
fn layout_ops_are_exact() {
    let img = random(&[3, 12, 20], 14, -1.0, 1.0);
    let blocks = random(&[15, 3 * 16], 15, -1.0, 1.0);
    let tokens = random(&[15, 7], 16, -1.0, 1.0);
    let map = random(&[3, 7, 9], 17, -1.0, 1.0);
    let style = KernelStyle::Register; // these kernels have one shape for every adapter
    let (c, g) = both!(style, [&img], |be, t| be.patchify(&t[0], 4));
    assert_equal("patchify", &c, &g);
    let (c, g) = both!(style, [&blocks], |be, t| be.unpatchify(&t[0], (3, 5), 4));
    assert_equal("unpatchify", &c, &g);
    let (c, g) = both!(style, [&tokens], |be, t| be.tokens_to_map(&t[0], (3, 5)));
    assert_equal("tokens_to_map", &c, &g);
    let (c, g) = both!(style, [&map], |be, t| be.crop(&t[0], 5, 6));
    assert_equal("crop", &c, &g);
    let other = random(&[4, 7], 18, -1.0, 1.0);
    let (c, g) = both!(style, [&tokens, &other], |be, t| be.concat_rows(&[&t[0], &t[1]]));
    assert_equal("concat_rows", &c, &g);
    assert_eq!(c.data[..tokens.data.len()], tokens.data[..], "concat_rows keeps the first part first");
    for part in 0..2 {
        let (c, g) = both!(style, [&tokens], |be, t| be.split_rows(&t[0], &[11, 4]).map(|mut v| v.swap_remove(part)));
        assert_equal("split_rows", &c, &g);
        let want = if part == 0 { &tokens.data[..11 * 7] } else { &tokens.data[11 * 7..] };
        assert_eq!(c.data, want, "split_rows part {part}");
    }
}

#[test]
fn conv2d_both_paths() {
    // (ci, h, w, co, k, stride, pad, relu_input): 3×3 with padding, the stride-2 conv of DPT's
    // act_postprocess.3, 1×1 on the matmul path, 1×1 with input ReLU (implicit-GEMM path), and
    // more output channels than one tile.
    let cases = [
        (5, 11, 13, 7, 3, 1, 1, true),
        (6, 9, 10, 70, 3, 2, 1, false),
        (9, 7, 11, 67, 1, 1, 0, false),
        (9, 7, 11, 5, 1, 1, 0, true),
        (4, 5, 3, 3, 2, 1, 0, false),
    ];
    for (ci, h, w, co, k, stride, pad, relu_input) in cases {
        let x = random(&[ci, h, w], 18, -1.0, 1.0);
        let wt = random(&[co, ci, k, k], 19, -1.0, 1.0);
        let b = random(&[co], 20, -1.0, 1.0);
        let (ho, wo) = ((h + 2 * pad - k) / stride + 1, (w + 2 * pad - k) / stride + 1);
        let r = random(&[co, ho, wo], 21, -1.0, 1.0);
        // |relu(x)| ≤ |x|, so the bound from |w|·|x| + |b| + |r| covers both input modes.
        let bound = run_on!(&CpuBackend::new(), [&abs(&x), &abs(&wt), &abs(&b), &abs(&r)], |be, t| be.conv2d(&t[0], &t[1], Some(&t[2]), stride, pad, false, Some(&t[3])));
        let kk = ci * k * k + 2;
        for style in STYLES {
            let (c, g) = both!(style, [&x, &wt, &b, &r], |be, t| be.conv2d(&t[0], &t[1], Some(&t[2]), stride, pad, relu_input, Some(&t[3])));
            assert_close(&format!("conv2d ci{ci} {h}x{w} co{co} k{k} s{stride} p{pad} relu{relu_input} {style:?}"), &c, &g, dot_tol(kk, &bound, 0.0));
            let (c, g) = both!(style, [&x, &wt], |be, t| be.conv2d(&t[0], &t[1], None, stride, pad, relu_input, None));
            assert_close(&format!("conv2d no bias {style:?}"), &c, &g, dot_tol(kk, &bound, 0.0));
        }
    }
}

#[test]
fn conv_transpose2d_kernel_equals_stride() {
    for (ci, co, k, h, w) in [(7, 5, 4, 3, 5), (9, 6, 2, 5, 3)] {
        let x = random(&[ci, h, w], 22, -1.0, 1.0);
        let wt = random(&[ci, co, k, k], 23, -1.0, 1.0);
        let b = random(&[co], 24, -1.0, 1.0);
        let bound = run_on!(&CpuBackend::new(), [&abs(&x), &abs(&wt), &abs(&b)], |be, t| be.conv_transpose2d(&t[0], &t[1], Some(&t[2]), k));
        for style in STYLES {
            let (c, g) = both!(style, [&x, &wt, &b], |be, t| be.conv_transpose2d(&t[0], &t[1], Some(&t[2]), k));
            assert_close(&format!("conv_transpose2d ci{ci} co{co} k{k} {style:?}"), &c, &g, dot_tol(ci + 1, &bound, 0.0));
        }
    }
}

#[test]
fn upsample2x_align_corners() {
    for shape in [[3, 5, 7], [2, 1, 1], [1, 4, 1]] {
        let x = random(&shape, 25, -1.0, 1.0);
        for style in STYLES {
            let (c, g) = both!(style, [&x], |be, t| be.upsample2x(&t[0]));
            // Same f32 source coordinates and weights on both sides; the two nested lerps of
            // values ≤ 1 differ by at most a few roundings (fma contraction or not).
            assert_close(&format!("upsample2x {shape:?} {style:?}"), &c, &g, |_| 6.0 * U);
        }
    }
}

#[test]
fn bad_shapes_and_oversized_tensors_are_errors() {
    let g = gpu(KernelStyle::Register);
    let x = g.upload(random(&[4, 6], 26, -1.0, 1.0).view()).unwrap();
    let w = g.upload(random(&[5, 7], 27, -1.0, 1.0).view()).unwrap();
    let err = g.linear(&x, &w, None, Act::None, None).unwrap_err().to_string();
    assert!(err.contains("linear: input width 6"), "{err}");
    let bad = HostTensor { shape: vec![2, 3], data: vec![0.0; 5] };
    assert!(g.upload(bad.view()).is_err());
    // A 1×1 image padded so far that the output exceeds the adapter's largest storage binding.
    let img = g.upload(HostTensor { shape: vec![1, 1, 1], data: vec![1.0] }.view()).unwrap();
    let one = g.upload(HostTensor { shape: vec![1, 1, 1, 1], data: vec![1.0] }.view()).unwrap();
    let pad = ((g.max_tensor_len() as f64).sqrt() as usize) / 2 + 1;
    let err = g.conv2d(&img, &one, None, 1, pad, false, None).unwrap_err();
    assert!(matches!(err, d2viz::Error::Gpu(_)) && err.to_string().contains("largest storage binding"), "{err}");
    // The backend still works after refusing.
    let y = g.download(&g.relu(&x).unwrap()).unwrap();
    assert_eq!(y.shape, vec![4, 6]);
}

#[test]
fn gather_rows_is_exact_and_checks_its_rows() {
    // Rows out of order, repeated, the first and the last; 19 columns (no tile multiple).
    let x = random(&[53, 19], 7, -1.0, 1.0);
    let rows = [52, 0, 7, 7, 3, 51];
    let want = HostTensor { shape: vec![rows.len(), 19], data: rows.iter().flat_map(|&r| x.data[r * 19..(r + 1) * 19].iter().copied()).collect() };
    for style in STYLES {
        let (c, g) = both!(style, [&x], |be, t| be.gather_rows(&t[0], &rows));
        assert_equal(&format!("gather_rows {style:?}"), &want, &c);
        assert_equal(&format!("gather_rows {style:?}"), &want, &g);
        let (c, g) = both!(style, [&x], |be, t| be.gather_rows(&t[0], &[]));
        assert_eq!((c.shape, g.shape), (vec![0, 19], vec![0, 19]));
        let e = gpu(style).gather_rows(&gpu(style).upload(x.view()).unwrap(), &[3, 53]).err().expect("row 53 is out of range").to_string();
        assert!(e.contains("row 53 of a 53-row tensor"), "{e}");
    }
    let cpu = CpuBackend::new();
    let e = cpu.gather_rows(&cpu.upload(x.view()).unwrap(), &[53]).err().expect("row 53 is out of range").to_string();
    assert!(e.contains("row 53 of a 53-row tensor"), "{e}");
}
