//! Adapter selection and device creation.
//!
//! Hardware adapters (discrete before integrated before virtual) are preferred over software
//! ones (lavapipe, SwiftShader, WARP), and Vulkan/Metal/DX12 over GL. The device is requested
//! with the adapter's own limits, so large activations can use the full storage-binding size
//! the driver offers rather than WebGPU's conservative defaults.

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Arc, Mutex};

use crate::error::{Error, Result};

/// Which kernel shape to use: CPU-type adapters (lavapipe) run register-blocked kernels that read
/// straight from global memory (workgroup barriers are expensive there), real GPUs run
/// shared-memory tiled kernels. Either runs anywhere: [`force_kernels`] or
/// `D2VIZ_GPU_KERNELS=register|tiled` overrides the adapter's choice (parity runs both).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum KernelStyle {
    Register,
    Tiled,
}

impl KernelStyle {
    pub fn name(self) -> &'static str {
        match self {
            KernelStyle::Register => "register",
            KernelStyle::Tiled => "tiled",
        }
    }
}

/// The process-wide override: 0 none, else `1 + style`.
static FORCED: AtomicU8 = AtomicU8::new(0);

/// Make every GPU backend created from now on use `style` (`None`: back to the environment
/// variable, then the adapter type). Thread-safe, unlike setting the variable at run time.
pub fn force_kernels(style: Option<KernelStyle>) {
    FORCED.store(style.map_or(0, |s| 1 + s as u8), Ordering::SeqCst);
}

/// The forced style: [`force_kernels`], else `D2VIZ_GPU_KERNELS`.
fn forced_style() -> Result<Option<KernelStyle>> {
    match FORCED.load(Ordering::SeqCst) {
        1 => return Ok(Some(KernelStyle::Register)),
        2 => return Ok(Some(KernelStyle::Tiled)),
        _ => {}
    }
    match std::env::var("D2VIZ_GPU_KERNELS").ok().filter(|v| !v.is_empty()) {
        None => Ok(None),
        Some(v) => <KernelStyle as clap::ValueEnum>::from_str(&v, true)
            .map(Some)
            .map_err(|_| Error::Gpu(format!("D2VIZ_GPU_KERNELS={v}: expected `register` or `tiled`"))),
    }
}

/// How the backend should pick its adapter and kernels.
#[derive(Clone, Copy, Debug, Default)]
pub struct GpuOptions {
    /// Accept software adapters (lavapipe) when no hardware adapter exists.
    pub allow_software: bool,
    /// Force a kernel style instead of picking it from the adapter type (before [`force_kernels`]).
    pub kernels: Option<KernelStyle>,
}

/// A device with its queue, limits and the first error the driver reported.
pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    pub style: KernelStyle,
    /// Set by wgpu's uncaptured-error and device-lost callbacks; read after every submit.
    errors: Arc<Mutex<Option<String>>>,
}

pub fn is_software(info: &wgpu::AdapterInfo) -> bool {
    let name = info.name.to_lowercase();
    info.device_type == wgpu::DeviceType::Cpu
        || ["llvmpipe", "lavapipe", "softpipe", "swiftshader", "basic render"].iter().any(|s| name.contains(s))
}

fn rank(info: &wgpu::AdapterInfo) -> (u8, u8) {
    let kind = match info.device_type {
        _ if is_software(info) => 0,
        wgpu::DeviceType::DiscreteGpu => 4,
        wgpu::DeviceType::IntegratedGpu => 3,
        wgpu::DeviceType::VirtualGpu => 2,
        _ => 1,
    };
    let api = match info.backend {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 1,
        _ => 0,
    };
    (kind, api)
}

/// Storage buffers bound by our widest kernel (matmul: a, b, bias, residual, out).
const STORAGE_BUFFERS_NEEDED: u32 = 5;

fn usable(adapter: &wgpu::Adapter) -> bool {
    let caps = adapter.get_downlevel_capabilities();
    caps.flags.contains(wgpu::DownlevelFlags::COMPUTE_SHADERS)
        && adapter.limits().max_storage_buffers_per_shader_stage >= STORAGE_BUFFERS_NEEDED
}

impl Gpu {
    pub fn new(opts: GpuOptions) -> Result<Self> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        let seen: Vec<String> = adapters.iter().map(|a| describe(&a.get_info())).collect();
        let adapter = adapters
            .into_iter()
            .filter(|a| usable(a) && (opts.allow_software || !is_software(&a.get_info())))
            .max_by_key(|a| rank(&a.get_info()))
            .ok_or_else(|| {
                let what = if opts.allow_software { "compute-capable" } else { "hardware" };
                let found = if seen.is_empty() { "none".to_string() } else { seen.join("; ") };
                Error::Gpu(format!("no {what} GPU adapter found (adapters seen: {found})"))
            })?;
        let info = adapter.get_info();
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("d2viz compute"),
            required_features: wgpu::Features::empty(),
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .map_err(|e| Error::Gpu(format!("cannot open a device on {}: {e}", describe(&info))))?;
        let errors = Arc::new(Mutex::new(None::<String>));
        let sink = errors.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            let msg = match &e {
                wgpu::Error::OutOfMemory { .. } => "out of GPU memory".to_string(),
                other => other.to_string(),
            };
            record(&sink, msg);
        }));
        let sink = errors.clone();
        device.set_device_lost_callback(move |reason, msg| record(&sink, format!("device lost ({reason:?}): {msg}")));
        let by_adapter = if is_software(&info) { KernelStyle::Register } else { KernelStyle::Tiled };
        let style = opts.kernels.or(forced_style()?).unwrap_or(by_adapter);
        Ok(Self { device, queue, info, limits, style, errors })
    }

    /// The first error the driver reported since the last check, as `Error::Gpu`.
    pub fn check(&self) -> Result<()> {
        match self.errors.lock().map(|mut e| e.take()) {
            Ok(None) => Ok(()),
            Ok(Some(msg)) => Err(Error::Gpu(msg)),
            Err(_) => Err(Error::Gpu("error state poisoned by a panic".into())),
        }
    }
}

fn record(sink: &Mutex<Option<String>>, msg: String) {
    if let Ok(mut slot) = sink.lock() {
        slot.get_or_insert(msg);
    }
}

pub fn describe(info: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type)
}
