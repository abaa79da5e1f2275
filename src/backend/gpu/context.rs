//! The device-side machinery every op uses: pipelines (compiled once per kernel and constant set),
//! tensor allocation checked against the adapter's limits, and dispatch batching.
//!
//! Ops record dispatches into a batch; a batch is submitted as one command buffer when it is
//! full, before a download, or on `sync`. Each dispatch's parameters take a 256-byte slot of one
//! uniform arena that is written with `queue.write_buffer` just before its batch is submitted
//! (queue order makes reusing the arena for the next batch safe). Every shader binds its
//! parameters at `@binding(0)` and its storage buffers at `@binding(1..)`, in the order the
//! kernel's [`Access`] list gives.

use std::collections::HashMap;
use std::num::NonZeroU64;
use std::sync::{Arc, Mutex, MutexGuard};

use super::device::{Gpu, KernelStyle};
use super::pool::{Pool, PooledBuffer, USAGE, size_class};
use crate::error::{Error, Result};

/// Dispatches per submitted command buffer.
const MAX_BATCH: usize = 256;
/// Threads per workgroup of our 1-d kernels.
pub const WG_1D: u32 = 256;
/// The override constants of a 1-d kernel: its workgroup size `WG`.
pub const CONSTANTS_1D: &[(&str, f64)] = &[("WG", WG_1D as f64)];

#[derive(Clone, Copy, PartialEq, Eq)]
pub enum Access {
    Read,
    Write,
}

/// A compute pipeline with its bind-group layout.
pub struct Kernel {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    storage: usize,
}

/// Which WGSL file, entry point and override constants make a kernel.
pub struct KernelDesc<'a> {
    pub file: &'static str,
    pub source: &'static str,
    pub entry: &'static str,
    pub access: &'static [Access],
    pub constants: &'a [(&'static str, f64)],
}

struct Dispatch {
    pipeline: wgpu::ComputePipeline,
    bind_group: wgpu::BindGroup,
    groups: [u32; 3],
}

#[derive(Default)]
struct Batch {
    dispatches: Vec<Dispatch>,
    params: Vec<u8>,
}

pub struct Context {
    pub gpu: Gpu,
    pool: Pool,
    arena: wgpu::Buffer,
    slot: u64,
    /// Bound where an optional input (bias, residual) is absent.
    dummy: wgpu::Buffer,
    batch: Mutex<Batch>,
    modules: Mutex<HashMap<&'static str, wgpu::ShaderModule>>,
    kernels: Mutex<HashMap<String, Arc<Kernel>>>,
}

/// A tensor's storage: `len` f32 values in a pooled buffer.
pub type Storage = Arc<PooledBuffer>;

fn lock<T>(m: &Mutex<T>) -> Result<MutexGuard<'_, T>> {
    m.lock().map_err(|_| Error::Gpu("backend state poisoned by an earlier panic".into()))
}

impl Context {
    pub fn new(gpu: Gpu) -> Result<Self> {
        let slot = (gpu.limits.min_uniform_buffer_offset_alignment as u64).max(256);
        let device = &gpu.device;
        let arena = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("params arena"),
            size: slot * MAX_BATCH as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let dummy = device.create_buffer(&wgpu::BufferDescriptor { label: Some("absent input"), size: 16, usage: USAGE, mapped_at_creation: false });
        gpu.check()?;
        Ok(Self {
            gpu,
            pool: Pool::default(),
            arena,
            slot,
            dummy,
            batch: Mutex::default(),
            modules: Mutex::default(),
            kernels: Mutex::default(),
        })
    }

    pub fn style(&self) -> KernelStyle {
        self.gpu.style
    }

    /// The largest tensor (in f32 values) one binding can hold on this adapter.
    pub fn max_binding_values(&self) -> usize {
        let bytes = self.gpu.limits.max_storage_buffer_binding_size.min(self.gpu.limits.max_buffer_size);
        (bytes / 4) as usize
    }

    fn check_size(&self, what: &str, len: usize) -> Result<()> {
        let max = self.max_binding_values();
        if len > max {
            return Err(Error::Gpu(format!(
                "{what} needs {:.1} MiB, more than this adapter's largest storage binding ({:.1} MiB)",
                len as f64 * 4.0 / (1 << 20) as f64,
                max as f64 * 4.0 / (1 << 20) as f64
            )));
        }
        Ok(())
    }

    /// Uninitialised storage for `len` values.
    pub fn alloc(&self, what: &str, len: usize) -> Result<Storage> {
        self.check_size(what, len)?;
        let buf = self.pool.take(&self.gpu.device, len, self.gpu.limits.max_buffer_size);
        self.gpu.check()?;
        Ok(Arc::new(buf))
    }

    /// Storage holding `data`, written through a buffer mapped at creation (never a pooled
    /// buffer that queued work might still read).
    pub fn upload(&self, data: &[f32]) -> Result<Storage> {
        self.check_size("upload", data.len())?;
        let need = (data.len() as u64 * 4).max(256).div_ceil(16) * 16;
        let size = size_class(need);
        let size = if size > self.gpu.limits.max_buffer_size { need } else { size };
        let buffer = self.gpu.device.create_buffer(&wgpu::BufferDescriptor { label: Some("tensor"), size, usage: USAGE, mapped_at_creation: true });
        self.gpu.check()?;
        if !data.is_empty() {
            let mut view = buffer.slice(..data.len() as u64 * 4).get_mapped_range_mut().map_err(|e| Error::Gpu(format!("upload: {e}")))?;
            view.copy_from_slice(bytemuck::cast_slice(data));
        }
        buffer.unmap();
        Ok(Arc::new(self.pool.adopt(buffer, data.len())))
    }

    /// The pipeline for `desc`, compiled on first use.
    pub fn kernel(&self, desc: &KernelDesc<'_>) -> Result<Arc<Kernel>> {
        let key = format!("{}:{}{:?}", desc.file, desc.entry, desc.constants);
        if let Some(k) = lock(&self.kernels)?.get(&key) {
            return Ok(k.clone());
        }
        let device = &self.gpu.device;
        let module = {
            let mut modules = lock(&self.modules)?;
            modules
                .entry(desc.file)
                .or_insert_with(|| {
                    let source = wgpu::ShaderModuleDescriptor { label: Some(desc.file), source: wgpu::ShaderSource::Wgsl(desc.source.into()) };
                    // Without naga's per-access bounds checks: they made the register kernels 5×
                    // slower on lavapipe. SAFETY: every index our kernels form is in range by
                    // construction — loads clamp or guard their coordinates, stores are guarded,
                    // and the host validates shapes and operand extents against the bound
                    // buffers before recording (`check_extent`, the ops' shape checks).
                    let checks = wgpu::ShaderRuntimeChecks { bounds_checks: false, ..wgpu::ShaderRuntimeChecks::checked() };
                    unsafe { device.create_shader_module_trusted(source, checks) }
                })
                .clone()
        };
        let mut entries = vec![wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer { ty: wgpu::BufferBindingType::Uniform, has_dynamic_offset: false, min_binding_size: None },
            count: None,
        }];
        for (i, a) in desc.access.iter().enumerate() {
            entries.push(wgpu::BindGroupLayoutEntry {
                binding: i as u32 + 1,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage { read_only: *a == Access::Read },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            });
        }
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor { label: Some(desc.entry), entries: &entries });
        let pipeline_layout =
            device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor { label: Some(desc.entry), bind_group_layouts: &[Some(&layout)], immediate_size: 0 });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(desc.entry),
            layout: Some(&pipeline_layout),
            module: &module,
            entry_point: Some(desc.entry),
            compilation_options: wgpu::PipelineCompilationOptions { constants: desc.constants, zero_initialize_workgroup_memory: false },
            cache: None,
        });
        self.gpu.check().map_err(|e| Error::Gpu(format!("compiling {} `{}`: {e}", desc.file, desc.entry)))?;
        let k = Arc::new(Kernel { pipeline, layout, storage: desc.access.len() });
        lock(&self.kernels)?.insert(key, k.clone());
        Ok(k)
    }

    /// Record one dispatch; `buffers` follow the kernel's access list (`None` = absent input).
    pub fn dispatch<P: bytemuck::Pod>(&self, kernel: &Kernel, params: &P, buffers: &[Option<&Storage>], groups: [u32; 3]) -> Result<()> {
        debug_assert_eq!(buffers.len(), kernel.storage);
        let max = self.gpu.limits.max_compute_workgroups_per_dimension;
        if groups.contains(&0) {
            return Ok(());
        }
        if groups.iter().any(|&g| g > max) {
            return Err(Error::Gpu(format!("dispatch of {groups:?} workgroups exceeds this adapter's limit of {max} per dimension")));
        }
        let mut batch = lock(&self.batch)?;
        if batch.dispatches.len() == MAX_BATCH {
            self.submit(&mut batch)?;
        }
        let offset = batch.dispatches.len() as u64 * self.slot;
        let bytes = bytemuck::bytes_of(params);
        batch.params.resize(offset as usize, 0);
        batch.params.extend_from_slice(bytes);
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding { buffer: &self.arena, offset, size: NonZeroU64::new(bytes.len() as u64) }),
        }];
        for (i, b) in buffers.iter().enumerate() {
            let (buffer, size) = match b {
                Some(s) => (s.buffer(), s.bytes()),
                None => (&self.dummy, 16),
            };
            entries.push(wgpu::BindGroupEntry {
                binding: i as u32 + 1,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding { buffer, offset: 0, size: NonZeroU64::new(size) }),
            });
        }
        let bind_group = self.gpu.device.create_bind_group(&wgpu::BindGroupDescriptor { label: None, layout: &kernel.layout, entries: &entries });
        batch.dispatches.push(Dispatch { pipeline: kernel.pipeline.clone(), bind_group, groups });
        Ok(())
    }

    fn submit(&self, batch: &mut Batch) -> Result<()> {
        if batch.dispatches.is_empty() {
            return Ok(());
        }
        self.gpu.queue.write_buffer(&self.arena, 0, &batch.params);
        let mut encoder = self.gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("ops") });
        {
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("ops"), timestamp_writes: None });
            for d in &batch.dispatches {
                pass.set_pipeline(&d.pipeline);
                pass.set_bind_group(0, &d.bind_group, &[]);
                pass.dispatch_workgroups(d.groups[0], d.groups[1], d.groups[2]);
            }
        }
        self.gpu.queue.submit([encoder.finish()]);
        batch.dispatches.clear();
        batch.params.clear();
        self.gpu.check()
    }

    /// Submit what is recorded (without waiting).
    pub fn flush(&self) -> Result<()> {
        self.submit(&mut *lock(&self.batch)?)
    }

    fn wait(&self) -> Result<()> {
        self.gpu.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| Error::Gpu(format!("waiting for the device: {e}")))?;
        self.gpu.check()
    }

    /// Submit and wait until the device is idle.
    pub fn sync(&self) -> Result<()> {
        self.flush()?;
        self.wait()
    }

    /// Copy `len` values back to the host (submits pending work first).
    pub fn read(&self, s: &Storage) -> Result<Vec<f32>> {
        let bytes = s.len as u64 * 4;
        if bytes == 0 {
            return Ok(Vec::new());
        }
        let staging = self.gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("download"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        self.gpu.check()?;
        {
            let mut batch = lock(&self.batch)?;
            self.submit(&mut batch)?;
            let mut encoder = self.gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("download") });
            encoder.copy_buffer_to_buffer(s.buffer(), 0, &staging, 0, bytes);
            self.gpu.queue.submit([encoder.finish()]);
        }
        let (tx, rx) = std::sync::mpsc::channel();
        staging.slice(..).map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.wait()?;
        rx.recv()
            .map_err(|_| Error::Gpu("download: the map callback never ran".into()))?
            .map_err(|e| Error::Gpu(format!("download: mapping failed: {e}")))?;
        let out = {
            let view = staging.slice(..).get_mapped_range().map_err(|e| Error::Gpu(format!("download: {e}")))?;
            bytemuck::cast_slice::<u8, f32>(&view).to_vec()
        };
        staging.unmap();
        Ok(out)
    }
}

/// Errors unless values `0..=last` of `what` lie inside `s` (kept cheap: one comparison per
/// operand, so an indexing mistake becomes an error instead of an out-of-bounds shader access).
pub fn check_extent(what: &str, s: &Storage, last: usize) -> Result<()> {
    if last >= s.len {
        return Err(Error::Gpu(format!("internal error: {what} reaches value {last} of a {}-value buffer", s.len)));
    }
    Ok(())
}

/// Workgroups for `count` threads of a 1-d kernel, folded into y past the x limit; the shader
/// recovers the index as `(wid.y * nwg.x + wid.x) * WG + lid.x`.
pub fn groups_1d(count: usize, max_per_dim: u32) -> [u32; 3] {
    let groups = count.div_ceil(WG_1D as usize) as u64;
    if groups <= max_per_dim as u64 {
        [groups as u32, 1, 1]
    } else {
        let y = groups.div_ceil(max_per_dim as u64);
        [groups.div_ceil(y) as u32, y as u32, 1]
    }
}

