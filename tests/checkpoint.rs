//! Checkpoint loading: the public fixtures in both formats, the generated `.pth` variants in
//! `tests/fixtures/checkpoints/` (see its README), the Hugging Face cache lookup, and hostile
//! or broken files built here byte by byte.

use std::borrow::Cow;
use std::ffi::OsString;
use std::io::Write;
use std::path::{Path, PathBuf};

use d2viz::checkpoint::{self, Checkpoint, Format, HfCache, config_from_ctor, config_from_json};
use d2viz::config::{ConfMode, DepthMode, HeadType, ModelConfig};

// Counts each thread's heap (the fan-out test bounds what a hostile file makes the loader allocate).
#[global_allocator]
static ALLOC: d2viz::fuzz::CountingAlloc = d2viz::fuzz::CountingAlloc;

const PUBLIC: &str = "tests/fixtures/public";
const GENERATED: &str = "tests/fixtures/checkpoints";
/// The public fixtures' checkpoints (`.pth`), bundled once under `assets/`.
const MODEL_T: &str = "assets/checkpoints/dust3r-tiny-512dpt-RANDOM-WEIGHTS.pth";
const MODEL_L: &str = "assets/checkpoints/dust3r-tiny-224linear-RANDOM-WEIGHTS.pth";

/// A hub fixture folder (`public/hub_T`) as upstream wrote it, rebuilt from its recipe (the
/// rebuild is checked byte for byte against the recipe's length and CRC-32).
fn hub_dir(name: &str) -> String {
    let dir = Path::new("tests/fixtures").join(name);
    let cache = Path::new(env!("CARGO_TARGET_TMPDIR")).join("fixtures");
    d2viz::parity::hub_from_recipe(&dir, &cache).unwrap_or_else(|e| panic!("{name}: {e}")).to_string_lossy().into_owned()
}

fn open(path: &str) -> Checkpoint {
    match checkpoint::open(path) {
        Ok(c) => c,
        Err(e) => panic!("{path}: {e}"),
    }
}

/// The error of a load that must fail, checked to be one line.
fn error_of(r: d2viz::Result<Checkpoint>) -> String {
    match r {
        Ok(c) => panic!("loaded {} tensors, expected an error", c.tensors.len()),
        Err(e) => {
            let msg = e.to_string();
            assert!(!msg.contains('\n'), "multi-line error: {msg}");
            msg
        }
    }
}

fn values(c: &Checkpoint, key: &str) -> Vec<f32> {
    c.tensors.get(key).unwrap_or_else(|| panic!("no key {key}")).values().into_owned()
}

fn shape<'a>(c: &'a Checkpoint, key: &str) -> &'a [usize] {
    c.tensors.get(key).unwrap_or_else(|| panic!("no key {key}")).shape()
}

/// The ctor strings of the fixture README, written out field by field.
fn config_t() -> ModelConfig {
    ModelConfig {
        patch_size: 16,
        img_size: (512, 512),
        enc_embed_dim: 96,
        enc_depth: 3,
        enc_num_heads: 4,
        dec_embed_dim: 64,
        dec_depth: 4,
        dec_num_heads: 4,
        mlp_ratio: 4.0,
        norm_im2_in_dec: true,
        head_type: HeadType::Dpt,
        output_mode: "pts3d".into(),
        depth_mode: DepthMode::Exp { vmin: f64::NEG_INFINITY, vmax: f64::INFINITY },
        conf_mode: ConfMode::Exp { vmin: 1.0, vmax: f64::INFINITY },
        rope_base: 100.0,
        patch_embed_cls: "PatchEmbedDust3R".into(),
        landscape_only: false,
    }
}

fn config_l() -> ModelConfig {
    ModelConfig {
        img_size: (224, 224),
        enc_embed_dim: 64,
        enc_depth: 2,
        enc_num_heads: 4,
        dec_embed_dim: 48,
        dec_depth: 3,
        dec_num_heads: 4,
        head_type: HeadType::Linear,
        ..config_t()
    }
}

fn config_224_linear_large() -> ModelConfig {
    ModelConfig { img_size: (224, 224), head_type: HeadType::Linear, ..ModelConfig::dust3r_512_dpt() }
}

/// Every hub tensor is in the .pth with the same shape and bit-equal values; the .pth's only
/// extra keys are `extra`.
fn assert_same_tensors(pth: &Checkpoint, hub: &Checkpoint, extra: &[String]) {
    for (key, t) in hub.tensors.iter() {
        let p = pth.tensors.get(key).unwrap_or_else(|| panic!("{key} missing from the .pth"));
        assert_eq!(p.shape(), t.shape(), "{key}");
        let (a, b) = (p.values(), t.values());
        assert!(a.iter().zip(b.iter()).all(|(x, y)| x.to_bits() == y.to_bits()), "{key} differs");
        assert_eq!(a.len(), t.shape().iter().product::<usize>(), "{key}");
    }
    let only_pth: Vec<String> = pth.tensors.keys().filter(|k| !hub.tensors.contains(k)).map(String::from).collect();
    assert_eq!(only_pth, extra);
}

fn alias_keys() -> Vec<String> {
    let mut keys: Vec<String> = (1..=2)
        .flat_map(|h| (0..4).map(move |n| format!("downstream_head{h}.dpt.scratch.layer_rn.{n}.weight")))
        .collect();
    keys.sort();
    keys
}

#[test]
fn config_t_pth_and_hub_hold_the_same_tensors() {
    let pth = open(MODEL_T);
    let hub = open(&hub_dir("public/hub_T"));
    let file = open(&format!("{}/model.safetensors", hub_dir("public/hub_T")));
    assert_eq!((pth.format, hub.format, file.format), (Format::Pth, Format::Hub, Format::Hub));
    assert_eq!((pth.tensors.len(), hub.tensors.len(), file.tensors.len()), (373, 365, 365));
    assert_eq!(pth.config, config_t());
    assert_eq!(hub.config, config_t());
    assert_eq!(file.config, config_t());
    assert_same_tensors(&pth, &hub, &alias_keys());
    assert_same_tensors(&file, &hub, &[]);
    assert_eq!(shape(&pth, "patch_embed.proj.weight"), [96, 3, 16, 16]);
    assert_eq!(shape(&hub, "downstream_head1.dpt.act_postprocess.0.1.weight"), [16, 16, 4, 4]);
    assert!(pth.warnings.is_empty() && hub.warnings.is_empty(), "{:?} {:?}", pth.warnings, hub.warnings);
    assert_eq!(pth.source, Path::new(MODEL_T));
}

#[test]
fn config_l_pth_and_hub_hold_the_same_tensors() {
    let pth = open(MODEL_L);
    let hub = open(&hub_dir("public/hub_L"));
    assert_eq!((pth.tensors.len(), hub.tensors.len()), (181, 181));
    assert_eq!(pth.config, config_l());
    assert_eq!(hub.config, config_l());
    assert_same_tensors(&pth, &hub, &[]);
    assert_eq!(shape(&hub, "downstream_head2.proj.weight"), [1024, 48]);
}

/// Hub fixtures are rebuilt at test time from their `.pth`, byte for byte as upstream's
/// `save_pretrained` wrote them (the recipe keeps upstream's header, length and CRC-32); a
/// recipe that does not match its `.pth` is an error naming it, never a silently different file.
#[test]
fn hub_recipes_rebuild_upstreams_files_or_say_why_not() {
    let s = Scratch::new("recipe");
    let rebuilt = std::fs::read(format!("{}/model.safetensors", hub_dir("public/hub_L"))).unwrap();
    let recipe: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string("tests/fixtures/public/hub_L/model.safetensors.recipe.json").unwrap()).unwrap();
    assert_eq!(rebuilt.len() as u64, recipe["len"].as_u64().unwrap());
    assert_eq!(crc32fast::hash(&rebuilt) as u64, recipe["crc32"].as_u64().unwrap());

    // the same recipe pointing at another checkpoint (config T's): refused, with the reason
    let dir = s.path("hub_X");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy("tests/fixtures/public/hub_L/config.json", dir.join("config.json")).unwrap();
    let mut wrong = recipe.clone();
    wrong["from"] = std::fs::canonicalize(MODEL_T).unwrap().to_string_lossy().into_owned().into();
    std::fs::write(dir.join("model.safetensors.recipe.json"), wrong.to_string()).unwrap();
    let e = d2viz::parity::hub_from_recipe(&dir, &s.path("cache")).map(|_| ()).unwrap_err().to_string();
    assert!(e.contains("model.safetensors.recipe.json") && (e.contains("shape") || e.contains("is not in the .pth")), "{e}");
    // a recipe whose checksum is off: refused
    let mut off = recipe;
    off["crc32"] = (off["crc32"].as_u64().unwrap() ^ 1).into();
    off["from"] = std::fs::canonicalize(MODEL_L).unwrap().to_string_lossy().into_owned().into();
    std::fs::write(dir.join("model.safetensors.recipe.json"), off.to_string()).unwrap();
    let e = d2viz::parity::hub_from_recipe(&dir, &s.path("cache")).map(|_| ()).unwrap_err().to_string();
    assert!(e.contains("CRC-32"), "{e}");
}

/// The string upstream `load_model` evaluated for a fixture (its rewrite of the stored ctor).
fn loaded_ctor(fixture: &str) -> String {
    let packed = d2viz::parity::pack::Packed::open(Path::new(fixture)).unwrap();
    packed.meta.get("loaded_ctor").cloned().expect("loaded_ctor metadata")
}

#[test]
fn extra_fixtures_load_as_upstream_loaded_them() {
    for (case, keys) in [("mixodd", 445), ("upscale", 409), ("lin512", 169), ("exif224", 121), ("nodec2", 73)] {
        let c = open(&format!("tests/fixtures/extra/model_{case}.pth"));
        // our rewrite of the stored ctor gives what upstream's rewritten string gives
        let (upstream, _) = config_from_ctor(&loaded_ctor(&format!("tests/fixtures/extra/fixture_{case}.d2fx")))
            .unwrap_or_else(|e| panic!("{case}: {e}"));
        assert_eq!(c.config, upstream, "{case}");
        assert!(!c.config.landscape_only && c.config.patch_embed_cls == "PatchEmbedDust3R", "{case}");
        assert_eq!(c.tensors.len(), keys, "{case}");
        assert!(c.warnings.is_empty(), "{case}: {:?}", c.warnings);
        // the store holds the file's keys; the model fills in a missing second decoder
        assert_eq!(c.tensors.keys().any(|k| k.starts_with("dec_blocks2.")), case != "nodec2", "{case}");
    }
    let pth = open("tests/fixtures/extra/model_upscale.pth");
    let hub = open(&hub_dir("extra/hub_upscale"));
    assert_eq!(hub.tensors.len(), 401);
    assert_eq!(hub.config, pth.config);
    assert_same_tensors(&pth, &hub, &alias_keys());
}

#[test]
fn f32_tensors_are_borrowed_from_the_map_and_aliases_share_it() {
    let pth = open(MODEL_T);
    let hub = open(&hub_dir("public/hub_T"));
    for c in [&pth, &hub] {
        for (key, t) in c.tensors.iter() {
            assert!(t.is_mapped() && t.file_dtype() == "f32", "{key}");
            assert!(matches!(t.values(), Cow::Borrowed(_)), "{key} was copied");
        }
    }
    for h in 1..=2 {
        for n in 0..4 {
            let alias = pth.tensors.get(&format!("downstream_head{h}.dpt.scratch.layer_rn.{n}.weight")).unwrap();
            let named = pth.tensors.get(&format!("downstream_head{h}.dpt.scratch.layer{}_rn.weight", n + 1)).unwrap();
            assert_eq!(alias.shape(), named.shape());
            assert_eq!(alias.values().as_ptr(), named.values().as_ptr(), "head {h} layer_rn.{n}");
        }
    }
    // distinct tensors do not share
    let a = pth.tensors.get("downstream_head1.dpt.scratch.layer1_rn.weight").unwrap();
    let b = pth.tensors.get("downstream_head2.dpt.scratch.layer1_rn.weight").unwrap();
    assert_ne!(a.values().as_ptr(), b.values().as_ptr());
    let view = a.with_view(|v| (v.shape.to_vec(), v.data.len()));
    assert_eq!(view, (vec![32, 16, 3, 3], 32 * 16 * 9));
}

#[test]
fn released_512_ctor_gets_load_models_rewrites() {
    let c = open(&format!("{GENERATED}/ctor_manyar.pth"));
    assert_eq!(c.config, ModelConfig::dust3r_512_dpt());
    assert!(c.warnings.is_empty(), "{:?}", c.warnings);
    assert_eq!(values(&c, "a"), [0.0, 0.25, 0.5, 0.75, 1.0, 1.25]);
    assert_eq!(shape(&c, "a"), [2, 3]);
    assert_eq!(values(&c, "b"), [-1.0, -0.75, -0.5, -0.25]);
}

#[test]
fn landscape_only_true_with_spaces_becomes_false_and_freeze_is_accepted() {
    let c = open(&format!("{GENERATED}/ctor_landscape_true.pth"));
    let expected = ModelConfig { img_size: (512, 384), head_type: HeadType::Linear, ..ModelConfig::dust3r_512_dpt() };
    assert_eq!(c.config, expected);
    assert!(c.warnings.is_empty(), "{:?}", c.warnings);
}

#[test]
fn extra_top_level_entries_and_dict_args_are_fine() {
    let c = open(&format!("{GENERATED}/extra_entries.pth"));
    assert_eq!(c.config, config_224_linear_large());
    // only the state dict's tensors: the optimizer's are not loaded
    assert_eq!(c.tensors.keys().collect::<Vec<_>>(), ["a", "b"]);
    assert!(c.warnings.is_empty(), "{:?}", c.warnings);
}

#[test]
fn foreign_objects_in_args_become_placeholders_with_warnings() {
    let c = open(&format!("{GENERATED}/namespace_foreign.pth"));
    assert_eq!(c.config, config_224_linear_large());
    assert_eq!(c.tensors.len(), 2);
    let numpy = c.warnings.iter().find(|w| w.contains("numpy._core.multiarray.scalar")).expect("numpy warning");
    assert!(numpy.contains("`args.np_lr` and 1 more places"), "{numpy}");
    let path = c.warnings.iter().find(|w| w.contains("pathlib.PosixPath")).expect("pathlib warning");
    assert!(path.contains("`args.data_root` and 1 more places"), "{path}");
    assert_eq!(c.warnings.len(), 2, "{:?}", c.warnings);
}

#[test]
fn dtypes_parameters_views_and_strides() {
    let c = open(&format!("{GENERATED}/dtypes_views.pth"));
    let quarters = |n: usize| (0..n).map(|i| i as f32 / 4.0).collect::<Vec<f32>>();
    assert_eq!(values(&c, "param"), quarters(6)); // nn.Parameter: _rebuild_parameter
    assert_eq!(shape(&c, "param"), [2, 3]);
    for (key, dtype, n) in [("half", "f16", 6), ("bf16", "bf16", 4), ("f64", "f64", 4)] {
        let t = c.tensors.get(key).unwrap();
        assert_eq!((t.file_dtype(), t.values().into_owned()), (dtype, quarters(n)), "{key}");
        assert!(matches!(t.values(), Cow::Owned(_)), "{key} converts on access");
    }
    assert_eq!(shape(&c, "half"), [3, 2]);
    // `tail` is base[2:]: same storage, two elements in
    let base = c.tensors.get("base").unwrap();
    let tail = c.tensors.get("tail").unwrap();
    assert_eq!(tail.values().as_ptr(), base.values()[2..].as_ptr());
    assert_eq!(tail.values().into_owned(), quarters(8)[2..]);
    // a transposed view (strides (1, 3)) is gathered in row-major order
    let t = c.tensors.get("transposed").unwrap();
    assert_eq!(t.shape(), [3, 2]);
    assert!(!t.is_mapped());
    assert_eq!(t.values().into_owned(), [0.0, 0.75, 0.25, 1.0, 0.5, 1.25]);
    assert_eq!(shape(&c, "zero"), [0, 3]);
    assert!(values(&c, "zero").is_empty());
    assert_eq!((shape(&c, "scalar"), values(&c, "scalar")), (&[][..], vec![1.5]));
    assert!(!c.tensors.contains("count"));
    assert_eq!(c.warnings.len(), 1, "{:?}", c.warnings);
    assert!(c.warnings[0].contains("`count`") && c.warnings[0].contains("int64"), "{}", c.warnings[0]);
}

#[test]
fn legacy_buffer_and_protocol_4_files_load() {
    let legacy = open(&format!("{GENERATED}/legacy.pth"));
    assert_eq!(legacy.format, Format::Pth);
    assert_eq!(legacy.config, config_224_linear_large());
    assert_eq!(values(&legacy, "a"), [0.0, 0.25, 0.5, 0.75, 1.0, 1.25]);
    assert_eq!(values(&legacy, "half"), [0.0, 0.25, 0.5, 0.75]);
    assert_eq!(values(&legacy, "tail"), values(&legacy, "base")[2..]);
    assert_eq!(values(&legacy, "base").len(), 8);

    let buffer = open(&format!("{GENERATED}/buffer.pth"));
    assert_eq!(buffer.config, config_224_linear_large());
    assert_eq!(values(&buffer, "b"), [-1.0, -0.75, -0.5, -0.25]);

    let protocol4 = open(&format!("{GENERATED}/protocol4.pth"));
    assert_eq!(protocol4.config, config_224_linear_large());
    assert_eq!(values(&protocol4, "a"), [0.0, 0.25, 0.5, 0.75, 1.0, 1.25]);
}

#[test]
fn ctor_and_json_configs() {
    let (c, w) = config_from_ctor(
        "AsymmetricCroCo3DStereo(pos_embed='RoPE100', img_size=224, head_type=\"linear\", \
         depth_mode=('exp', float('-inf'), float('inf')), conf_mode=['sigmoid', 0, 5], patch_size=8, \
         mlp_ratio=2.5, norm_im2_in_dec=False, enc_embed_dim=64, enc_num_heads=2, dec_embed_dim=32, \
         dec_num_heads=2, mystery=(1,), mask_ratio=0.9)",
    )
    .unwrap();
    assert_eq!(c.img_size, (224, 224));
    assert_eq!(c.patch_size, 8);
    assert_eq!(c.depth_mode, DepthMode::Exp { vmin: f64::NEG_INFINITY, vmax: f64::INFINITY });
    assert_eq!(c.conf_mode, ConfMode::Sigmoid { vmin: 0.0, vmax: 5.0 });
    assert_eq!((c.mlp_ratio, c.norm_im2_in_dec), (2.5, false));
    // upstream CroCo defaults for what is absent
    assert_eq!((c.enc_depth, c.dec_depth), (12, 8));
    assert_eq!(w, ["model config: unknown argument `mystery=(1)` ignored"]);

    // positional arguments follow __init__'s order
    let (c, _) = config_from_ctor("AsymmetricCroCo3DStereo('pts3d', 'dpt', pos_embed='RoPE10')").unwrap();
    assert_eq!((c.head_type, c.rope_base), (HeadType::Dpt, 10.0));

    // JSON: bare Infinity, no load_model rewrites (hub defaults: landscape_only True)
    let (c, w) = config_from_json(
        r#"{"pos_embed": "RoPE100", "depth_mode": ["exp", -Infinity, Infinity], "conf_mode": ["exp", 1, Infinity],
            "patch_embed_cls": "ManyAR_PatchEmbed", "freeze": "encoder_and_decoder", "img_size": [512, 512]}"#,
    )
    .unwrap();
    assert_eq!((c.landscape_only, c.patch_embed_cls.as_str()), (true, "ManyAR_PatchEmbed"));
    assert!(w.is_empty());

    for (bad, says) in [
        ("Croco(pos_embed='RoPE100')", "unsupported model class `Croco`"),
        ("AsymmetricCroCo3DStereo(pos_embed='RoPE100', head_type='mlp')", "unsupported head_type 'mlp'"),
        ("AsymmetricCroCo3DStereo(head_type='dpt')", "pos_embed 'cosine'"),
        ("AsymmetricCroCo3DStereo(pos_embed='RoPE100', img_size=(500, 512))", "multiple of patch_size"),
        ("AsymmetricCroCo3DStereo(pos_embed='RoPE100', depth_mode=('exp', 0, inf))", "depth_mode bounds"),
        ("AsymmetricCroCo3DStereo(pos_embed='RoPE100', conf_mode=None)", "conf_mode=None"),
        ("AsymmetricCroCo3DStereo(pos_embed='RoPE100', enc_embed_dim=99999999)", "enc_embed_dim=99999999"),
        (
            "AsymmetricCroCo3DStereo(pos_embed='RoPE100', enc_embed_dim=100, enc_num_heads=3)",
            "multiple of enc_num_heads",
        ),
        ("AsymmetricCroCo3DStereo(pos_embed='RoPE100', x=1, x=2)", "repeated"),
        ("AsymmetricCroCo3DStereo(pos_embed='RoPE100'", "expected `,` or `)`"),
        ("AsymmetricCroCo3DStereo(img_size=99999999999999999999)", "too large integer"),
        (&format!("AsymmetricCroCo3DStereo(x={})", "[".repeat(100_000)), "nesting deeper"),
    ] {
        let e = config_from_ctor(bad).map(|_| ()).unwrap_err().to_string();
        assert!(e.starts_with("model config: ") && e.contains(says), "{bad}: {e}");
    }
    let e = config_from_json(r#"{"head_type": "dpt", "pos_embed": 100}"#).unwrap_err().to_string();
    assert!(e.contains("pos_embed=100 is not a string"), "{e}");
}

// ---------------------------------------------------------------------------------------------
// Files built here: a minimal pickle writer and torch-style zip archives.

#[derive(Default)]
struct Pickle(Vec<u8>);

impl Pickle {
    fn new() -> Self {
        Pickle(vec![0x80, 2])
    }
    fn op(&mut self, op: u8) -> &mut Self {
        self.0.push(op);
        self
    }
    fn str(&mut self, s: &str) -> &mut Self {
        self.0.push(b'X');
        self.0.extend((s.len() as u32).to_le_bytes());
        self.0.extend(s.as_bytes());
        self
    }
    fn int(&mut self, v: i32) -> &mut Self {
        self.0.push(b'J');
        self.0.extend(v.to_le_bytes());
        self
    }
    fn global(&mut self, module: &str, name: &str) -> &mut Self {
        self.0.push(b'c');
        self.0.extend(format!("{module}\n{name}\n").as_bytes());
        self
    }
    fn ints(&mut self, v: &[i32]) -> &mut Self {
        self.op(b'(');
        for &x in v {
            self.int(x);
        }
        self.op(b't')
    }
    /// `_rebuild_tensor_v2(('storage', torch.<class>, key, 'cpu', numel), offset, size, stride, False, OrderedDict())`
    fn tensor(&mut self, class: &str, key: &str, numel: i32, offset: i32, size: &[i32], stride: &[i32]) -> &mut Self {
        self.global("torch._utils", "_rebuild_tensor_v2").op(b'(');
        self.op(b'(').str("storage").global("torch", class).str(key).str("cpu").int(numel).op(b't').op(b'Q');
        self.int(offset).ints(size).ints(stride).op(0x89);
        self.global("collections", "OrderedDict").op(b')').op(b'R');
        self.op(b't').op(b'R')
    }
    /// `os.system(cmd)` as a pickle calls it
    fn call(&mut self, module: &str, name: &str, arg: &str) -> &mut Self {
        self.global(module, name).op(b'(').str(arg).op(b't').op(b'R')
    }
}

const CTOR_L: &str = "AsymmetricCroCo3DStereo(pos_embed='RoPE100', img_size=(224, 224), head_type='linear', \
    enc_embed_dim=64, enc_depth=2, enc_num_heads=4, dec_embed_dim=48, dec_depth=3, dec_num_heads=4)";

/// `{'args': Namespace(model=CTOR_L, <args>), 'model': {<model>}}`; `args` and `model` push
/// key/value pairs.
fn checkpoint_pickle(args: impl FnOnce(&mut Pickle), model: impl FnOnce(&mut Pickle)) -> Vec<u8> {
    let mut p = Pickle::new();
    p.op(b'}').op(b'(').str("args");
    p.global("argparse", "Namespace").op(b')').op(0x81).op(b'}').op(b'(').str("model").str(CTOR_L);
    args(&mut p);
    p.op(b'u').op(b'b');
    p.str("model").op(b'}').op(b'(');
    model(&mut p);
    p.op(b'u').op(b'u').op(b'.');
    p.0
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

struct Scratch(PathBuf);

impl Scratch {
    fn new(test: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("d2viz-ckpt-{}-{test}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Scratch(dir)
    }
    fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
    fn write(&self, name: &str, bytes: &[u8]) -> String {
        let p = self.path(name);
        std::fs::write(&p, bytes).unwrap();
        p.to_string_lossy().into_owned()
    }
    /// A torch-style archive: `archive/data.pkl`, `archive/data/<key>` (stored).
    fn pth(&self, name: &str, pickle: &[u8], storages: &[(&str, Vec<u8>)]) -> String {
        let mut zip = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
        let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
        zip.start_file("archive/data.pkl", opts).unwrap();
        zip.write_all(pickle).unwrap();
        for (key, bytes) in storages {
            zip.start_file(format!("archive/data/{key}"), opts).unwrap();
            zip.write_all(bytes).unwrap();
        }
        zip.start_file("archive/byteorder", opts).unwrap();
        zip.write_all(b"little").unwrap();
        let bytes = zip.finish().unwrap().into_inner();
        self.write(name, &bytes)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[test]
fn crafted_archive_loads_unaligned_data() {
    let s = Scratch::new("crafted");
    // entry names of growing length shift each storage's start by one more byte, so the four
    // copies sit at four different alignments inside the file
    let keys = ["0", "01", "012", "0123"];
    let pickle = checkpoint_pickle(
        |_| {},
        |m| {
            for key in keys {
                m.str(&format!("w{key}")).tensor("FloatStorage", key, 3, 1, &[2], &[1]);
            }
        },
    );
    let storages: Vec<(&str, Vec<u8>)> = keys.iter().map(|&k| (k, f32_bytes(&[1.0, 2.0, 3.0]))).collect();
    let c = open(&s.pth("ok.pth", &pickle, &storages));
    assert_eq!(c.config, config_l());
    let mut borrowed = 0;
    for key in keys {
        let t = c.tensors.get(&format!("w{key}")).unwrap();
        assert_eq!(t.values().into_owned(), [2.0, 3.0], "w{key}");
        borrowed += matches!(t.values(), Cow::Borrowed(_)) as usize;
    }
    // both paths ran: borrowed where aligned, converted where not
    assert!((1..keys.len()).contains(&borrowed), "{borrowed} of {} borrowed", keys.len());
    assert!(c.warnings.is_empty(), "{:?}", c.warnings);
}

#[test]
fn foreign_globals_are_never_called() {
    let s = Scratch::new("foreign");
    let marker = s.path("pwned");
    let cmd = format!("touch {}", marker.display());
    let w = f32_bytes(&[1.0, 2.0]);

    // in the training args: an inert placeholder and a warning
    let pickle = checkpoint_pickle(
        |a| {
            a.str("hook").call("os", "system", &cmd);
            a.str("more").call("subprocess", "Popen", &cmd);
        },
        |m| {
            m.str("w").tensor("FloatStorage", "0", 2, 0, &[2], &[1]);
        },
    );
    let c = open(&s.pth("args.pth", &pickle, &[("0", w.clone())]));
    assert_eq!(values(&c, "w"), [1.0, 2.0]);
    assert!(c.warnings.iter().any(|w| w.contains("`args.hook`") && w.contains("`os.system`")), "{:?}", c.warnings);
    assert!(c.warnings.iter().any(|w| w.contains("`args.more`") && w.contains("`subprocess.Popen`")));

    // where a tensor is expected: an error naming the key
    let pickle = checkpoint_pickle(
        |_| {},
        |m| {
            m.str("w").call("builtins", "eval", &format!("__import__('os').system('{cmd}')"));
        },
    );
    let e = error_of(checkpoint::open(&s.pth("model.pth", &pickle, &[])));
    assert!(e.contains("model.pth") && e.contains("key `w`") && e.contains("`builtins.eval`"), "{e}");

    // as the constructor string
    let mut p = Pickle::new();
    p.op(b'}').op(b'(').str("args").op(b'}').op(b'(').str("model").call("os", "system", &cmd).op(b'u');
    p.str("model").op(b'}').op(b'u').op(b'.');
    let e = error_of(checkpoint::open(&s.pth("ctor.pth", &p.0, &[])));
    assert!(e.contains("`args.model`") && e.contains("`os.system`"), "{e}");

    // the classic payload: the whole file is one call
    let mut p = Pickle::new();
    p.call("os", "system", &cmd).op(b'.');
    let e = error_of(checkpoint::open(&s.pth("top.pth", &p.0, &[])));
    assert!(e.contains("top-level object") && e.contains("`os.system`"), "{e}");

    assert!(!marker.exists(), "a pickle ran code");
}

#[test]
fn broken_files_give_one_line_errors() {
    let s = Scratch::new("broken");
    let real = std::fs::read(MODEL_L).unwrap();
    let cases: Vec<(String, &str)> = vec![
        (s.write("truncated.pth", &real[..real.len() / 2]), "not a readable zip archive"),
        (s.write("garbage.pth", &[0x13, 0x37, 0xde, 0xad, 0xbe, 0xef, 0, 1, 2, 3]), "not a checkpoint"),
        (s.write("empty.pth", &[]), "empty file"),
        (s.write("plain.pkl", &[0x80, 2, b'}', b'.']), "magic number"),
        (s.write("cut_legacy.pth", &std::fs::read(format!("{GENERATED}/legacy.pth")).unwrap()[..1200]), "legacy"),
        (s.write("bad.safetensors", b"\x10\x00\x00\x00\x00\x00\x00\x00{\"a\": 1}"), "config.json"),
    ];
    for (path, says) in cases {
        let e = error_of(checkpoint::open(&path));
        assert!(e.contains(&path) && e.contains(says), "{path}: {e}");
    }

    // a zip that is not a torch archive
    let mut zip = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    zip.start_file("notes/readme.txt", zip::write::SimpleFileOptions::default()).unwrap();
    zip.write_all(b"hello").unwrap();
    let path = s.write("nodata.pth", &zip.finish().unwrap().into_inner());
    assert!(error_of(checkpoint::open(&path)).contains("without a <folder>/data.pkl"));

    // a safetensors file beside a config.json, cut short
    let hub = std::fs::read(format!("{}/model.safetensors", hub_dir("public/hub_L"))).unwrap();
    std::fs::copy(format!("{PUBLIC}/hub_L/config.json"), s.path("config.json")).unwrap();
    let path = s.write("model.safetensors", &hub[..hub.len() - 100]);
    assert!(error_of(checkpoint::open(&path)).contains("not a valid safetensors file"));
    // and a folder with config.json but no weights
    std::fs::remove_file(s.path("model.safetensors")).unwrap();
    let e = error_of(checkpoint::open(&s.0.to_string_lossy()));
    assert!(e.contains("not a checkpoint folder"), "{e}");

    let e = error_of(checkpoint::open("no/such/dir/model.pth"));
    assert!(e.contains("no such file or folder"), "{e}");
}

#[test]
fn bad_storages_and_shapes_are_errors_naming_the_key() {
    let s = Scratch::new("storages");
    let one = |class: &str, numel: i32, offset: i32, size: &[i32], stride: &[i32]| {
        let (class, size, stride) = (class.to_string(), size.to_vec(), stride.to_vec());
        checkpoint_pickle(
            |_| {},
            move |m| {
                m.str("w").tensor(&class, "0", numel, offset, &size, &stride);
            },
        )
    };
    let four = f32_bytes(&[1.0, 2.0, 3.0, 4.0]);
    let big = i32::MAX;
    let cases = [
        ("past_entry", one("FloatStorage", 1000, 0, &[1000], &[1]), "declares 1000 elements"),
        ("past_storage", one("FloatStorage", 4, 2, &[3], &[1]), "runs past the 4 elements"),
        ("huge_shape", one("FloatStorage", 4, 0, &[big, big, big], &[1, 1, 1]), "overflows"),
        ("huge_span", one("FloatStorage", 4, 0, &[big, big], &[big, 1]), "runs past"),
        ("expand", one("FloatStorage", 4, 0, &[1_000_000, 4], &[0, 1]), "overlaps itself"),
        ("strange_dtype", one("QInt8Storage", 4, 0, &[4], &[1]), "unsupported storage type `torch.QInt8Storage`"),
        ("rank_mismatch", one("FloatStorage", 4, 0, &[2, 2], &[2]), "2 sizes but 1 strides"),
    ];
    for (name, pickle, says) in cases {
        let path = s.pth(&format!("{name}.pth"), &pickle, &[("0", four.clone())]);
        let e = error_of(checkpoint::open(&path));
        assert!(e.contains(&path) && e.contains("key `w`") && e.contains(says), "{name}: {e}");
    }
    let path = s.pth("missing.pth", &one("FloatStorage", 4, 0, &[4], &[1]), &[]);
    assert!(error_of(checkpoint::open(&path)).contains("storage `0` is missing"));
}

#[test]
fn hostile_pickles_are_bounded() {
    let s = Scratch::new("hostile");
    // a string claiming 4 GiB
    let mut p = Pickle::new();
    p.op(b'X').0.extend(u32::MAX.to_le_bytes());
    let e = error_of(checkpoint::open(&s.pth("long_string.pth", &p.0, &[])));
    assert!(e.contains("truncated pickle"), "{e}");

    // MARKs nested far deeper than any real file
    let mut p = Pickle::new();
    p.0.extend(std::iter::repeat_n(b'(', 100_000));
    let e = error_of(checkpoint::open(&s.pth("marks.pth", &p.0, &[])));
    assert!(e.contains("nesting deeper than"), "{e}");

    // 100k nested lists in the args (no MARK needed): loads, with a note
    let deep = checkpoint_pickle(
        |a| {
            a.str("deep");
            a.0.extend(std::iter::repeat_n(b']', 100_000));
            a.0.extend(std::iter::repeat_n(b'a', 99_999));
        },
        |_| {},
    );
    let c = open(&s.pth("deep.pth", &deep, &[]));
    assert!(c.warnings.iter().any(|w| w.contains("`args.deep") && w.contains("nested deeper")), "{:?}", c.warnings);

    // a list holding itself, and a memo "billion laughs": walked once per node
    let laughs = checkpoint_pickle(
        |a| {
            a.str("cycle").op(b']').op(b'q').op(0).op(b'h').op(0).op(b'a');
            // memo[i + 1] = (memo[i], memo[i]): 2^60 leaves if walked naively
            a.str("laughs").call("evil", "x", "lol").op(b'q').op(1).op(b'0');
            for i in 1..60u8 {
                a.op(b'h').op(i).op(b'h').op(i).op(0x86).op(b'q').op(i + 1).op(b'0');
            }
            a.op(b'h').op(60);
        },
        |_| {},
    );
    let c = open(&s.pth("laughs.pth", &laughs, &[]));
    assert!(c.warnings.iter().any(|w| w.contains("`evil.x`")), "{:?}", c.warnings);

    // unknown opcodes and stack underflows
    for (name, bytes) in
        [("opcode", vec![0x80, 2, 0xff]), ("underflow", vec![0x80, 2, b'a', b'.']), ("nostop", vec![0x80, 2, b'N'])]
    {
        let e = error_of(checkpoint::open(&s.pth(&format!("{name}.pth"), &bytes, &[])));
        assert!(e.contains("data.pkl: pickle byte"), "{name}: {e}");
    }
}

/// A pickle whose memo is reused far more often than a real one: `build` appends to a list
/// under `args.junk` (its items are walked for placeholders, not loaded); `model` holds `w`.
fn fan_out_pickle(build: impl FnOnce(&mut Pickle), model: impl FnOnce(&mut Pickle)) -> Vec<u8> {
    checkpoint_pickle(
        |a| {
            a.str("junk").op(b']').op(b'(');
            build(a);
            a.op(b'e');
        },
        model,
    )
}

/// `memo[0] = _rebuild_tensor_v2`, `memo[1] = (storage '0' of 4 floats, 0, size, stride, False, OrderedDict())`
/// with `size = stride = memo[2]`, a tuple of `rank` ones.
fn memoised_rebuild(p: &mut Pickle, rank: usize) {
    p.global("torch._utils", "_rebuild_tensor_v2").op(b'q').op(0).op(b'0');
    p.op(b'(').op(b'(').str("storage").global("torch", "FloatStorage").str("0").str("cpu").int(4).op(b't').op(b'Q');
    p.int(0).op(b'(');
    for _ in 0..rank {
        p.op(b'K').op(1);
    }
    p.op(b't').op(b'q').op(2).op(b'h').op(2).op(0x89);
    p.global("collections", "OrderedDict").op(b')').op(b'R');
    p.op(b't').op(b'q').op(1).op(b'0');
}

/// Issue 8 item 1: what the unpickler builds is bounded by the file's size however often a
/// memoised value is reused. Each file here asks for gigabytes through the memo; the heap
/// this thread uses while opening it must stay within 16× the file (plus 4 MiB), and an
/// allocation past 512 MiB aborts the test binary (as it did before the fix, within a second).
#[test]
fn memo_fan_out_is_bounded_by_the_file_size() {
    assert!(d2viz::fuzz::is_counting(), "the counting allocator is this binary's allocator");
    let s = Scratch::new("fanout");
    let w = f32_bytes(&[1.0, 2.0, 3.0, 4.0]);
    let small_w = |m: &mut Pickle| {
        m.str("w").tensor("FloatStorage", "0", 4, 0, &[4], &[1]);
    };
    let measured = |name: &str, pickle: Vec<u8>| {
        let path = s.pth(name, &pickle, &[("0", w.clone())]);
        let len = std::fs::metadata(&path).unwrap().len() as usize;
        let (result, peak) = d2viz::fuzz::measure(512 << 20, || checkpoint::open(&path));
        eprintln!("{name}: {len} bytes, heap peak {peak}");
        assert!(peak <= 16 * len + (4 << 20), "{name}: {peak} bytes of heap for a {len}-byte file");
        result
    };

    // The issue's file: one tensor rebuilt 10^6 times from one memoised 100 000-element size
    // tuple (1.6 MB built per 5-byte REDUCE). The rank is refused as the tensor is rebuilt.
    let pickle = fan_out_pickle(
        |a| {
            memoised_rebuild(a, 100_000);
            for _ in 0..1_000_000 {
                a.op(b'h').op(0).op(b'h').op(1).op(b'R');
            }
        },
        small_w,
    );
    let e = error_of(measured("rank.pth", pickle));
    assert!(e.contains("rank.pth") && e.contains("100000 dimensions (at most 64)"), "{e}");

    // The same with a rank the loader accepts: the dimensions it copies run out of budget.
    let pickle = fan_out_pickle(
        |a| {
            memoised_rebuild(a, 64);
            for _ in 0..1_000_000 {
                a.op(b'h').op(0).op(b'h').op(1).op(b'R');
            }
        },
        small_w,
    );
    let e = error_of(measured("budget.pth", pickle));
    assert!(e.contains("rebuilds more than") && e.contains("a memoised value used over and over"), "{e}");

    // A 1 MB storage key shared by 10^5 persistent ids, a 1 MB global name reduced 10^5
    // times, and 10^5 state-dict entries under one 1 MB key, all one strided tensor: shared,
    // not copied, so the file loads.
    let key = "k".repeat(1 << 20);
    let pickle = checkpoint_pickle(
        |a| {
            a.str("junk").op(b']').op(b'(');
            a.op(b'(').str("storage").global("torch", "FloatStorage").str(&key).str("cpu").int(4).op(b't').op(b'q').op(0).op(b'0');
            for _ in 0..100_000 {
                a.op(b'h').op(0).op(b'Q');
            }
            a.global("evil", &key).op(b'q').op(1).op(b'0').op(b')').op(b'q').op(2).op(b'0');
            for _ in 0..100_000 {
                a.op(b'h').op(1).op(b'h').op(2).op(b'R');
            }
            a.op(b'e');
        },
        |m| {
            m.str(&key).op(b'q').op(4).tensor("FloatStorage", "0", 4, 0, &[2, 2], &[1, 2]).op(b'q').op(3);
            for _ in 0..100_000 {
                m.op(b'h').op(4).op(b'h').op(3);
            }
            small_w(m);
        },
    );
    let c = measured("shared.pth", pickle);
    let c = c.unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(values(&c, "w"), [1.0, 2.0, 3.0, 4.0]);
    assert_eq!(values(&c, &key), [1.0, 3.0, 2.0, 4.0]);
    assert!(c.warnings.iter().any(|w| w.contains("`args.junk[100000]` and 99999 more places") && w.contains("`evil.kkk")), "{:?}", c.warnings);
    assert!(c.warnings.iter().all(|w| w.len() < 400), "{:?}", c.warnings.iter().map(String::len).collect::<Vec<_>>());
}

#[test]
fn missing_entries_are_named() {
    let s = Scratch::new("missing");
    let mut p = Pickle::new();
    p.op(b'}').op(b'(').str("model").op(b'}').str("epoch").int(3).op(b'u').op(b'.');
    let e = error_of(checkpoint::open(&s.pth("noargs.pth", &p.0, &[])));
    assert!(e.contains("no `args` entry") && e.contains("`model`, `epoch`"), "{e}");

    let mut p = Pickle::new();
    p.op(b'}').op(b'(').str("args").op(b'}').str("model").op(b'}').op(b'u').op(b'.');
    let e = error_of(checkpoint::open(&s.pth("noctor.pth", &p.0, &[])));
    assert!(e.contains("`args` has no `model`"), "{e}");

    let mut p = Pickle::new();
    p.op(b'}').op(b'(').str("args").op(b'}').op(b'(').str("model").str("Nope(").op(b'u');
    p.str("model").op(b'}').op(b'u').op(b'.');
    let e = error_of(checkpoint::open(&s.pth("badctor.pth", &p.0, &[])));
    assert!(e.starts_with("model config: `args.model` of ") && e.contains("badctor.pth"), "{e}");

    let pickle = checkpoint_pickle(
        |_| {},
        |m| {
            m.str("w").int(3);
        },
    );
    let e = error_of(checkpoint::open(&s.pth("notensor.pth", &pickle, &[])));
    assert!(e.contains("key `w`: an int where a tensor is expected"), "{e}");
}

fn fake_env(vars: &[(&str, &Path)]) -> impl Fn(&str) -> Option<OsString> {
    let vars: Vec<(String, OsString)> = vars.iter().map(|(k, v)| (k.to_string(), v.as_os_str().to_owned())).collect();
    move |name| vars.iter().find(|(k, _)| k == name).map(|(_, v)| v.clone())
}

#[test]
fn model_ids_resolve_in_the_hugging_face_cache() {
    let s = Scratch::new("hfcache");
    let (a, b, c) = (Path::new("/a"), Path::new("/b"), Path::new("/c"));
    let dir = |vars: &[(&str, &Path)]| HfCache::from_vars(fake_env(vars)).map(|c| c.dir);
    assert_eq!(dir(&[("HF_HUB_CACHE", a), ("HF_HOME", b), ("HOME", c)]), Some(a.to_path_buf()));
    assert_eq!(dir(&[("HF_HOME", b), ("HOME", c)]), Some(b.join("hub")));
    assert_eq!(dir(&[("HOME", c)]), Some(c.join(".cache/huggingface/hub")));
    assert_eq!(dir(&[]), None);

    // the layout huggingface_hub writes: blobs, symlinked from snapshots/<rev>, refs/main
    let hf_home = s.path("hf_home");
    let repo = hf_home.join("hub/models--naver--Tiny_L");
    let snapshot = repo.join("snapshots/0123abcd");
    std::fs::create_dir_all(&snapshot).unwrap();
    std::fs::create_dir_all(repo.join("blobs")).unwrap();
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs/main"), "0123abcd").unwrap();
    for (file, blob) in [("config.json", "c0ffee"), ("model.safetensors", "beef")] {
        std::fs::copy(format!("{}/{file}", hub_dir("public/hub_L")), repo.join("blobs").join(blob)).unwrap();
        link(&Path::new("../../blobs").join(blob), &snapshot.join(file));
    }
    let cache = HfCache::from_vars(fake_env(&[("HF_HOME", &hf_home)])).unwrap();
    let c = checkpoint::open_with("naver/Tiny_L", Some(&cache)).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((c.format, c.tensors.len()), (Format::Hub, 181));
    assert_eq!(c.config, config_l());
    assert_eq!(c.source, snapshot);

    // without refs/main, the only snapshot
    std::fs::remove_file(repo.join("refs/main")).unwrap();
    assert_eq!(checkpoint::open_with("naver/Tiny_L", Some(&cache)).map(|c| c.source).ok(), Some(snapshot));

    let e = error_of(checkpoint::open_with("naver/Absent", Some(&cache)));
    assert!(e.contains("models--naver--Absent") && e.contains("huggingface-cli download naver/Absent"), "{e}");
    assert!(e.contains("$HF_HOME/hub") && e.contains("downloading is off"), "{e}");
}

#[cfg(unix)]
fn link(target: &Path, at: &Path) {
    std::os::unix::fs::symlink(target, at).unwrap();
}

#[cfg(not(unix))]
fn link(target: &Path, at: &Path) {
    std::fs::copy(at.parent().unwrap().join(target), at).unwrap();
}

/// Every truncation and many single-byte corruptions of small real files: each open returns
/// (a checkpoint or an error) without panicking.
#[test]
fn corrupted_real_files_never_panic() {
    let s = Scratch::new("mutations");
    std::fs::copy(format!("{PUBLIC}/hub_L/config.json"), s.path("config.json")).unwrap();
    // a small safetensors file: header, f32, f16 and i64 data
    let f32s = f32_bytes(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    let f16s: Vec<u8> = [0.5f32, 1.5].iter().flat_map(|&x| half::f16::from_f32(x).to_le_bytes()).collect();
    let i64s = 7i64.to_le_bytes();
    let views = [
        ("a", safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![2, 3], &f32s).unwrap()),
        ("b", safetensors::tensor::TensorView::new(safetensors::Dtype::F16, vec![2], &f16s).unwrap()),
        ("c", safetensors::tensor::TensorView::new(safetensors::Dtype::I64, vec![1], &i64s).unwrap()),
    ];
    let small_safetensors = safetensors::serialize(views, None).unwrap();
    let mut opened = 0;
    // a cut zip has no end-of-central-directory record, so one cut covers them all; the
    // sequential formats fail differently at every cut
    for (name, real, cuts) in [
        ("buffer.pth", std::fs::read(format!("{GENERATED}/buffer.pth")).unwrap(), false),
        ("legacy.pth", std::fs::read(format!("{GENERATED}/legacy.pth")).unwrap(), true),
        ("small.safetensors", small_safetensors, true),
    ] {
        for at in 0..real.len() {
            let mut flipped = real.clone();
            flipped[at] ^= 0xa5;
            let mut variants = vec![flipped];
            if cuts || at == real.len() / 2 {
                variants.push(real[..at].to_vec());
            }
            for (i, bytes) in variants.iter().enumerate() {
                // fresh names: rewriting a file that was just mapped is slow on some filesystems
                let path = s.write(&format!("{at}.{i}.{name}"), bytes);
                opened += checkpoint::open(&path).is_ok() as usize;
            }
        }
    }
    // flips inside storage bytes or unused metadata still load: the loop reached real loads
    assert!(opened > 0);
}
