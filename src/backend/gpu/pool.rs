//! Storage buffers recycled by size class: a tensor's buffer goes back to the pool when the last
//! `Arc` of it drops, and the next tensor of a similar size takes it instead of a fresh
//! allocation. Reuse is safe while earlier work is still queued because all our GPU work runs in
//! queue order, and uploads never write into pooled buffers (they map fresh ones at creation).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// Idle bytes kept for reuse; beyond this, returned buffers are freed.
const MAX_IDLE_BYTES: u64 = 1 << 30;
const MIN_BYTES: u64 = 256;

pub const USAGE: wgpu::BufferUsages =
    wgpu::BufferUsages::STORAGE.union(wgpu::BufferUsages::COPY_SRC).union(wgpu::BufferUsages::COPY_DST);

/// Round up to a class: powers of two with four steps each, so at most 25 % is wasted.
pub fn size_class(bytes: u64) -> u64 {
    let bytes = bytes.max(MIN_BYTES);
    let top = 63 - bytes.leading_zeros() as u64; // 2^top <= bytes
    let step = (1u64 << top) / 4;
    bytes.div_ceil(step) * step
}

#[derive(Default)]
struct Idle {
    free: HashMap<u64, Vec<wgpu::Buffer>>,
    bytes: u64,
}

#[derive(Clone, Default)]
pub struct Pool {
    idle: Arc<Mutex<Idle>>,
}

/// A pooled buffer; `len` f32 values are in use.
pub struct PooledBuffer {
    buffer: Option<wgpu::Buffer>,
    pub len: usize,
    pool: Pool,
}

impl PooledBuffer {
    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buffer.as_ref().expect("a pooled buffer is present until drop")
    }

    /// The bytes to bind: the values rounded up to whole vec4s (for the kernels' vec4 views;
    /// every buffer is at least 256 bytes and a multiple of 64), never zero.
    pub fn bytes(&self) -> u64 {
        (self.len as u64 * 4).div_ceil(16).max(1) * 16
    }
}

impl Drop for PooledBuffer {
    fn drop(&mut self) {
        if let Some(buf) = self.buffer.take() {
            self.pool.give_back(buf);
        }
    }
}

impl Pool {
    /// A buffer for `len` f32 values, reused when one of its class is idle. `max_size` is the
    /// device's buffer-size limit (the class is not rounded past it).
    pub fn take(&self, device: &wgpu::Device, len: usize, max_size: u64) -> PooledBuffer {
        let need = (len as u64 * 4).max(MIN_BYTES).div_ceil(16) * 16;
        let class = size_class(need);
        let class = if class > max_size { need } else { class };
        let reused = self.idle.lock().ok().and_then(|mut idle| {
            let buf = idle.free.get_mut(&class).and_then(Vec::pop)?;
            idle.bytes -= class;
            Some(buf)
        });
        let buffer = reused.unwrap_or_else(|| {
            device.create_buffer(&wgpu::BufferDescriptor { label: Some("tensor"), size: class, usage: USAGE, mapped_at_creation: false })
        });
        PooledBuffer { buffer: Some(buffer), len, pool: self.clone() }
    }

    /// Wrap a buffer created elsewhere (uploads) so it joins the pool when dropped.
    pub fn adopt(&self, buffer: wgpu::Buffer, len: usize) -> PooledBuffer {
        PooledBuffer { buffer: Some(buffer), len, pool: self.clone() }
    }

    fn give_back(&self, buf: wgpu::Buffer) {
        let size = buf.size();
        let Ok(mut idle) = self.idle.lock() else { return };
        if idle.bytes + size > MAX_IDLE_BYTES {
            return; // dropped: wgpu frees it once queued work no longer uses it
        }
        idle.bytes += size;
        idle.free.entry(size).or_default().push(buf);
    }
}

#[cfg(test)]
mod tests {
    use super::size_class;

    #[test]
    fn classes_round_up_by_at_most_a_quarter() {
        assert_eq!(size_class(1), 256);
        assert_eq!(size_class(1024), 1024);
        assert_eq!(size_class(1025), 1280);
        assert_eq!(size_class(1536), 1536);
        for bytes in [300u64, 4097, 50_331_649, 100_000_000] {
            let c = size_class(bytes);
            assert!(c >= bytes && (c - bytes) * 4 <= bytes, "{bytes} -> {c}");
        }
    }
}
