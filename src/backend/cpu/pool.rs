//! Recycled activation buffers. Every op allocates its output, and large fresh allocations come
//! from the kernel as zeroed pages (page faults + clearing ≈ a tenth of a pair's time); dropped
//! tensors hand their buffers back here and the next op of the same size reuses one.

use std::collections::BTreeMap;
use std::ops::{Deref, DerefMut};
use std::sync::Mutex;

/// Buffers below this many floats are left to the allocator.
const MIN_POOLED: usize = 1 << 14;
/// Upper bound on what the pool keeps, so a burst of large maps is not hoarded.
const MAX_POOLED_FLOATS: usize = 1 << 28; // 1 GiB

struct Pool {
    free: BTreeMap<usize, Vec<Vec<f32>>>,
    floats: usize,
}

static POOL: Mutex<Pool> = Mutex::new(Pool { free: BTreeMap::new(), floats: 0 });

/// A buffer that returns to the pool when dropped.
pub struct Buf(Vec<f32>);

impl Buf {
    /// `len` floats with unspecified (stale) contents, for outputs the op overwrites entirely.
    pub fn dirty(len: usize) -> Self {
        if len >= MIN_POOLED {
            let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
            if let Some(v) = pool.free.get_mut(&len).and_then(Vec::pop) {
                pool.floats -= len;
                return Self(v);
            }
        }
        Self(vec![0.0; len])
    }

    pub fn from_vec(v: Vec<f32>) -> Self {
        Self(v)
    }
}

impl Drop for Buf {
    fn drop(&mut self) {
        let len = self.0.len();
        if len < MIN_POOLED {
            return;
        }
        let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
        if pool.floats + len <= MAX_POOLED_FLOATS {
            pool.floats += len;
            pool.free.entry(len).or_default().push(std::mem::take(&mut self.0));
        }
    }
}

impl Deref for Buf {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.0
    }
}

impl DerefMut for Buf {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.0
    }
}
