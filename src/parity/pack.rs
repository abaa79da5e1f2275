//! The packed fixture format (`.d2fx`): the upstream parity tensors stored at the precision the
//! parity checks need, in a third to a half of their f32 size.
//!
//! How it works: every tensor becomes a sequence of integers `q`, then residuals against a
//! predictor (the previous value along one or two strides, chosen per tensor for the smallest
//! result), zig-zag coded, split into byte planes and deflated. What `q` stands for:
//!
//! * `int`: the value itself (integer tensors: lossless);
//! * `u8norm`: an input image, `(q/255 - 0.5)/0.5` in f32 exactly as upstream's `ToTensor` +
//!   `Normalize` compute it (lossless: packing refuses an image that is not such a value);
//! * `f32bits`: the f32 bit pattern (lossless, for tensors without a tolerance);
//! * `logq`: `q = round(S · sign(v) · ln(1 + rtol·|v|/atol) / rtol)`. The step in `v` is then
//!   `(atol + rtol·|v|)/S`: each value is stored to within 1/(2S) of its own parity tolerance
//!   `atol + rtol·|ref|`, whatever its magnitude. With `S = 16` that is 1/32 of the tolerance
//!   (`rho`, measured per tensor at packing and stored); the parity check then allows
//!   `(1 - 2·rho)` of the tolerance against the stored value, so it never accepts more than the
//!   README's tolerance against the exact upstream value.
//!
//! Container: a safetensors file; each tensor is a `U8` blob of its compressed bytes, and the
//! metadata holds, per tensor, `codec.<name>` = JSON `{dtype, shape, kind, atol, rtol, steps,
//! rho, pred, width}`, and the original file's metadata under `meta.<key>`.

use std::collections::{BTreeMap, HashMap};
use std::io::{Read, Write};
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::preprocess::normalize_u8;

/// Steps per tolerance unit of `logq`: values are stored to `1/(2·STEPS)` of their tolerance.
pub const STEPS: f64 = 16.0;
/// The largest `rho` packing accepts: `1/(2·STEPS)`, plus the f32 rounding of the decoded
/// value, at most `2⁻²⁴·|v| / (rtol·|v|)` = 0.0006 of the tolerance for the smallest rtol, 1e-4.
pub const MAX_RHO: f64 = 0.032;
/// Largest decoded tensor (elements): a damaged header must not allocate gigabytes.
const MAX_NUMEL: usize = 1 << 28;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    Int,
    U8norm,
    F32bits,
    Logq,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Codec {
    /// `F32` or `I32`: what the tensor decodes to.
    pub dtype: String,
    pub shape: Vec<usize>,
    pub kind: Kind,
    #[serde(default)]
    pub atol: f64,
    #[serde(default)]
    pub rtol: f64,
    #[serde(default)]
    pub steps: f64,
    /// Largest `|stored - exact| / (atol + rtol·|exact|)` over the tensor (0: lossless).
    #[serde(default)]
    pub rho: f64,
    /// Predictor strides: `[]` none, `[a]` the value `a` back, `[a, b]` `x[-a] + x[-b] - x[-a-b]`.
    pub pred: Vec<usize>,
    /// Bytes per zig-zag residual.
    pub width: usize,
}

/// A decoded tensor.
#[derive(Clone, Debug, PartialEq)]
pub enum Values {
    F32(Vec<f32>),
    I32(Vec<i32>),
}

#[derive(Clone, Debug)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub values: Values,
    /// See [`Codec::rho`].
    pub rho: f64,
}

/// What to pack: a tensor and, for f32 values, the parity tolerance `(atol, rtol)` it is
/// checked with (none: stored losslessly).
pub struct Input<'a> {
    pub name: &'a str,
    pub shape: Vec<usize>,
    pub values: Values,
    pub tolerance: Option<(f64, f64)>,
}

fn logq_encode(v: f32, atol: f64, rtol: f64) -> i64 {
    let v = v as f64;
    (STEPS * v.signum() * (rtol * v.abs() / atol).ln_1p() / rtol).round() as i64
}

fn logq_decode(q: i64, atol: f64, rtol: f64) -> f32 {
    let m = (atol / rtol) * (q.unsigned_abs() as f64 * rtol / STEPS).exp_m1();
    (if q < 0 { -m } else { m }) as f32
}

fn u8norm_exact(v: f32) -> Option<u8> {
    let q = ((v as f64 * 0.5 + 0.5) * 255.0).round();
    (0.0..=255.0).contains(&q).then_some(q as u8).filter(|&u| normalize_u8(u).to_bits() == v.to_bits())
}

fn zigzag(r: i64) -> u64 {
    ((r << 1) ^ (r >> 63)) as u64
}

fn unzigzag(z: u64) -> i64 {
    ((z >> 1) as i64) ^ -((z & 1) as i64)
}

fn predict(q: &[i64], i: usize, pred: &[usize]) -> i64 {
    let at = |back: usize| if i >= back { q[i - back] } else { 0 };
    match *pred {
        [] => 0,
        [a] => at(a),
        [a, b] => at(a).wrapping_add(at(b)).wrapping_sub(at(a + b)),
        _ => 0,
    }
}

fn residual_bytes(q: &[i64], pred: &[usize]) -> (usize, Vec<u8>) {
    let z: Vec<u64> = (0..q.len()).map(|i| zigzag(q[i].wrapping_sub(predict(q, i, pred)))).collect();
    let max = z.iter().copied().max().unwrap_or(0);
    let width = (((64 - max.leading_zeros()) as usize).div_ceil(8)).max(1);
    let mut planes = vec![0u8; width * z.len()];
    for (i, &v) in z.iter().enumerate() {
        for k in 0..width {
            planes[k * z.len() + i] = (v >> (8 * k)) as u8;
        }
    }
    (width, planes)
}

fn deflate(bytes: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::DeflateEncoder::new(Vec::new(), flate2::Compression::best());
    // writing to a Vec cannot fail
    let _ = e.write_all(bytes);
    e.finish().unwrap_or_default()
}

/// Predictor candidates for a tensor of `shape`: none, along the last axis, the previous
/// row, and the 2-D (left + up − up-left) predictor over the last two axes or over pixels.
fn candidates(shape: &[usize]) -> Vec<Vec<usize>> {
    let mut out = vec![vec![], vec![1]];
    let r = shape.len();
    if r >= 2 {
        let (c, w) = (shape[r - 1], shape[r - 1] * shape[r - 2]);
        out.extend([vec![c], vec![w], vec![1, c]]);
        if r >= 3 {
            out.push(vec![c, w]);
        }
    }
    out.retain(|p| p.iter().all(|&s| s > 0));
    out
}

/// Pack one tensor: `(codec, compressed bytes)`.
pub fn encode(input: &Input<'_>) -> Result<(Codec, Vec<u8>)> {
    let name = input.name;
    let (dtype, kind, q, atol, rtol, rho): (&str, Kind, Vec<i64>, f64, f64, f64) = match (&input.values, input.tolerance) {
        (Values::I32(v), _) => ("I32", Kind::Int, v.iter().map(|&x| x as i64).collect(), 0.0, 0.0, 0.0),
        (Values::F32(v), _) if name.ends_with(".img") => {
            let q: Option<Vec<i64>> = v.iter().map(|&x| u8norm_exact(x).map(i64::from)).collect();
            let q = q.ok_or_else(|| Error::invalid(format!("`{name}`: not an exactly normalised u8 image")))?;
            ("F32", Kind::U8norm, q, 0.0, 0.0, 0.0)
        }
        (Values::F32(v), Some((atol, rtol))) if v.iter().all(|x| x.is_finite()) && atol > 0.0 && rtol > 0.0 => {
            let q: Vec<i64> = v.iter().map(|&x| logq_encode(x, atol, rtol)).collect();
            let rho = v
                .iter()
                .zip(&q)
                .map(|(&x, &qi)| (logq_decode(qi, atol, rtol) as f64 - x as f64).abs() / (atol + rtol * (x as f64).abs()))
                .fold(0.0, f64::max);
            ("F32", Kind::Logq, q, atol, rtol, rho)
        }
        (Values::F32(v), _) => ("F32", Kind::F32bits, v.iter().map(|x| x.to_bits() as i64).collect(), 0.0, 0.0, 0.0),
    };
    if rho > MAX_RHO {
        return Err(Error::invalid(format!("`{name}`: stored to {rho:.4} of its tolerance, more than {MAX_RHO}")));
    }
    let mut best: Option<(Vec<usize>, usize, Vec<u8>)> = None;
    for pred in candidates(&input.shape) {
        let (width, planes) = residual_bytes(&q, &pred);
        let packed = deflate(&planes);
        if best.as_ref().is_none_or(|(_, _, b)| packed.len() < b.len()) {
            best = Some((pred, width, packed));
        }
    }
    let (pred, width, packed) = best.unwrap_or_default();
    let codec = Codec { dtype: dtype.into(), shape: input.shape.clone(), kind, atol, rtol, steps: STEPS, rho, pred, width };
    Ok((codec, packed))
}

/// Unpack one tensor (every size checked before allocating).
pub fn decode(name: &str, codec: &Codec, packed: &[u8]) -> Result<Tensor> {
    let bad = |why: String| Error::invalid(format!("packed tensor `{name}`: {why}"));
    let n = crate::tensor::checked_numel(&codec.shape)?;
    if n > MAX_NUMEL || !(1..=8).contains(&codec.width) || codec.pred.len() > 2 {
        return Err(bad(format!("shape {:?}, width {} or predictor {:?} out of range", codec.shape, codec.width, codec.pred)));
    }
    let want = n * codec.width;
    let mut planes = Vec::with_capacity(want);
    flate2::read::DeflateDecoder::new(packed)
        .take(want as u64 + 1)
        .read_to_end(&mut planes)
        .map_err(|e| bad(format!("corrupt data ({e})")))?;
    if planes.len() != want {
        return Err(bad(format!("{} bytes of values, expected {want}", planes.len())));
    }
    let mut q = vec![0i64; n];
    for i in 0..n {
        let z = (0..codec.width).fold(0u64, |z, k| z | (planes[k * n + i] as u64) << (8 * k));
        q[i] = unzigzag(z).wrapping_add(predict(&q, i, &codec.pred));
    }
    let int = |v: i64| i32::try_from(v).map_err(|_| bad(format!("value {v} out of range")));
    let values = match (codec.dtype.as_str(), codec.kind) {
        ("I32", Kind::Int) => Values::I32(q.into_iter().map(int).collect::<Result<_>>()?),
        ("F32", Kind::U8norm) => Values::F32(
            q.into_iter().map(|v| u8::try_from(v).map(normalize_u8).map_err(|_| bad(format!("pixel {v}")))).collect::<Result<_>>()?,
        ),
        ("F32", Kind::F32bits) => Values::F32(
            q.into_iter().map(|v| u32::try_from(v).map(f32::from_bits).map_err(|_| bad(format!("bits {v}")))).collect::<Result<_>>()?,
        ),
        ("F32", Kind::Logq) if codec.atol > 0.0 && codec.rtol > 0.0 && codec.steps == STEPS => {
            Values::F32(q.into_iter().map(|v| logq_decode(v, codec.atol, codec.rtol)).collect())
        }
        (d, k) => return Err(bad(format!("dtype {d} with kind {k:?} (steps {})", codec.steps))),
    };
    Ok(Tensor { shape: codec.shape.clone(), values, rho: codec.rho })
}

/// A whole packed file, decoded.
pub struct Packed {
    pub tensors: BTreeMap<String, Tensor>,
    /// The original file's metadata.
    pub meta: HashMap<String, String>,
}

impl Packed {
    pub fn open(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(&bytes).map_err(|e| Error::file(path, e.to_string()))
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| Error::invalid(format!("not a packed fixture ({e})")))?;
        let (_, header) = safetensors::SafeTensors::read_metadata(bytes).map_err(|e| Error::invalid(e.to_string()))?;
        let all = header.metadata().clone().unwrap_or_default();
        if all.get("d2fx").map(String::as_str) != Some("1") {
            return Err(Error::invalid("not a packed fixture (no `d2fx` = 1 in its metadata)"));
        }
        let meta = all.iter().filter_map(|(k, v)| k.strip_prefix("meta.").map(|k| (k.to_string(), v.clone()))).collect();
        let mut tensors = BTreeMap::new();
        for (name, view) in st.tensors() {
            let codec = all.get(&format!("codec.{name}")).ok_or_else(|| Error::invalid(format!("`{name}` has no codec")))?;
            let codec: Codec = serde_json::from_str(codec).map_err(|e| Error::invalid(format!("`{name}`: codec {e}")))?;
            tensors.insert(name.clone(), decode(&name, &codec, view.data())?);
        }
        Ok(Self { tensors, meta })
    }

    /// The tensors as a plain safetensors file (f32/i32, the original metadata): what the
    /// tests that read a fixture as a prediction file open.
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        use safetensors::tensor::{Dtype, TensorView};
        let bytes: Vec<(&String, Dtype, &Vec<usize>, Vec<u8>)> = self
            .tensors
            .iter()
            .map(|(k, t)| match &t.values {
                Values::F32(v) => (k, Dtype::F32, &t.shape, bytemuck::cast_slice(v).to_vec()),
                Values::I32(v) => (k, Dtype::I32, &t.shape, bytemuck::cast_slice(v).to_vec()),
            })
            .collect();
        let mut views = Vec::with_capacity(bytes.len());
        for (k, d, s, b) in &bytes {
            views.push((k.as_str(), TensorView::new(*d, s.to_vec(), b).map_err(|e| Error::invalid(format!("`{k}`: {e}")))?));
        }
        safetensors::serialize(views, Some(self.meta.clone())).map_err(|e| Error::invalid(e.to_string()))
    }
}

/// Pack a whole fixture: every tensor of `inputs`, with the original metadata.
pub fn pack(inputs: &[Input<'_>], meta: &HashMap<String, String>) -> Result<Vec<u8>> {
    use safetensors::tensor::{Dtype, TensorView};
    let mut all: HashMap<String, String> = meta.iter().map(|(k, v)| (format!("meta.{k}"), v.clone())).collect();
    all.insert("d2fx".into(), "1".into());
    let mut blobs = Vec::with_capacity(inputs.len());
    for input in inputs {
        let (codec, packed) = encode(input)?;
        all.insert(format!("codec.{}", input.name), serde_json::to_string(&codec).map_err(|e| Error::invalid(e.to_string()))?);
        blobs.push((input.name, packed));
    }
    let mut views = Vec::with_capacity(blobs.len());
    for (name, b) in &blobs {
        views.push((*name, TensorView::new(Dtype::U8, vec![b.len()], b).map_err(|e| Error::invalid(e.to_string()))?));
    }
    safetensors::serialize(views, Some(all)).map_err(|e| Error::invalid(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn logq_stays_within_a_32nd_of_the_tolerance_and_lossless_kinds_are_exact() {
        let v: Vec<f32> = (0..20_000).map(|i| (i as f32 * 0.37).sin() * 10f32.powi(i % 7 - 3)).chain([0.0, -0.0, 79.0, -1e-9]).collect();
        let (atol, rtol) = (9e-3, 1e-3);
        let input = Input { name: "pred1.pts3d", shape: vec![v.len()], values: Values::F32(v.clone()), tolerance: Some((atol, rtol)) };
        let (codec, packed) = encode(&input).unwrap();
        assert_eq!(codec.kind, Kind::Logq);
        let t = decode("x", &codec, &packed).unwrap();
        let Values::F32(back) = &t.values else { panic!() };
        let worst = v.iter().zip(back).map(|(&a, &b)| (a as f64 - b as f64).abs() / (atol + rtol * (a as f64).abs())).fold(0.0, f64::max);
        assert!(worst <= MAX_RHO && (worst - t.rho).abs() < 1e-12, "{worst} vs rho {}", t.rho);
        assert!(packed.len() < v.len() * 4 / 2, "{} bytes for {} values", packed.len(), v.len());

        let img: Vec<f32> = (0..300u32).map(|i| normalize_u8((i * 7 % 256) as u8)).collect();
        let ints: Vec<i32> = vec![-5, 0, 7, i32::MAX, i32::MIN];
        let odd = vec![f32::NAN, 1.5, f32::INFINITY];
        for input in [
            Input { name: "view1.img", shape: vec![1, 3, 10, 10], values: Values::F32(img), tolerance: None },
            Input { name: "view1.pos", shape: vec![5], values: Values::I32(ints), tolerance: None },
            Input { name: "weird", shape: vec![3], values: Values::F32(odd), tolerance: Some((1e-3, 1e-3)) },
        ] {
            let (codec, packed) = encode(&input).unwrap();
            let t = decode(input.name, &codec, &packed).unwrap();
            let bits = |v: &Values| match v {
                Values::F32(v) => v.iter().map(|x| x.to_bits() as i64).collect::<Vec<_>>(),
                Values::I32(v) => v.iter().map(|&x| x as i64).collect(),
            };
            assert_eq!(bits(&t.values), bits(&input.values), "{}", input.name);
            assert_eq!(t.rho, 0.0);
        }
        // not a normalised u8 image: refused rather than stored lossy
        let bad = Input { name: "view2.img", shape: vec![1], values: Values::F32(vec![0.1234]), tolerance: None };
        assert!(encode(&bad).is_err());
    }

    #[test]
    fn damaged_codecs_are_errors() {
        let input = Input { name: "a", shape: vec![4], values: Values::I32(vec![1, 2, 3, 4]), tolerance: None };
        let (codec, packed) = encode(&input).unwrap();
        let huge = Codec { shape: vec![1 << 40, 1 << 40], ..codec.clone() };
        assert!(decode("a", &huge, &packed).is_err());
        let more = Codec { shape: vec![5], ..codec.clone() };
        assert!(decode("a", &more, &packed).unwrap_err().to_string().contains("expected 5"));
        assert!(decode("a", &codec, &packed[..packed.len() / 2]).is_err());
    }
}
