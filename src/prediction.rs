//! The outputs of one run of the network on a pair, and their safetensors file (the
//! `d2viz infer --out` contract, whose names mirror the parity fixtures).

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};

use crate::error::{Error, Result};
use crate::tensor::HostTensor;

/// One input view as the network saw it.
#[derive(Clone, Debug)]
pub struct ViewInput {
    /// `[1, 3, H, W]` f32, normalised as upstream (`(v/255 - 0.5) / 0.5`).
    pub img: HostTensor,
}

impl ViewInput {
    pub fn height(&self) -> usize {
        self.img.shape[2]
    }
    pub fn width(&self) -> usize {
        self.img.shape[3]
    }
    /// Token grid `(Hp, Wp)` for a patch size.
    pub fn grid(&self, patch: usize) -> (usize, usize) {
        (self.height() / patch, self.width() / patch)
    }
    /// An RGB8 image (`H·W·3`) as the network sees it, normalised as upstream; the inverse of
    /// [`ViewInput::rgb8`].
    pub fn from_rgb8(width: usize, height: usize, rgb: &[u8]) -> Result<Self> {
        if rgb.len() != 3 * width * height {
            return Err(Error::invalid(format!("an RGB image of {width}×{height} needs {} bytes, got {}", 3 * width * height, rgb.len())));
        }
        let n = width * height;
        let mut data = vec![0f32; 3 * n];
        for (i, px) in rgb.chunks_exact(3).enumerate() {
            for c in 0..3 {
                data[c * n + i] = crate::preprocess::normalize_u8(px[c]);
            }
        }
        Ok(Self { img: HostTensor::new(vec![1, 3, height, width], data)? })
    }

    /// The image back as RGB8 (exact: the normalisation is invertible on u8 values).
    pub fn rgb8(&self) -> Vec<u8> {
        let (h, w) = (self.height(), self.width());
        let mut out = vec![0u8; h * w * 3];
        for c in 0..3 {
            let plane = &self.img.data[c * h * w..(c + 1) * h * w];
            for (i, &v) in plane.iter().enumerate() {
                out[i * 3 + c] = ((v * 0.5 + 0.5) * 255.0).round().clamp(0.0, 255.0) as u8;
            }
        }
        out
    }
}

/// Which cross-attention: `OneToTwo` = view-1 queries over view-2 keys (`dec_blocks`),
/// `TwoToOne` = view-2 queries over view-1 keys (`dec_blocks2`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Direction {
    OneToTwo,
    TwoToOne,
}

impl Direction {
    pub fn tag(self) -> &'static str {
        match self {
            Direction::OneToTwo => "1to2",
            Direction::TwoToOne => "2to1",
        }
    }
}

/// Per decoder layer: the RoPE'd queries and keys of both cross-attentions, kept so that
/// any query's row is one `N × d` product away (no N×N map is ever stored).
#[derive(Clone, Debug)]
pub struct CrossAttnLayer {
    /// `[N1, C]` RoPE'd `projq(norm2(x))` of branch 1 (view-1 queries).
    pub q1: HostTensor,
    /// `[N2, C]` RoPE'd `projk(norm_y(f2))` of branch 1 (view-2 keys).
    pub k2: HostTensor,
    /// `[N2, C]` RoPE'd queries of branch 2 (view-2 queries).
    pub q2: HostTensor,
    /// `[N1, C]` RoPE'd keys of branch 2 (view-1 keys).
    pub k1: HostTensor,
}

/// Cross-attention probabilities on demand: `softmax((q·kᵀ) · d^-½)` over the keys.
#[derive(Clone, Debug)]
pub struct CrossAttention {
    pub heads: usize,
    pub layers: Vec<CrossAttnLayer>,
}

impl CrossAttention {
    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }

    fn qk(&self, dir: Direction, layer: usize) -> Result<(&HostTensor, &HostTensor)> {
        let l = self
            .layers
            .get(layer)
            .ok_or_else(|| Error::invalid(format!("layer {layer} out of range (0..{})", self.layers.len())))?;
        Ok(match dir {
            Direction::OneToTwo => (&l.q1, &l.k2),
            Direction::TwoToOne => (&l.q2, &l.k1),
        })
    }

    /// Number of keys of a direction (tokens of the other view).
    pub fn num_keys(&self, dir: Direction) -> usize {
        self.layers.first().map_or(0, |l| match dir {
            Direction::OneToTwo => l.k2.shape[0],
            Direction::TwoToOne => l.k1.shape[0],
        })
    }

    /// Number of queries of a direction (tokens of the query view).
    pub fn num_queries(&self, dir: Direction) -> usize {
        self.layers.first().map_or(0, |l| match dir {
            Direction::OneToTwo => l.q1.shape[0],
            Direction::TwoToOne => l.q2.shape[0],
        })
    }

    /// The probabilities of one query token over all keys, for one layer and head.
    pub fn row(&self, dir: Direction, layer: usize, head: usize, query: usize) -> Result<Vec<f32>> {
        let (q, k) = self.qk(dir, layer)?;
        let (nq, c) = (q.shape[0], q.shape[1]);
        let nk = k.shape[0];
        if head >= self.heads {
            return Err(Error::invalid(format!("head {head} out of range (0..{})", self.heads)));
        }
        if query >= nq {
            return Err(Error::invalid(format!("query token {query} out of range (0..{nq})")));
        }
        let d = c / self.heads;
        let qrow = &q.data[query * c + head * d..query * c + (head + 1) * d];
        let scale = (d as f32).powf(-0.5);
        let mut logits: Vec<f32> = (0..nk)
            .map(|j| {
                let krow = &k.data[j * c + head * d..j * c + (head + 1) * d];
                qrow.iter().zip(krow).map(|(a, b)| a * b).sum::<f32>() * scale
            })
            .collect();
        softmax_in_place(&mut logits);
        Ok(logits)
    }

    /// Pre-softmax scores `(q·kᵀ) · d^-½` of one head for a block of query tokens:
    /// `[queries.len(), Nk]`, row-major. With `transposed`, the block holds key tokens instead:
    /// `[keys.len(), Nq]` with the score of query `j` on key `i` at `[i, j]` (one direction's
    /// map read from the other view's side, as reciprocity needs). One GEMM, no N×N map kept.
    pub fn scores(&self, dir: Direction, layer: usize, head: usize, block: std::ops::Range<usize>, transposed: bool) -> Result<Vec<f32>> {
        let g = self.score_block(dir, layer, head, block, transposed)?;
        let mut out = vec![0f32; g.m * g.n];
        if !out.is_empty() {
            // SAFETY: `score_block` checked that rows `block` of `a` and all rows of `b`, this
            // head's d channels at stride c, lie inside the slices; `out` is m × n.
            unsafe {
                matrixmultiply::sgemm(g.m, g.d, g.n, (g.d as f32).powf(-0.5), g.a.as_ptr(), g.c as isize, 1, g.b.as_ptr(), 1, g.c as isize, 0.0, out.as_mut_ptr(), g.n as isize, 1);
            }
        }
        Ok(out)
    }

    /// [`Self::scores`] in f64 (of the same f32 q and k), for consumers that magnify score
    /// errors, such as a soft-argmax at a small temperature.
    pub fn scores_f64(&self, dir: Direction, layer: usize, head: usize, block: std::ops::Range<usize>, transposed: bool) -> Result<Vec<f64>> {
        let g = self.score_block(dir, layer, head, block, transposed)?;
        let mut out = vec![0f64; g.m * g.n];
        if !out.is_empty() {
            let widen = |rows: &[f32], n: usize| -> Vec<f64> { rows.chunks(g.c).take(n).flat_map(|r| r[..g.d].iter().map(|&v| v as f64)).collect() };
            let (a, b) = (widen(g.a, g.m), widen(g.b, g.n));
            // SAFETY: `a` is m × d and `b` n × d, both row-major; `out` is m × n.
            unsafe {
                matrixmultiply::dgemm(g.m, g.d, g.n, (g.d as f64).powf(-0.5), a.as_ptr(), g.d as isize, 1, b.as_ptr(), 1, g.d as isize, 0.0, out.as_mut_ptr(), g.n as isize, 1);
            }
        }
        Ok(out)
    }

    /// The operands of a block of one head's scores, checked.
    fn score_block(&self, dir: Direction, layer: usize, head: usize, block: std::ops::Range<usize>, transposed: bool) -> Result<ScoreBlock<'_>> {
        let (q, k) = self.qk(dir, layer)?;
        let (rows, cols) = if transposed { (k, q) } else { (q, k) };
        let c = rows.shape[1];
        if head >= self.heads || c % self.heads != 0 || cols.shape[1] != c {
            return Err(Error::invalid(format!("head {head} of {} over {c} channels (q {:?}, k {:?})", self.heads, q.shape, k.shape)));
        }
        if block.start > block.end || block.end > rows.shape[0] {
            return Err(Error::invalid(format!("tokens {block:?} out of range (0..{})", rows.shape[0])));
        }
        let d = c / self.heads;
        let (m, n) = (block.len(), cols.shape[0]);
        Ok(ScoreBlock { a: &rows.data[block.start * c + head * d..], b: &cols.data[head * d..], m, n, d, c })
    }

    /// The head mean of a query's rows for one layer.
    pub fn row_head_mean(&self, dir: Direction, layer: usize, query: usize) -> Result<Vec<f32>> {
        let mut acc = vec![0f32; self.num_keys(dir)];
        for h in 0..self.heads {
            for (a, v) in acc.iter_mut().zip(self.row(dir, layer, h, query)?) {
                *a += v;
            }
        }
        let inv = 1.0 / self.heads as f32;
        acc.iter_mut().for_each(|a| *a *= inv);
        Ok(acc)
    }

    /// `[L, heads, Q, Nk]` rows for the listed query tokens (the `attn.*.rows` contract).
    pub fn rows(&self, dir: Direction, queries: &[usize]) -> Result<HostTensor> {
        let (l, nk) = (self.layers.len(), self.num_keys(dir));
        let mut data = Vec::with_capacity(l * self.heads * queries.len() * nk);
        for layer in 0..l {
            for h in 0..self.heads {
                for &qi in queries {
                    data.extend(self.row(dir, layer, h, qi)?);
                }
            }
        }
        HostTensor::new(vec![l, self.heads, queries.len(), nk], data)
    }
}

/// One head's operands of a block of scores: `a` from the block's first row, `b` from the
/// first key, both at this head's first channel with row stride `c`; `m × d` by `n × d`.
struct ScoreBlock<'a> {
    a: &'a [f32],
    b: &'a [f32],
    m: usize,
    n: usize,
    d: usize,
    c: usize,
}

/// Max-subtracted softmax, as torch computes it.
pub fn softmax_in_place(x: &mut [f32]) {
    let m = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut s = 0f32;
    for v in x.iter_mut() {
        *v = (*v - m).exp();
        s += *v;
    }
    let inv = 1.0 / s;
    x.iter_mut().for_each(|v| *v *= inv);
}

/// Attention rows as read back from a file (no q/k there): `[L, heads, Q, Nk]` + query indices.
#[derive(Clone, Debug)]
pub struct AttnRows {
    pub rows: HostTensor,
    pub query_idx: Vec<usize>,
}

/// Everything one run produced.
#[derive(Clone, Debug)]
pub struct Prediction {
    pub view1: ViewInput,
    pub view2: ViewInput,
    /// `[1, H1, W1, 3]` view-1 points in view-1's camera frame.
    pub pts3d1: HostTensor,
    /// `[1, H1, W1]`, `1 + exp(raw)`.
    pub conf1: HostTensor,
    /// `[1, H2, W2, 3]` view-2 points in view-1's camera frame (`pts3d_in_other_view`).
    pub pts3d2: HostTensor,
    pub conf2: HostTensor,
    /// `[1, H, W]` raw logits of a dynamic-mask head, when the checkpoint has one.
    pub dyn_logit1: Option<HostTensor>,
    pub dyn_logit2: Option<HostTensor>,
    /// Kept q/k of every decoder layer (in-process runs).
    pub attention: Option<CrossAttention>,
    /// Rows read from a file, per direction.
    pub attn_rows: HashMap<Direction, AttnRows>,
}

/// Keys of the `infer --out` file.
pub mod keys {
    pub const VIEW1_IMG: &str = "view1.img";
    pub const VIEW2_IMG: &str = "view2.img";
    pub const VIEW1_TRUE_SHAPE: &str = "view1.true_shape";
    pub const VIEW2_TRUE_SHAPE: &str = "view2.true_shape";
    pub const PTS3D1: &str = "pred1.pts3d";
    pub const CONF1: &str = "pred1.conf";
    pub const PTS3D2: &str = "pred2.pts3d_in_other_view";
    pub const CONF2: &str = "pred2.conf";
    pub const DYN1: &str = "pred1.dyn_logit";
    pub const DYN2: &str = "pred2.dyn_logit";
    /// Frame index of each view in a sequence (int32 `[1]`; `infer --idx I,J`).
    pub const VIEW1_IDX: &str = "view1.idx";
    pub const VIEW2_IDX: &str = "view2.idx";
}

impl Prediction {
    /// Write the `infer --out` contract. Attention rows are written for the listed query tokens
    /// of each direction (when q/k were kept).
    pub fn save(&self, path: &Path, queries1: Option<&[usize]>, queries2: Option<&[usize]>) -> Result<()> {
        self.save_indexed(path, queries1, queries2, None)
    }

    /// [`Self::save`] plus the views' frame indices in a sequence (`view1.idx`, `view2.idx`).
    pub fn save_indexed(&self, path: &Path, queries1: Option<&[usize]>, queries2: Option<&[usize]>, idx: Option<(usize, usize)>) -> Result<()> {
        let bytes = self.to_bytes_indexed(queries1, queries2, idx)?;
        std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
    }

    /// The bytes [`Self::save`] writes.
    pub fn to_bytes(&self, queries1: Option<&[usize]>, queries2: Option<&[usize]>) -> Result<Vec<u8>> {
        self.to_bytes_indexed(queries1, queries2, None)
    }

    /// The bytes [`Self::save_indexed`] writes.
    pub fn to_bytes_indexed(&self, queries1: Option<&[usize]>, queries2: Option<&[usize]>, idx: Option<(usize, usize)>) -> Result<Vec<u8>> {
        self.to_bytes_with(queries1, queries2, idx, Vec::new())
    }

    /// [`Self::save_indexed`] plus more f32 tensors (`infer --attn-received`, `--attn-flow`).
    pub fn save_with(&self, path: &Path, queries1: Option<&[usize]>, queries2: Option<&[usize]>, idx: Option<(usize, usize)>, extra: Vec<(String, HostTensor)>) -> Result<()> {
        let bytes = self.to_bytes_with(queries1, queries2, idx, extra)?;
        std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
    }

    /// The bytes [`Self::save_with`] writes.
    pub fn to_bytes_with(&self, queries1: Option<&[usize]>, queries2: Option<&[usize]>, idx: Option<(usize, usize)>, extra: Vec<(String, HostTensor)>) -> Result<Vec<u8>> {
        let mut f32s: Vec<(String, HostTensor)> = vec![
            (keys::VIEW1_IMG.into(), self.view1.img.clone()),
            (keys::VIEW2_IMG.into(), self.view2.img.clone()),
            (keys::PTS3D1.into(), self.pts3d1.clone()),
            (keys::CONF1.into(), self.conf1.clone()),
            (keys::PTS3D2.into(), self.pts3d2.clone()),
            (keys::CONF2.into(), self.conf2.clone()),
        ];
        if let Some(t) = &self.dyn_logit1 {
            f32s.push((keys::DYN1.into(), t.clone()));
        }
        if let Some(t) = &self.dyn_logit2 {
            f32s.push((keys::DYN2.into(), t.clone()));
        }
        f32s.extend(extra);
        let int = |v: usize| i32::try_from(v).map_err(|_| Error::invalid(format!("{v} does not fit the file's 32-bit integers")));
        let mut i32s: Vec<(String, Vec<usize>, Vec<i32>)> = vec![
            (keys::VIEW1_TRUE_SHAPE.into(), vec![1, 2], vec![int(self.view1.height())?, int(self.view1.width())?]),
            (keys::VIEW2_TRUE_SHAPE.into(), vec![1, 2], vec![int(self.view2.height())?, int(self.view2.width())?]),
        ];
        if let Some((i, j)) = idx {
            i32s.push((keys::VIEW1_IDX.into(), vec![1], vec![int(i)?]));
            i32s.push((keys::VIEW2_IDX.into(), vec![1], vec![int(j)?]));
        }
        for (dir, q) in [(Direction::OneToTwo, queries1), (Direction::TwoToOne, queries2)] {
            let Some(q) = q else { continue };
            let rows = if let Some(att) = &self.attention {
                att.rows(dir, q)?
            } else if let Some(r) = self.attn_rows.get(&dir) {
                if r.query_idx != q {
                    return Err(Error::invalid("attention rows for other queries than those read from the file"));
                }
                r.rows.clone()
            } else {
                return Err(Error::invalid("no attention was captured for this prediction"));
            };
            f32s.push((format!("attn.{}.rows", dir.tag()), rows));
            let idx = q.iter().map(|&v| int(v)).collect::<Result<Vec<i32>>>()?;
            i32s.push((format!("attn.{}.query_idx", dir.tag()), vec![q.len()], idx));
        }
        let f32_bytes: Vec<(String, Vec<usize>, Vec<u8>)> =
            f32s.into_iter().map(|(k, t)| (k, t.shape, bytemuck::cast_slice(&t.data).to_vec())).collect();
        let i32_bytes: Vec<(String, Vec<usize>, Vec<u8>)> =
            i32s.into_iter().map(|(k, s, v)| (k, s, bytemuck::cast_slice(&v).to_vec())).collect();
        let mut views = Vec::new();
        for (k, s, b) in &f32_bytes {
            views.push((k.clone(), TensorView::new(Dtype::F32, s.clone(), b).map_err(|e| Error::invalid(e.to_string()))?));
        }
        for (k, s, b) in &i32_bytes {
            views.push((k.clone(), TensorView::new(Dtype::I32, s.clone(), b).map_err(|e| Error::invalid(e.to_string()))?));
        }
        safetensors::serialize(views, None).map_err(|e| Error::invalid(e.to_string()))
    }

    /// Read an `infer --out` file (or a parity fixture, which uses the same names). Damaged
    /// optional parts are dropped with a warning on stderr; [`Self::load_with_warnings`]
    /// returns the warnings instead.
    pub fn load(path: &Path) -> Result<Self> {
        let (pred, warnings) = Self::load_with_warnings(path)?;
        for w in warnings {
            eprintln!("warning: {w}");
        }
        Ok(pred)
    }

    /// [`Self::load`], with one line per dropped optional part (naming the file and key).
    ///
    /// Every tensor is checked before anything uses it: the views are `[1, 3, H, W]` and agree
    /// with their `true_shape`; the points and confidences have the shape of their view; a
    /// damaged required part is an error naming its key. The optional parts (dynamic-mask
    /// logits, attention rows with their query indices) are dropped with a warning when their
    /// shape, count or indices disagree with the views.
    pub fn load_with_warnings(path: &Path) -> Result<(Self, Vec<String>)> {
        Self::from_file(&SafetensorsFile::open(path)?)
    }

    /// [`Self::load_with_warnings`] on a file already read.
    pub fn from_file(file: &SafetensorsFile) -> Result<(Self, Vec<String>)> {
        let view1 = checked_view(file, keys::VIEW1_IMG, keys::VIEW1_TRUE_SHAPE)?;
        let view2 = checked_view(file, keys::VIEW2_IMG, keys::VIEW2_TRUE_SHAPE)?;
        let (h1, w1, h2, w2) = (view1.height(), view1.width(), view2.height(), view2.width());
        let pts3d1 = required_shape(file, keys::PTS3D1, &[1, h1, w1, 3])?;
        let conf1 = required_shape(file, keys::CONF1, &[1, h1, w1])?;
        let pts3d2 = required_shape(file, keys::PTS3D2, &[1, h2, w2, 3])?;
        let conf2 = required_shape(file, keys::CONF2, &[1, h2, w2])?;
        let mut warnings = Vec::new();
        let dyn_logit1 = optional_shape(file, keys::DYN1, &[1, h1, w1], &mut warnings);
        let dyn_logit2 = optional_shape(file, keys::DYN2, &[1, h2, w2], &mut warnings);
        let mut attn_rows = HashMap::new();
        for dir in [Direction::OneToTwo, Direction::TwoToOne] {
            let (query_view, key_view) = match dir {
                Direction::OneToTwo => ((h1, w1), (h2, w2)),
                Direction::TwoToOne => ((h2, w2), (h1, w1)),
            };
            if let Some(rows) = checked_attn_rows(file, dir, query_view, key_view, &mut warnings) {
                attn_rows.insert(dir, rows);
            }
        }
        let pred =
            Self { view1, view2, pts3d1, conf1, pts3d2, conf2, dyn_logit1, dyn_logit2, attention: None, attn_rows };
        Ok((pred, warnings))
    }
}

// Validation of a prediction file, one function per part (see `Prediction::load_with_warnings`).

/// A view `[1, 3, H, W]` (H, W ≥ 1) that agrees with its `true_shape` `[1, 2]` = (H, W) when
/// the file has one.
fn checked_view(file: &SafetensorsFile, img_key: &str, shape_key: &str) -> Result<ViewInput> {
    let img = file.f32(img_key)?;
    let [1, 3, h, w] = img.shape[..] else {
        return Err(file.error(format!("`{img_key}` has shape {:?}, expected [1, 3, H, W]", img.shape)));
    };
    if h == 0 || w == 0 {
        return Err(file.error(format!("`{img_key}` has shape {:?}: an empty image", img.shape)));
    }
    if let Some(shape) = file.shape(shape_key) {
        let values = file.indices(shape_key)?;
        if shape != [1, 2] || values != [h, w] {
            return Err(file.error(format!(
                "`{shape_key}` is {values:?} of shape {shape:?}, but `{img_key}` is {h}×{w} (expected [[{h}, {w}]])"
            )));
        }
    }
    Ok(ViewInput { img })
}

fn required_shape(file: &SafetensorsFile, key: &str, want: &[usize]) -> Result<HostTensor> {
    let t = file.f32(key)?;
    if t.shape != want {
        return Err(file.error(format!("`{key}` has shape {:?}, expected {want:?}", t.shape)));
    }
    Ok(t)
}

fn optional_shape(file: &SafetensorsFile, key: &str, want: &[usize], warnings: &mut Vec<String>) -> Option<HostTensor> {
    match file.f32_opt(key) {
        Ok(Some(t)) if t.shape == want => Some(t),
        Ok(Some(t)) => {
            warnings.push(file.dropped(key, format!("shape {:?}, expected {want:?}", t.shape)));
            None
        }
        Ok(None) => None,
        Err(e) => {
            warnings.push(format!("{e}; dropped"));
            None
        }
    }
}

/// Tokens of a view of `h × w` pixels, when both are whole multiples of the patch.
fn tokens(h: usize, w: usize) -> Option<usize> {
    let p = crate::preprocess::PATCH;
    (h.is_multiple_of(p) && w.is_multiple_of(p)).then(|| (h / p) * (w / p))
}

/// `attn.<dir>.rows` `[L, heads, Q, Nk]` with `Nk` the key view's tokens, and its
/// `attn.<dir>.query_idx` `[Q]`, each index a token of the query view. Anything else drops both.
fn checked_attn_rows(
    file: &SafetensorsFile,
    dir: Direction,
    (qh, qw): (usize, usize),
    (kh, kw): (usize, usize),
    warnings: &mut Vec<String>,
) -> Option<AttnRows> {
    let rk = format!("attn.{}.rows", dir.tag());
    let qk = format!("attn.{}.query_idx", dir.tag());
    let (rows_shape, idx_shape) = (file.shape(&rk), file.shape(&qk));
    let mut drop = |key: &str, why: String| {
        warnings.push(file.dropped(key, why));
        None
    };
    match (&rows_shape, &idx_shape) {
        (None, None) => return None,
        (Some(_), None) => return drop(&rk, format!("no `{qk}` beside it")),
        (None, Some(_)) => return drop(&qk, format!("no `{rk}` beside it")),
        (Some(_), Some(_)) => {}
    }
    let (Some(nq), Some(nk)) = (tokens(qh, qw), tokens(kh, kw)) else {
        return drop(&rk, format!("the views ({qh}×{qw}, {kh}×{kw}) are not whole token grids"));
    };
    let query_idx = match file.indices(&qk) {
        Ok(v) => v,
        Err(e) => {
            warnings.push(format!("{e}; dropped"));
            return None;
        }
    };
    if idx_shape.as_deref() != Some(&[query_idx.len()][..]) {
        return drop(&qk, format!("shape {:?}, expected [Q]", idx_shape.unwrap_or_default()));
    }
    if let Some(&bad) = query_idx.iter().find(|&&q| q >= nq) {
        return drop(&qk, format!("query token {bad} is outside the {nq} tokens of the query view"));
    }
    let rows = match file.f32(&rk) {
        Ok(t) => t,
        Err(e) => {
            warnings.push(format!("{e}; dropped"));
            return None;
        }
    };
    match rows.shape[..] {
        [l, h, q, n] if l > 0 && h > 0 && q == query_idx.len() && n == nk => Some(AttnRows { rows, query_idx }),
        _ => drop(
            &rk,
            format!("shape {:?}, expected [layers, heads, {}, {nk}] ({} queries in `{qk}`)", rows.shape, query_idx.len(), query_idx.len()),
        ),
    }
}

/// The frame indices `(view1.idx, view2.idx)` of an `infer --out` file, `None` when it has none.
pub fn load_view_indices(path: &Path) -> Result<Option<(usize, usize)>> {
    let file = SafetensorsFile::open(path)?;
    let read = |key: &str| -> Result<Option<usize>> {
        match file.i32_opt(key)? {
            None => Ok(None),
            Some(v) => match v[..] {
                [i] if i >= 0 => Ok(Some(i as usize)),
                _ => Err(Error::file(path, format!("`{key}` is {v:?}, expected one non-negative frame index"))),
            },
        }
    };
    match (read(keys::VIEW1_IDX)?, read(keys::VIEW2_IDX)?) {
        (Some(i), Some(j)) => Ok(Some((i, j))),
        (None, None) => Ok(None),
        _ => Err(Error::file(path, format!("has only one of `{}` and `{}`", keys::VIEW1_IDX, keys::VIEW2_IDX))),
    }
}

/// A safetensors file read whole, with typed accessors that name the file and key in errors.
pub struct SafetensorsFile {
    path: std::path::PathBuf,
    bytes: Vec<u8>,
}

impl SafetensorsFile {
    pub fn open(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(path, bytes)
    }

    /// A file already in memory; `path` names it in errors.
    pub fn from_bytes(path: &Path, bytes: Vec<u8>) -> Result<Self> {
        safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| Error::file(path, format!("not a safetensors file: {e}")))?;
        Ok(Self { path: path.to_path_buf(), bytes })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// An error about this file.
    pub fn error(&self, msg: impl Into<String>) -> Error {
        Error::file(&self.path, msg.into())
    }

    /// The warning for an optional tensor left out.
    fn dropped(&self, key: &str, why: String) -> String {
        format!("{}: `{key}` dropped: {why}", self.path.display())
    }

    /// An integer tensor as indices: every value must be ≥ 0 (and fit in `usize`).
    pub fn indices(&self, key: &str) -> Result<Vec<usize>> {
        self.i32(key)?
            .into_iter()
            .map(|v| usize::try_from(v).map_err(|_| self.error(format!("`{key}` holds {v}, expected an index ≥ 0"))))
            .collect()
    }

    fn st(&self) -> safetensors::SafeTensors<'_> {
        // Validated in `open`.
        safetensors::SafeTensors::deserialize(&self.bytes).expect("validated on open")
    }

    pub fn names(&self) -> Vec<String> {
        self.st().names().into_iter().map(str::to_string).collect()
    }

    pub fn f32_opt(&self, key: &str) -> Result<Option<HostTensor>> {
        let st = self.st();
        let Ok(v) = st.tensor(key) else { return Ok(None) };
        let data: Vec<f32> = match v.dtype() {
            Dtype::F32 => v.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect(),
            Dtype::F16 => v.data().chunks_exact(2).map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32()).collect(),
            Dtype::BF16 => v.data().chunks_exact(2).map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32()).collect(),
            Dtype::U8 => v.data().iter().map(|&b| b as f32).collect(),
            other => return Err(Error::file(&self.path, format!("`{key}` has dtype {other:?}, expected a float type"))),
        };
        Ok(Some(HostTensor::new(v.shape().to_vec(), data)?))
    }

    pub fn f32(&self, key: &str) -> Result<HostTensor> {
        self.f32_opt(key)?.ok_or_else(|| Error::file(&self.path, format!("missing tensor `{key}`")))
    }

    pub fn i32_opt(&self, key: &str) -> Result<Option<Vec<i32>>> {
        let st = self.st();
        let Ok(v) = st.tensor(key) else { return Ok(None) };
        let data = match v.dtype() {
            Dtype::I32 => v.data().chunks_exact(4).map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect(),
            Dtype::I64 => v
                .data()
                .chunks_exact(8)
                .map(|b| {
                    let wide = i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]);
                    i32::try_from(wide).map_err(|_| self.error(format!("`{key}` holds {wide}, beyond 32-bit integers")))
                })
                .collect::<Result<Vec<i32>>>()?,
            other => return Err(Error::file(&self.path, format!("`{key}` has dtype {other:?}, expected an integer type"))),
        };
        Ok(Some(data))
    }

    pub fn i32(&self, key: &str) -> Result<Vec<i32>> {
        self.i32_opt(key)?.ok_or_else(|| Error::file(&self.path, format!("missing tensor `{key}`")))
    }

    pub fn shape(&self, key: &str) -> Option<Vec<usize>> {
        self.st().tensor(key).ok().map(|v| v.shape().to_vec())
    }
}
