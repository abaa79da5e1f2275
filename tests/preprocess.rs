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
        let bytes = std::fs::read(public(&format!("{fx}.safetensors"))).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        for (i, img) in images.iter().enumerate() {
            let case = format!("{fx} view{} ({img} at {size})", i + 1);
            let p = load_image(&public(&format!("images/{img}")), size).unwrap();

            let view = st.tensor(&format!("view{}.img", i + 1)).unwrap();
            assert_eq!(view.shape(), [1, 3, p.height, p.width], "{case}");
            let want: Vec<f32> =
                view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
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

            let ts = st.tensor(&format!("view{}.true_shape", i + 1)).unwrap();
            let ts: Vec<usize> =
                ts.data().chunks_exact(4).map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize).collect();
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
        let bytes = std::fs::read(extra.join(format!("fixture_{case}.safetensors"))).unwrap();
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let meta = header.metadata().as_ref().unwrap();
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
fn colour_jpeg_is_within_the_decoder_difference() {
    // zune-jpeg and libjpeg-turbo (Pillow) round chroma upsampling and colour conversion
    // differently; on this 4:2:0 file the decoded pixels differ by up to 4 levels, and resizing
    // can only average such differences. A wrong orientation, channel order or crop would differ
    // by far more (the file has saturated shapes and stripes).
    let p = load_image(&fixture("photo420.jpg"), 224).unwrap();
    let want = expected("photo420.jpg", 224);
    assert_eq!((p.width, p.height), (224, 224));
    let diffs: Vec<i32> = p.rgb.iter().zip(want.as_raw()).map(|(&a, &b)| (a as i32 - b as i32).abs()).collect();
    let max = *diffs.iter().max().unwrap();
    let mean = diffs.iter().sum::<i32>() as f64 / diffs.len() as f64;
    assert!(max <= 4 && mean < 0.5, "max {max}, mean {mean}");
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
