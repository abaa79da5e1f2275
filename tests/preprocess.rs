//! Preprocessing equals upstream `load_images` (Pillow): exactly on the public fixtures' views and
//! on Pillow outputs for the cases they do not cover (see tests/fixtures/preprocess/README.md).

use std::path::{Path, PathBuf};

use d2viz::preprocess::{
    self, Preprocessed, apply_plan_u8, load_image, load_image_bytes, normalize_u8, plan, preprocess_rgb8,
};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/preprocess").join(name)
}

fn public(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/public").join(name)
}

/// The expected crop Pillow produced for `input` at `size`, RGB8.
fn expected(input: &str, size: usize) -> image::RgbImage {
    let name = format!("{}.s{size}.expected.png", input.replace('.', "_"));
    image::open(fixture(&name)).unwrap_or_else(|e| panic!("{name}: {e}")).to_rgb8()
}

/// Byte-exact comparison with a message that locates the first difference.
fn assert_exact(
    case: &str,
    got: &[u8],
    got_size: (usize, usize),
    want: &[u8],
    want_size: (usize, usize),
    channels: usize,
) {
    assert_eq!(got_size, want_size, "{case}: output size");
    let diffs: Vec<usize> = (0..want.len()).filter(|&i| got[i] != want[i]).collect();
    if let Some(&first) = diffs.first() {
        let px = first / channels;
        panic!(
            "{case}: {} of {} bytes differ; first at pixel ({}, {}): ours {} Pillow {}",
            diffs.len(),
            want.len(),
            px % want_size.0,
            px / want_size.0,
            got[first],
            want[first]
        );
    }
}

fn assert_matches_pillow(case: &str, got: &Preprocessed, want: &image::RgbImage) {
    let want_size = (want.width() as usize, want.height() as usize);
    assert_exact(case, &got.rgb, (got.width, got.height), want.as_raw(), want_size, 3);
}

#[test]
fn public_fixture_views_are_bit_exact() {
    let cases = [
        ("fixture_T_A", ["land_640x480.png", "land_517x389.png"], 512),
        ("fixture_T_P", ["port_480x640.png", "port_389x517.png"], 512),
        ("fixture_L_A", ["land_640x480.png", "land_517x389.png"], 224),
    ];
    for (fx, images, size) in cases {
        // the packed fixture stores the views losslessly (the packer checked every f32 bit)
        let packed = d2viz::parity::pack::Packed::open(&public(&format!("{fx}.d2fx"))).unwrap();
        let f32s = |k: &str| match &packed.tensors[k].values {
            d2viz::parity::pack::Values::F32(v) => v.clone(),
            d2viz::parity::pack::Values::I32(_) => panic!("{k} is an integer tensor"),
        };
        for (i, img) in images.iter().enumerate() {
            let case = format!("{fx} view{} ({img} at {size})", i + 1);
            let p = load_image(&public(&format!("images/{img}")), size).unwrap();

            let key = format!("view{}.img", i + 1);
            assert_eq!(packed.tensors[&key].shape, [1, 3, p.height, p.width], "{case}");
            let want = f32s(&key);
            // Undo the normalisation to compare u8 values first (clearer failures), then the f32 bits.
            let (w, h) = (p.width, p.height);
            let want_u8: Vec<u8> = (0..w * h * 3)
                .map(|i| {
                    let (c, px) = (i % 3, i / 3);
                    ((want[c * w * h + px] * 0.5 + 0.5) * 255.0).round() as u8
                })
                .collect();
            assert_exact(&case, &p.rgb, (w, h), &want_u8, (w, h), 3);
            let got = p.tensor();
            assert_eq!(got.shape, vec![1, 3, h, w]);
            assert!(got.data.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()), "{case}: tensor bits differ");

            let ts: Vec<usize> = match &packed.tensors[&format!("view{}.true_shape", i + 1)].values {
                d2viz::parity::pack::Values::I32(v) => v.iter().map(|&x| x as usize).collect(),
                d2viz::parity::pack::Values::F32(_) => panic!("true_shape is not an integer tensor"),
            };
            assert_eq!(ts, p.true_shape(), "{case}: true_shape");
        }
    }
}

#[test]
fn extra_fixture_crops_are_exact() {
    // Upscaled, square, mixed-orientation and EXIF-6 JPEG inputs; the stored PNGs are the exact u8
    // crops upstream produced (tests/fixtures/extra/README.md).
    let extra = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/extra");
    for case in ["mixodd", "upscale", "lin512", "exif224", "nodec2"] {
        let meta = d2viz::parity::pack::Packed::open(&extra.join(format!("fixture_{case}.d2fx"))).unwrap().meta;
        let size: usize = meta["size"].parse().unwrap();
        for view in ["1", "2"] {
            let input = &meta[&format!("image{view}")];
            let p = load_image(&extra.join("images").join(input), size).unwrap();
            let want = image::open(extra.join(&meta[&format!("view{view}_img_png")])).unwrap().to_rgb8();
            assert_matches_pillow(&format!("{case} view{view} ({input} at {size})"), &p, &want);
        }
    }
}

#[test]
fn resize_and_crop_rules_match_pillow() {
    for (input, size, resized) in [
        ("up_100x150.png", 512, (341, 512)),
        ("square_600x600.png", 512, (512, 512)),
        ("land_700x430.png", 512, (512, 315)),
        ("land_800x600.png", 224, (299, 224)),
        ("up_100x80.png", 224, (280, 224)),
        ("port_90x160.png", 224, (224, 398)),
        ("same_512x100.png", 512, (512, 100)),
        ("same_300x224.png", 224, (300, 224)),
        ("wide_2000x40.png", 224, (11200, 224)),
    ] {
        let case = format!("{input} at {size}");
        let p = load_image(&fixture(input), size).unwrap();
        assert_eq!(p.plan.resized, resized, "{case}");
        assert_matches_pillow(&case, &p, &expected(input, size));
    }
}

#[test]
fn pixel_formats_become_rgb8_as_pillow_converts_them() {
    for input in [
        "grey.png",
        "grey_alpha.png",
        "rgba.png",
        "palette.png",
        "palette_trns.png",
        "bilevel.png",
        "lossless.webp",
        "lossy.webp",
        "lzw.tif",
    ] {
        let p = load_image(&fixture(input), 224).unwrap();
        assert_matches_pillow(input, &p, &expected(input, 224));
    }
}

#[test]
fn sixteen_bit_images_are_scaled_not_clipped() {
    // Expected outputs use our documented `round(v * 255 / 65535)`, then Pillow's resize and crop.
    for input in ["grey16.png", "rgb16.png"] {
        let p = load_image(&fixture(input), 224).unwrap();
        assert_matches_pillow(input, &p, &expected(input, 224));
    }
}

#[test]
fn exif_orientation_is_applied_as_pillow_exif_transpose() {
    let mut inputs: Vec<String> = (2..=8).map(|o| format!("orient{o}.png")).collect();
    inputs.extend(
        ["orient3.jpg", "orient6.jpg", "orient8.jpg", "orient6.webp", "orient8.tif", "xmp_orient6.png"]
            .map(String::from),
    );
    for input in &inputs {
        let p = load_image(&fixture(input), 224).unwrap();
        // The inputs are 48×32 (JPEG 64×48); orientations 5 to 8 swap the sides.
        let rotated = ["5", "6", "7", "8"].iter().any(|o| input.contains(o));
        let (w, h) = p.original_size;
        assert_eq!(w < h, rotated, "{input}: oriented size {w}×{h}");
        assert_matches_pillow(input, &p, &expected(input, 224));
    }
}

#[test]
fn colour_jpeg_matches_pillow_exactly() {
    // libjpeg's IDCT, chroma upsampling and YCbCr conversion: Pillow decodes with libjpeg-turbo.
    let p = load_image(&fixture("photo420.jpg"), 224).unwrap();
    assert_matches_pillow("photo420.jpg", &p, &expected("photo420.jpg", 224));
}

/// FNV-1a over the RGB8 bytes: the JPEG cases below are compared by a hash of Pillow's crop
/// (computed by the fixture generator) to keep the fixtures small.
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

#[test]
fn jpeg_variants_and_the_sample_pair_match_pillow_exactly() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let fx = |n: &str| fixture(n);
    let leuven = |n: &str| root.join("assets/pairs/static_leuven").join(n);
    #[rustfmt::skip]
    let cases: [(PathBuf, usize, (usize, usize), u64); 20] = [
        (fx("jpeg420.jpg"), 224, (224, 224), 0x6e0484308aa03aad),
        (fx("jpeg420.jpg"), 512, (512, 336), 0x5f6093185a1470ea),
        (fx("jpeg420_odd.jpg"), 224, (224, 224), 0x3dfac9a9c4bf0ebc),
        (fx("jpeg420_odd.jpg"), 512, (512, 336), 0xc7e4b437e40c27d7),
        (fx("jpeg422.jpg"), 224, (224, 224), 0x785121e821c96e89),
        (fx("jpeg422.jpg"), 512, (512, 336), 0x27effba56a5586f0),
        (fx("jpeg444.jpg"), 224, (224, 224), 0xdb3a3e378e4a2d87),
        (fx("jpeg444.jpg"), 512, (512, 336), 0x2c4ab4e626cc90c3),
        (fx("jpeg_grey.jpg"), 224, (224, 224), 0x8c473844632506b7),
        (fx("jpeg_grey.jpg"), 512, (512, 336), 0x2a6174f2168b371a),
        (fx("jpeg_progressive.jpg"), 224, (224, 224), 0x6e0484308aa03aad),
        (fx("jpeg_progressive.jpg"), 512, (512, 336), 0x5f6093185a1470ea),
        (fx("jpeg420_orient6.jpg"), 224, (224, 224), 0x195a5e87969af29b),
        (fx("jpeg420_orient6.jpg"), 512, (336, 512), 0x6660d303cb892e9a),
        (fx("photo420.jpg"), 224, (224, 224), 0x75ace157530591dd),
        (fx("photo420.jpg"), 512, (512, 384), 0xca63967908e7f446),
        (leuven("a.jpg"), 512, (512, 384), 0x1847029b09bd601c),
        (leuven("a.jpg"), 224, (224, 224), 0x347e2df79662fe10),
        (leuven("b.jpg"), 512, (512, 384), 0x7018b0f068dea9cc),
        (leuven("b.jpg"), 224, (224, 224), 0xc09946507b77fdd0),
    ];
    for (path, size, wh, want) in cases {
        let case = format!("{} at {size}", path.display());
        let p = load_image(&path, size).unwrap_or_else(|e| panic!("{case}: {e}"));
        assert_eq!((p.width, p.height), wh, "{case}: output size");
        assert_eq!(fnv1a(&p.rgb), want, "{case}: pixels differ from Pillow's");
    }
}

#[test]
fn in_memory_entry_points_match_pillow() {
    let bytes = std::fs::read(fixture("land_700x430.png")).unwrap();
    let p = load_image_bytes(&bytes, "dropped.png", 512).unwrap();
    assert_matches_pillow("load_image_bytes", &p, &expected("land_700x430.png", 512));

    let rgb = image::open(fixture("up_100x150.png")).unwrap().to_rgb8();
    let p = preprocess_rgb8(rgb.as_raw(), 100, 150, 512).unwrap();
    assert_matches_pillow("preprocess_rgb8", &p, &expected("up_100x150.png", 512));
    assert!(preprocess_rgb8(rgb.as_raw(), 100, 149, 512).unwrap_err().to_string().contains("100×149"));
}

#[test]
fn a_plan_resizes_one_channel_maps_as_pillow() {
    let map = image::open(fixture("map_700x430.png")).unwrap().to_luma8();
    let plan = plan(700, 430, 512).unwrap();
    let got = apply_plan_u8(map.as_raw(), 1, &plan).unwrap();
    let want = image::open(fixture("map_700x430_png.s512.expected.png")).unwrap().to_luma8();
    assert_exact("map", &got, plan.output_size(), want.as_raw(), (want.width() as usize, want.height() as usize), 1);
    assert!(apply_plan_u8(map.as_raw(), 5, &plan).is_err());
}

#[test]
fn normalisation_is_upstreams_f32_arithmetic() {
    assert_eq!(normalize_u8(0), -1.0);
    assert_eq!(normalize_u8(255), 1.0);
    // (128/255 - 0.5) / 0.5 in f32, not 1/255 rounded once.
    assert_eq!(normalize_u8(128).to_bits(), ((128f32 / 255.0 - 0.5) / 0.5).to_bits());
}

/// A one-line error that names the input.
fn error_of(result: d2viz::Result<Preprocessed>, name: &str) -> String {
    let msg = result.expect_err("expected an error").to_string();
    assert!(msg.contains(name) && !msg.contains('\n'), "{msg}");
    msg
}

#[test]
fn bad_files_give_one_line_errors_naming_the_file() {
    let at = |name: &str| error_of(load_image(&fixture(name), 512), name);
    assert!(at("garbage.bin").contains("not an image"));
    assert!(at("truncated.png").contains("PNG"));
    assert!(at("truncated.jpg").contains("JPEG"));
    assert!(at("huge_100000x100000.png").contains("100000×100000 pixels"));
    assert!(at("zero_0x10.png").contains("PNG"));
    assert!(at("elongated_2000x30.png").contains("512×0"));
    assert!(at("missing.png").contains("No such file"));

    assert!(error_of(load_image_bytes(&[], "drop.png", 512), "drop.png").contains("empty"));
    assert!(error_of(load_image_bytes(b"GIF89a\x01\x00\x01\x00", "anim.gif", 512), "anim.gif").contains("GIF"));
    let size = load_image(&fixture("grey.png"), 500).unwrap_err().to_string();
    assert!(size.contains("size 500"), "{size}");
    assert!(preprocess::validate_size(224).is_ok() && preprocess::validate_size(384).is_ok());
}

#[test]
fn corrupt_jpegs_are_errors_or_images_never_panics() {
    // libjpeg reports fatal errors by unwinding out of C; every one must become our error.
    // Bytes are overwritten through the headers (quantisation and Huffman tables, frame and scan
    // headers) and the start of the scan, where corruption reaches the most decoder paths.
    let good = std::fs::read(fixture("jpeg420.jpg")).unwrap();
    let (mut errors, mut decoded) = (0, 0);
    for pos in (2..good.len().min(1200)).step_by(7) {
        for value in [0x00u8, 0xFF, 0x7F] {
            let mut bad = good.clone();
            bad[pos] = value;
            match load_image_bytes(&bad, "corrupt.jpg", 224) {
                Ok(p) => {
                    assert_eq!(p.rgb.len(), p.width * p.height * 3);
                    decoded += 1;
                }
                Err(e) => {
                    let msg = e.to_string();
                    assert!(msg.contains("corrupt.jpg") && !msg.contains('\n'), "{msg}");
                    errors += 1;
                }
            }
        }
    }
    // Both outcomes occur: some corruptions are fatal, others only damage pixels.
    assert!(errors > 0 && decoded > 0, "{errors} errors, {decoded} decoded");
}
