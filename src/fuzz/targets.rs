//! The fuzz targets: each reader with its seeds, dictionary and heap bound.
//!
//! Seeds are the repository's small fixtures (the hand-made `.pth` variants, the small test
//! images, the hub `config.json` files) plus small files our own writers produce at start-up
//! (safetensors weights, prediction files, Sintel maps, ground truth), so no seed is stored
//! twice. Heap bounds are per input byte plus a constant: the readers copy at most a few times
//! what they read (the unpickler at most one node per opcode byte), except image decoding,
//! whose pixels come from a compressed stream (see [`image_target`]).

use std::collections::HashMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use super::Target;
use crate::checkpoint::in_memory;
use crate::prediction::{AttnRows, Direction, Prediction, SafetensorsFile, ViewInput};
use crate::tensor::HostTensor;

const MIB: usize = 1 << 20;

/// Every target, seeded from the repository at `root`.
pub fn targets(root: &Path) -> Vec<Target> {
    vec![pth_target(root), pickle_target(root), hub_target(root), image_target(root), prediction_target(), sintel_target()]
}

fn read_dir_files(dir: &Path, ext: &[&str], max_len: usize) -> Vec<Vec<u8>> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    paths.sort();
    paths
        .into_iter()
        .filter(|p| p.extension().is_some_and(|x| ext.iter().any(|e| x == *e)))
        .filter_map(|p| std::fs::read(p).ok())
        .filter(|b| b.len() <= max_len)
        .collect()
}

fn tokens(list: &[&[u8]]) -> Vec<Vec<u8>> {
    list.iter().map(|t| t.to_vec()).collect()
}

const PICKLE_TOKENS: &[&[u8]] = &[
    b"\x80\x02",
    b"(",
    b"t",
    b"R",
    b"Q",
    b"q\x00",
    b"h\x00",
    b"h\x01",
    b"}",
    b"]",
    b")",
    b"u",
    b"e",
    b"b",
    b"\x81",
    b"\x93",
    b"\x94",
    b"\x95",
    b"K\x00",
    b"J\xff\xff\xff\x7f",
    b"\x8a\x08",
    b"X\x00\x00\x01\x00",
    b"ctorch._utils\n_rebuild_tensor_v2\n",
    b"ctorch\nFloatStorage\n",
    b"ctorch\nHalfStorage\n",
    b"cargparse\nNamespace\n",
    b"ccollections\nOrderedDict\n",
    b"X\x07\x00\x00\x00storage",
    b"X\x05\x00\x00\x00model",
    b"X\x04\x00\x00\x00args",
];

// --- .pth: the whole file (zip container or legacy stream) -----------------------------------

fn pth_target(root: &Path) -> Target {
    let mut seeds = read_dir_files(&root.join("tests/fixtures/checkpoints"), &["pth"], 16 << 10);
    seeds.sort_by_key(Vec::len);
    Target {
        name: "pth",
        seeds,
        dict: tokens(PICKLE_TOKENS).into_iter().chain(tokens(&[b"PK\x03\x04", b"PK\x01\x02", b"PK\x05\x06", b"data.pkl", b"byteorder"])).collect(),
        max_len: 64 << 10,
        // the unpickler's nodes (≤ one per opcode byte, 32 bytes each, plus stack and memo),
        // strided copies ≤ 4× the file
        per_byte: 96,
        base: 4 * MIB,
        run: |b| in_memory::pth("fuzz.pth", b).map(drop).map_err(|e| e.to_string()),
    }
}

// --- the pickle inside a well-formed torch archive -------------------------------------------

/// Each seed archive's storages, by seed index: the input is one index byte and a pickle.
static STORAGES: OnceLock<Vec<Vec<(String, Vec<u8>)>>> = OnceLock::new();

fn unzip(bytes: &[u8]) -> Option<(Vec<u8>, Vec<(String, Vec<u8>)>)> {
    let mut zip = zip::ZipArchive::new(std::io::Cursor::new(bytes)).ok()?;
    let mut pickle = None;
    let mut storages = Vec::new();
    for i in 0..zip.len() {
        let mut f = zip.by_index(i).ok()?;
        let name = String::from_utf8_lossy(f.name_raw()).into_owned();
        let mut data = Vec::new();
        f.read_to_end(&mut data).ok()?;
        if name.ends_with("/data.pkl") {
            pickle = Some(data);
        } else if let Some((_, key)) = name.split_once("/data/") {
            storages.push((key.to_string(), data));
        }
    }
    Some((pickle?, storages))
}

/// A torch archive holding `pickle` and `storages` (stored, as torch.save writes them).
pub fn torch_zip(pickle: &[u8], storages: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut zip = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let mut put = |name: &str, data: &[u8]| zip.start_file(name, opts).and_then(|_| Ok(zip.write_all(data)?));
    let mut ok = put("archive/data.pkl", pickle).is_ok();
    for (key, data) in storages {
        ok &= put(&format!("archive/data/{key}"), data).is_ok();
    }
    ok &= put("archive/byteorder", b"little").is_ok();
    match (ok, zip.finish()) {
        (true, Ok(c)) => c.into_inner(),
        _ => Vec::new(),
    }
}

fn pickle_target(root: &Path) -> Target {
    let archives = read_dir_files(&root.join("tests/fixtures/checkpoints"), &["pth"], 16 << 10);
    let (mut seeds, mut storages) = (Vec::new(), Vec::new());
    for (pickle, st) in archives.iter().filter_map(|a| unzip(a)) {
        let mut seed = vec![storages.len() as u8];
        seed.extend(pickle);
        seeds.push(seed);
        storages.push(st);
    }
    let _ = STORAGES.set(storages);
    Target {
        name: "pickle",
        seeds,
        dict: tokens(PICKLE_TOKENS),
        max_len: 32 << 10,
        per_byte: 96,
        base: 4 * MIB,
        run: |b| {
            let Some((&which, pickle)) = b.split_first() else { return Err("empty".into()) };
            let all = STORAGES.get().map(Vec::as_slice).unwrap_or_default();
            let storages = all.get(usize::from(which) % all.len().max(1)).map(Vec::as_slice).unwrap_or_default();
            let archive = torch_zip(pickle, storages);
            in_memory::pth("fuzz.pth", &archive).map(drop).map_err(|e| e.to_string())
        },
    }
}

// --- hub: config.json + model.safetensors -----------------------------------------------------

/// A small safetensors file with every float dtype, an integer buffer and a strided name set.
fn small_weights() -> Vec<u8> {
    use safetensors::tensor::{Dtype, TensorView};
    let f32s: Vec<u8> = (0..12).flat_map(|i| (i as f32 * 0.25).to_le_bytes()).collect();
    let f16s: Vec<u8> = (0..6).flat_map(|i| half::f16::from_f32(i as f32).to_le_bytes()).collect();
    let bf16s: Vec<u8> = (0..4).flat_map(|i| half::bf16::from_f32(i as f32).to_le_bytes()).collect();
    let f64s: Vec<u8> = (0..3).flat_map(|i| (i as f64).to_le_bytes()).collect();
    let i64s: Vec<u8> = 7i64.to_le_bytes().to_vec();
    let views = [
        ("enc_norm.weight", Dtype::F32, vec![3, 4], &f32s),
        ("dec_norm.bias", Dtype::F16, vec![2, 3], &f16s),
        ("mask_token", Dtype::BF16, vec![1, 1, 4], &bf16s),
        ("downstream_head1.proj.bias", Dtype::F64, vec![3], &f64s),
        ("num_batches_tracked", Dtype::I64, vec![], &i64s),
    ];
    let views: Vec<(&str, TensorView<'_>)> =
        views.iter().filter_map(|(k, d, s, b)| TensorView::new(*d, s.clone(), b).ok().map(|v| (*k, v))).collect();
    let meta = HashMap::from([("format".to_string(), "pt".to_string())]);
    safetensors::serialize(views, Some(meta)).unwrap_or_default()
}

fn hub_target(root: &Path) -> Target {
    let configs: Vec<Vec<u8>> = ["tests/fixtures/public/hub_L", "tests/fixtures/public/hub_T", "tests/fixtures/extra/hub_upscale"]
        .iter()
        .filter_map(|d| std::fs::read(root.join(d).join("config.json")).ok())
        .collect();
    let weights = small_weights();
    let seeds = configs
        .iter()
        .map(|c| {
            let mut seed = (c.len() as u16).to_le_bytes().to_vec();
            seed.extend(c);
            seed.extend(&weights);
            seed
        })
        .collect();
    Target {
        name: "hub",
        seeds,
        dict: tokens(&[
            b"\"dtype\":\"F16\"",
            b"\"dtype\":\"BF16\"",
            b"\"dtype\":\"F64\"",
            b"\"shape\":[",
            b"\"data_offsets\":[",
            b"\"__metadata__\"",
            b"Infinity",
            b"-Infinity",
            b"NaN",
            b"\"head_type\": \"dpt\"",
            b"\"img_size\": [512, 512]",
            b"\"depth_mode\": [\"exp\", -Infinity, Infinity]",
            b"18446744073709551615",
        ]),
        max_len: 16 << 10,
        // the config text, the safetensors header parse, f16/bf16/f64 values widened to f32
        per_byte: 16,
        base: 2 * MIB,
        run: |b| {
            let Some(len) = b.get(..2).map(|l| usize::from(u16::from_le_bytes([l[0], l[1]]))) else {
                return Err("short".into());
            };
            let config = String::from_utf8_lossy(b.get(2..2 + len).unwrap_or_default());
            let weights = b.get(2 + len..).unwrap_or_default();
            let ckpt = in_memory::hub("fuzz", &config, weights).map_err(|e| e.to_string())?;
            for (_, t) in ckpt.tensors.iter() {
                std::hint::black_box(t.values());
            }
            Ok(())
        },
    }
}

// --- images through preprocessing ------------------------------------------------------------

/// Images decode from compressed streams, so a short file may stand for many pixels: the
/// decoder refuses a header that promises more than `MAX_EXPANSION` decoded bytes per file byte
/// (plus `EXPANSION_SLACK`), and decoding plus preprocessing hold at most a few copies of that.
fn image_target(root: &Path) -> Target {
    let mut seeds = read_dir_files(&root.join("tests/fixtures/preprocess"), &["png", "jpg", "webp", "tif", "bin"], 3 << 10);
    // a small TIFF and BMP-free set: the image crate's own encoders
    let rgb: Vec<u8> = (0..8 * 6 * 3).map(|i| (i * 37 % 256) as u8).collect();
    let mut tiff = std::io::Cursor::new(Vec::new());
    if image::write_buffer_with_format(&mut tiff, &rgb, 8, 6, image::ExtendedColorType::Rgb8, image::ImageFormat::Tiff).is_ok() {
        seeds.push(tiff.into_inner());
    }
    Target {
        name: "image",
        seeds,
        dict: tokens(&[b"IHDR", b"IDAT", b"IEND", b"PLTE", b"tRNS", b"eXIf", b"\xff\xd8\xff\xe1", b"Exif\0\0", b"\xff\xc0", b"\xff\xc2", b"\xff\xda", b"RIFF", b"WEBPVP8L", b"VP8X", b"II*\0", b"MM\0*"]),
        max_len: 8 << 10,
        per_byte: 8 * crate::preprocess::MAX_EXPANSION as usize,
        base: 8 * crate::preprocess::EXPANSION_SLACK as usize,
        run: |b| crate::preprocess::load_image_bytes(b, "fuzz.img", 224).map(drop).map_err(|e| e.to_string()),
    }
}

// --- prediction files --------------------------------------------------------------------------

fn ramp(shape: Vec<usize>, scale: f32) -> HostTensor {
    let n = shape.iter().product::<usize>();
    HostTensor { shape, data: (0..n).map(|i| (i % 97) as f32 * scale).collect() }
}

/// A 32×48 and a 48×32 view (6 tokens each) with every optional part.
fn small_prediction() -> Prediction {
    let (h1, w1, h2, w2) = (32, 48, 48, 32);
    let rows = |q: usize| AttnRows { rows: ramp(vec![2, 2, q, 6], 1.0 / 97.0), query_idx: (0..q).collect() };
    Prediction {
        view1: ViewInput { img: ramp(vec![1, 3, h1, w1], 0.01) },
        view2: ViewInput { img: ramp(vec![1, 3, h2, w2], 0.01) },
        pts3d1: ramp(vec![1, h1, w1, 3], 0.1),
        conf1: ramp(vec![1, h1, w1], 0.1),
        pts3d2: ramp(vec![1, h2, w2, 3], 0.1),
        conf2: ramp(vec![1, h2, w2], 0.1),
        dyn_logit1: Some(ramp(vec![1, h1, w1], 0.1)),
        dyn_logit2: None,
        attention: None,
        attn_rows: HashMap::from([(Direction::OneToTwo, rows(3)), (Direction::TwoToOne, rows(6))]),
    }
}

fn prediction_target() -> Target {
    let p = small_prediction();
    let mut seeds = Vec::new();
    if let Ok(b) = p.to_bytes(Some(&[0, 1, 2]), Some(&[0, 1, 2, 3, 4, 5])) {
        seeds.push(b);
    }
    let bare = Prediction { dyn_logit1: None, attn_rows: HashMap::new(), ..p };
    if let Ok(b) = bare.to_bytes(None, None) {
        seeds.push(b);
    }
    Target {
        name: "prediction",
        seeds,
        dict: tokens(&[
            b"\"dtype\":\"I64\"",
            b"\"dtype\":\"F16\"",
            b"\"dtype\":\"U8\"",
            b"\"shape\":[1,2]",
            b"\"shape\":[",
            b"attn.1to2.rows",
            b"attn.2to1.query_idx",
            b"view1.true_shape",
            b"pred2.dyn_logit",
            b"\"data_offsets\":[",
        ]),
        max_len: 160 << 10,
        // the file read whole, its f32 tensors (f16 widened: 2×), the analysis maps
        per_byte: 12,
        base: MIB,
        run: |b| {
            let file = SafetensorsFile::from_bytes(Path::new("fuzz.safetensors"), b.to_vec()).map_err(|e| e.to_string())?;
            let (pred, _warnings) = Prediction::from_file(&file).map_err(|e| e.to_string())?;
            // what the views and the analysis read first: the images, every attention row,
            // the maps of the dynamic analysis
            std::hint::black_box((pred.view1.rgb8(), pred.view2.rgb8()));
            for r in pred.attn_rows.values() {
                let [l, h, q, n] = r.rows.shape[..] else { return Err("rows rank".into()) };
                for (qi, _) in r.query_idx.iter().enumerate().take(q) {
                    let at = ((l - 1) * h + (h - 1)) * q + qi;
                    std::hint::black_box(&r.rows.data[at * n..(at + 1) * n]);
                }
            }
            crate::dynamic::analysis::PairPoints::from_prediction(&pred).map(drop).map_err(|e| e.to_string())
        },
    }
}

// --- Sintel .dpt / .flo / .cam and the ground-truth layout -------------------------------------

fn sintel_target() -> Target {
    use crate::dynamic::formats;
    let dir = std::env::temp_dir().join(format!("d2viz-fuzz-seeds-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    let pair = crate::dynamic::synthetic::generate(&crate::dynamic::synthetic::SceneParams {
        width: 12,
        height: 8,
        focal: 11.0,
        ..Default::default()
    });
    let cam = formats::SintelCamera {
        intrinsics: nalgebra::Matrix3::new(11.0, 0.0, 6.0, 0.0, 11.0, 4.0, 0.0, 0.0, 1.0),
        world_to_cam: pair.gt.world_to_cam2,
    };
    let mut seeds = Vec::new();
    let mut add = |tag: u8, name: &str, write: &dyn Fn(&Path) -> crate::Result<()>| {
        let path = dir.join(name);
        if write(&path).is_ok()
            && let Ok(mut b) = std::fs::read(&path)
        {
            b.insert(0, tag);
            seeds.push(b);
        }
    };
    add(0, "a.dpt", &|p| formats::write_dpt(p, &pair.gt.depth1));
    add(1, "a.flo", &|p| formats::write_flo(p, &pair.gt.flow12));
    add(2, "a.cam", &|p| formats::write_cam(p, &cam));
    add(3, "gt.safetensors", &|p| formats::write_gt(p, &pair.gt_file(), true));
    let _ = std::fs::remove_dir_all(&dir);
    Target {
        name: "sintel",
        seeds,
        dict: tokens(&[b"\x00\x50\x45\x48", b"\"dtype\":\"F16\"", b"\"shape\":[", b"gt.flow21", b"gt.dyn1", b"\xff\xff\xff\x7f"]),
        max_len: 16 << 10,
        per_byte: 16,
        base: MIB,
        run: |b| {
            let Some((&tag, rest)) = b.split_first() else { return Err("empty".into()) };
            let err = |e: crate::Error| e.to_string();
            match tag % 4 {
                0 => formats::parse_dpt(Path::new("fuzz.dpt"), rest).map(drop).map_err(err),
                1 => formats::parse_flo(Path::new("fuzz.flo"), rest).map(drop).map_err(err),
                2 => formats::parse_cam(Path::new("fuzz.cam"), rest).map(drop).map_err(err),
                _ => formats::parse_gt(Path::new("fuzz.safetensors"), rest.to_vec()).map(drop).map_err(err),
            }
        },
    }
}
