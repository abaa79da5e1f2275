//! From constructor arguments to a [`ModelConfig`]: the `.pth` constructor string (with
//! upstream `load_model`'s rewrites) or a hub `config.json`, both read with [`literal`].
//!
//! Defaults are upstream's: `AsymmetricCroCo3DStereo.__init__` (head_type 'linear', depth
//! ('exp', -inf, inf), conf ('exp', 1, inf), landscape_only True, PatchEmbedDust3R) and
//! `CroCoNet.__init__` (img_size 224, patch 16, encoder 768/12/12, decoder 512/8/16,
//! mlp_ratio 4, norm_im2_in_dec True, pos_embed 'cosine').

use std::collections::{BTreeMap, HashSet};

use super::literal::{self, Literal};
use crate::config::{ConfMode, DepthMode, HeadType, ModelConfig};
use crate::error::{Error, Result};

const CLASS: &str = "AsymmetricCroCo3DStereo";
/// `AsymmetricCroCo3DStereo.__init__`'s positional parameters, in order.
const POSITIONAL: [&str; 7] =
    ["output_mode", "head_type", "depth_mode", "conf_mode", "freeze", "landscape_only", "patch_embed_cls"];
/// Arguments that only matter for training.
const TRAINING_ONLY: [&str; 2] = ["freeze", "mask_ratio"];
/// Generous bounds that keep a hostile config from asking for absurd buffers.
const MAX_DIM: i64 = 1 << 16;
const MAX_DEPTH: i64 = 1 << 10;

/// The config of a `.pth` constructor string (`args.model`), after `load_model`'s rewrites:
/// `ManyAR_PatchEmbed` becomes `PatchEmbedDust3R` and `landscape_only` is always False.
/// Also returns one warning per ignored argument.
pub fn config_from_ctor(ctor: &str) -> Result<(ModelConfig, Vec<String>)> {
    let rewritten = ctor.replace("ManyAR_PatchEmbed", "PatchEmbedDust3R");
    let parsed = literal::parse(&rewritten).map_err(|e| Error::Config(format!("constructor string: {e}")))?;
    let Literal::Call { func, args, kwargs } = parsed else {
        return Err(Error::Config(format!("constructor string is not a call: {}", parsed.show())));
    };
    if func.rsplit('.').next() != Some(CLASS) {
        return Err(Error::Config(format!("unsupported model class `{func}` (d2viz builds {CLASS})")));
    }
    if args.len() > POSITIONAL.len() {
        return Err(Error::Config(format!("{CLASS} takes at most {} positional arguments", POSITIONAL.len())));
    }
    let mut all: Vec<(String, Literal)> = POSITIONAL.iter().map(|s| s.to_string()).zip(args).collect();
    let positional = all.len();
    for (k, v) in kwargs {
        if all[..positional].iter().any(|(n, _)| *n == k) {
            return Err(Error::Config(format!("argument `{k}` given twice")));
        }
        all.push((k, v));
    }
    let mut kw = Kwargs::new(all);
    match kw.take("landscape_only") {
        None | Some(Literal::Bool(_)) => {}
        Some(other) => {
            return Err(Error::Config(format!("landscape_only={} (load_model needs True or False)", other.show())));
        }
    }
    kw.items.insert("landscape_only".into(), Literal::Bool(false));
    build(kw)
}

/// The config of a hub `config.json` (the `__init__` kwargs, lenient about bare `Infinity`).
pub fn config_from_json(text: &str) -> Result<(ModelConfig, Vec<String>)> {
    let parsed = literal::parse(text).map_err(|e| Error::Config(format!("config.json: {e}")))?;
    let Literal::Dict(items) = parsed else {
        return Err(Error::Config("config.json is not a JSON object".into()));
    };
    let mut all = Vec::with_capacity(items.len());
    let mut seen = HashSet::new();
    for (k, v) in items {
        let Literal::Str(k) = k else {
            return Err(Error::Config(format!("config.json key {} is not a string", k.show())));
        };
        if !seen.insert(k.clone()) {
            return Err(Error::Config(format!("config.json key `{k}` repeated")));
        }
        all.push((k, v));
    }
    build(Kwargs::new(all))
}

struct Kwargs {
    items: BTreeMap<String, Literal>,
}

type Field<T> = std::result::Result<T, String>;

impl Kwargs {
    fn new(items: Vec<(String, Literal)>) -> Self {
        Self { items: items.into_iter().collect() }
    }

    fn take(&mut self, key: &str) -> Option<Literal> {
        self.items.remove(key)
    }

    fn str(&mut self, key: &str, default: &str) -> Field<String> {
        match self.take(key) {
            None => Ok(default.into()),
            Some(Literal::Str(s)) => Ok(s),
            Some(v) => Err(format!("{key}={} is not a string", v.show())),
        }
    }

    fn bool(&mut self, key: &str, default: bool) -> Field<bool> {
        match self.take(key) {
            None => Ok(default),
            Some(Literal::Bool(b)) => Ok(b),
            Some(v) => Err(format!("{key}={} is not a bool", v.show())),
        }
    }

    fn int(&mut self, key: &str, default: i64, max: i64) -> Field<usize> {
        let v = match self.take(key) {
            None => default,
            Some(Literal::Int(v)) => v,
            Some(v) => return Err(format!("{key}={} is not an integer", v.show())),
        };
        if !(1..=max).contains(&v) {
            return Err(format!("{key}={v} is out of range (1..={max})"));
        }
        Ok(v as usize)
    }

    fn mode(&mut self, key: &str, default: (&str, f64, f64)) -> Field<Option<(String, f64, f64)>> {
        match self.take(key) {
            None => Ok(Some((default.0.into(), default.1, default.2))),
            Some(Literal::None) => Ok(None),
            Some(Literal::Seq(items)) => match items.as_slice() {
                [Literal::Str(m), lo, hi] => match (lo.as_f64(), hi.as_f64()) {
                    (Some(lo), Some(hi)) => Ok(Some((m.clone(), lo, hi))),
                    _ => Err(format!("{key} bounds {} are not numbers", Literal::Seq(items.clone()).show())),
                },
                _ => Err(format!("{key}={} is not (mode, min, max)", Literal::Seq(items.clone()).show())),
            },
            Some(v) => Err(format!("{key}={} is not (mode, min, max)", v.show())),
        }
    }
}

fn build(kw: Kwargs) -> Result<(ModelConfig, Vec<String>)> {
    build_fields(kw).map_err(Error::Config)
}

fn build_fields(mut kw: Kwargs) -> Field<(ModelConfig, Vec<String>)> {
    let output_mode = kw.str("output_mode", "pts3d")?;
    if output_mode != "pts3d" {
        return Err(format!("output_mode '{output_mode}' is not supported (only 'pts3d', as upstream's head_factory)"));
    }
    let head_type = match kw.str("head_type", "linear")?.as_str() {
        "dpt" => HeadType::Dpt,
        "linear" => HeadType::Linear,
        other => return Err(format!("unsupported head_type '{other}' (expected 'dpt' or 'linear')")),
    };
    let depth_mode = match kw.mode("depth_mode", ("exp", f64::NEG_INFINITY, f64::INFINITY))? {
        None => return Err("depth_mode=None is not a depth mode".into()),
        Some((mode, vmin, vmax)) => {
            // upstream reg_dense_depth asserts unbounded depth
            if vmin != f64::NEG_INFINITY || vmax != f64::INFINITY {
                return Err(format!("depth_mode bounds ({vmin}, {vmax}) must be (-inf, inf), as upstream asserts"));
            }
            match mode.as_str() {
                "exp" => DepthMode::Exp { vmin, vmax },
                "linear" => DepthMode::Linear,
                "square" => DepthMode::Square,
                other => return Err(format!("unsupported depth_mode '{other}' (exp, linear or square)")),
            }
        }
    };
    let conf_mode = match kw.mode("conf_mode", ("exp", 1.0, f64::INFINITY))? {
        None => return Err("conf_mode=None (a head without confidence) is not supported".into()),
        Some((mode, vmin, vmax)) => match mode.as_str() {
            "exp" => ConfMode::Exp { vmin, vmax },
            "sigmoid" => ConfMode::Sigmoid { vmin, vmax },
            other => return Err(format!("unsupported conf_mode '{other}' (exp or sigmoid)")),
        },
    };
    let landscape_only = kw.bool("landscape_only", true)?;
    let patch_embed_cls = kw.str("patch_embed_cls", "PatchEmbedDust3R")?;
    if patch_embed_cls != "PatchEmbedDust3R" && patch_embed_cls != "ManyAR_PatchEmbed" {
        return Err(format!("unsupported patch_embed_cls '{patch_embed_cls}' (PatchEmbedDust3R or ManyAR_PatchEmbed)"));
    }

    let patch_size = kw.int("patch_size", 16, 1024)?;
    let img_size = match kw.take("img_size") {
        None => (224, 224),
        Some(Literal::Int(n)) => (n, n),
        Some(Literal::Seq(v)) => match v.as_slice() {
            [Literal::Int(h), Literal::Int(w)] => (*h, *w),
            _ => return Err(format!("img_size={} is not (height, width)", Literal::Seq(v.clone()).show())),
        },
        Some(v) => return Err(format!("img_size={} is not (height, width)", v.show())),
    };
    let img_size = match (usize::try_from(img_size.0), usize::try_from(img_size.1)) {
        (Ok(h), Ok(w)) if h > 0 && w > 0 && h <= MAX_DIM as usize && w <= MAX_DIM as usize => (h, w),
        _ => return Err(format!("img_size=({}, {}) is out of range", img_size.0, img_size.1)),
    };
    if img_size.0 % patch_size != 0 || img_size.1 % patch_size != 0 {
        return Err(format!("img_size={img_size:?} must be a multiple of patch_size={patch_size}"));
    }
    let enc_embed_dim = kw.int("enc_embed_dim", 768, MAX_DIM)?;
    let enc_depth = kw.int("enc_depth", 12, MAX_DEPTH)?;
    let enc_num_heads = kw.int("enc_num_heads", 12, MAX_DIM)?;
    let dec_embed_dim = kw.int("dec_embed_dim", 512, MAX_DIM)?;
    let dec_depth = kw.int("dec_depth", 8, MAX_DEPTH)?;
    let dec_num_heads = kw.int("dec_num_heads", 16, MAX_DIM)?;
    for (what, dim, heads) in [("enc", enc_embed_dim, enc_num_heads), ("dec", dec_embed_dim, dec_num_heads)] {
        if dim % heads != 0 {
            return Err(format!("{what}_embed_dim={dim} is not a multiple of {what}_num_heads={heads}"));
        }
    }
    let mlp_ratio = match kw.take("mlp_ratio") {
        None => 4.0,
        Some(v) => match v.as_f64() {
            Some(r) if r > 0.0 && r <= 64.0 => r,
            _ => return Err(format!("mlp_ratio={} is not a positive number up to 64", v.show())),
        },
    };
    let norm_im2_in_dec = kw.bool("norm_im2_in_dec", true)?;
    let pos_embed = kw.str("pos_embed", "cosine")?;
    let rope_base = match pos_embed.strip_prefix("RoPE").map(str::parse::<f32>) {
        Some(Ok(base)) if base.is_finite() && base > 0.0 => base,
        _ => return Err(format!("pos_embed '{pos_embed}' is not supported (only RoPE<base>, e.g. 'RoPE100')")),
    };
    if kw.take("norm_layer").is_some() {
        return Err("norm_layer is not supported (the network uses LayerNorm with eps 1e-6)".into());
    }
    for key in TRAINING_ONLY {
        kw.take(key);
    }
    let warnings =
        kw.items.iter().map(|(k, v)| format!("model config: unknown argument `{k}={}` ignored", v.show())).collect();

    let config = ModelConfig {
        patch_size,
        img_size,
        enc_embed_dim,
        enc_depth,
        enc_num_heads,
        dec_embed_dim,
        dec_depth,
        dec_num_heads,
        mlp_ratio,
        norm_im2_in_dec,
        head_type,
        output_mode,
        depth_mode,
        conf_mode,
        rope_base,
        patch_embed_cls,
        landscape_only,
    };
    Ok((config, warnings))
}
