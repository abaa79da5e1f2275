//! Named weight lookup while building the network, like candle's `VarBuilder`: `pp("enc_blocks.3")`
//! extends the key prefix, so a missing or mis-shaped tensor names its full checkpoint key.
//! Every key read is recorded, so the model can report the checkpoint's unexpected keys.

use std::cell::RefCell;
use std::collections::BTreeSet;
use std::rc::Rc;

use crate::backend::Backend;
use crate::checkpoint::TensorStore;
use crate::error::{Error, Result};
use crate::tensor::HostView;

/// Where weights come from: a checkpoint, or seeded random values of the requested shape (bench).
pub enum Source<'a> {
    Store(&'a TensorStore),
    Random { seed: u64 },
}

pub struct Weights<'a, B: Backend> {
    backend: &'a B,
    source: Rc<Source<'a>>,
    prefix: String,
    used: Rc<RefCell<BTreeSet<String>>>,
}

impl<'a, B: Backend> Weights<'a, B> {
    pub fn new(backend: &'a B, source: Source<'a>) -> Self {
        Self { backend, source: Rc::new(source), prefix: String::new(), used: Rc::default() }
    }

    pub fn backend(&self) -> &'a B {
        self.backend
    }

    /// A view one level down the key tree.
    pub fn pp(&self, name: impl AsRef<str>) -> Self {
        Self {
            backend: self.backend,
            source: self.source.clone(),
            prefix: self.key(name.as_ref()),
            used: self.used.clone(),
        }
    }

    pub fn key(&self, name: &str) -> String {
        if self.prefix.is_empty() { name.to_string() } else { format!("{}.{name}", self.prefix) }
    }

    /// The stored shape of a tensor, if present (None for random weights).
    pub fn shape_of(&self, name: &str) -> Option<Vec<usize>> {
        match &*self.source {
            Source::Store(s) => s.get(&self.key(name)).map(|t| t.shape().to_vec()),
            Source::Random { .. } => None,
        }
    }

    /// Whether any key starts with this prefix (optional heads).
    pub fn has_prefix(&self, name: &str) -> bool {
        let p = format!("{}.", self.key(name));
        match &*self.source {
            Source::Store(s) => s.keys().any(|k| k.starts_with(&p)),
            Source::Random { .. } => false,
        }
    }

    /// Upload `name` checked against `shape`, as a tensor of `upload_shape` (same element count).
    pub fn get_as(&self, name: &str, shape: &[usize], upload_shape: &[usize]) -> Result<B::Tensor> {
        self.get_rows_as(name, shape, 0..shape[0], upload_shape)
    }

    pub fn get(&self, name: &str, shape: &[usize]) -> Result<B::Tensor> {
        self.get_as(name, shape, shape)
    }

    /// Rows `rows` of the first axis of `name` (the q/k/v thirds of a fused `qkv`).
    pub fn get_rows_as(
        &self,
        name: &str,
        shape: &[usize],
        rows: std::ops::Range<usize>,
        upload_shape: &[usize],
    ) -> Result<B::Tensor> {
        let key = self.key(name);
        let row_len: usize = shape[1..].iter().product();
        debug_assert_eq!(upload_shape.iter().product::<usize>(), rows.len() * row_len);
        match &*self.source {
            Source::Store(store) => {
                let t = store
                    .get(&key)
                    .ok_or_else(|| Error::key(&key, format!("missing from the checkpoint (expected shape {shape:?})")))?;
                if t.shape() != shape {
                    return Err(Error::key(&key, format!("has shape {:?}, expected {shape:?}", t.shape())));
                }
                self.used.borrow_mut().insert(key);
                let values = t.values();
                let data = &values[rows.start * row_len..rows.end * row_len];
                self.backend.upload(HostView { shape: upload_shape, data })
            }
            Source::Random { seed } => {
                let n = rows.len() * row_len;
                let fan_in = row_len.max(1) as f32;
                let data = random_values(*seed ^ fnv1a(&key) ^ rows.start as u64, n, fan_in.powf(-0.5));
                self.backend.upload(HostView { shape: upload_shape, data: &data })
            }
        }
    }

    /// The checkpoint behind these weights (None for random weights).
    pub fn store(&self) -> Option<&'a TensorStore> {
        match &*self.source {
            Source::Store(s) => Some(*s),
            Source::Random { .. } => None,
        }
    }

    /// Keys read so far (for the unexpected-keys report).
    pub fn used_keys(&self) -> BTreeSet<String> {
        self.used.borrow().clone()
    }
}

fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// Uniform values in `[-scale, scale]` from a SplitMix64 stream: deterministic, dependency-free,
/// and only ever used for timing runs, where the values do not matter beyond being finite.
fn random_values(seed: u64, n: usize, scale: f32) -> Vec<f32> {
    let mut state = seed;
    (0..n)
        .map(|_| {
            state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^= z >> 31;
            ((z >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
        })
        .collect()
}
