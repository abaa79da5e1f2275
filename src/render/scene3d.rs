//! The 3D view's frame: points and lines drawn offscreen, then composited into egui.
//!
//! How it works: each 3D viewport (keyed by a `view_id`) owns a colour + depth target the size of
//! its rectangle in pixels. In `prepare` the callback uploads the cloud or the segments when their
//! `generation` changed, clears the target, draws points (depth write) then lines (depth test),
//! all on egui's command encoder. In `paint`, a full-viewport triangle copies the target into
//! egui's pass. Rendering offscreen gives the 3D view its own depth buffer whatever egui's pass
//! has, and the same code renders headless for `bench --render`.

use std::collections::HashMap;
use std::sync::Arc;

use wgpu::util::DeviceExt;

use super::colormap;
use super::pipeline::{self, PipelineDesc};
use super::lines::{GpuSegment, LineBuffers, LineRenderer, LineUniforms};
use super::points::{GpuPoint, PointBuffers, PointRenderer, PointStyle, PointUniforms};

/// The offscreen colour format (gamma-encoded like egui's own output).
pub const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
pub const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

/// CPU data with a generation number: the GPU copy is refreshed only when the number changes.
#[derive(Debug)]
pub struct Versioned<T> {
    pub generation: u64,
    pub data: T,
}

impl<T> Versioned<T> {
    pub fn new(data: T) -> Arc<Self> {
        Arc::new(Self { generation: next_generation(), data })
    }
}

/// A process-wide unique, increasing number (generations, and ids of results cached by them).
pub fn next_generation() -> u64 {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
    NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
}

/// What one 3D viewport draws this frame.
#[derive(Clone)]
pub struct Frame3d {
    pub view_id: u64,
    pub size_px: [u32; 2],
    pub pixels_per_point: f32,
    pub view_proj: glam::Mat4,
    pub background: [f32; 3],
    pub points: Arc<Versioned<Vec<GpuPoint>>>,
    pub style: PointStyle,
    pub segments: Arc<Versioned<Vec<GpuSegment>>>,
}

struct Target {
    size: [u32; 2],
    color: wgpu::Texture,
    color_view: wgpu::TextureView,
    depth_view: wgpu::TextureView,
    composite: wgpu::BindGroup,
    points: Option<(u64, PointBuffers)>,
    lines: Option<(u64, LineBuffers)>,
}

/// Long-lived pipelines and per-viewport targets; lives in egui_wgpu's callback resources.
pub struct Scene3dRenderer {
    points: PointRenderer,
    lines: LineRenderer,
    lut: wgpu::Buffer,
    composite: wgpu::RenderPipeline,
    composite_layout: wgpu::BindGroupLayout,
    targets: HashMap<u64, Target>,
}

impl Scene3dRenderer {
    /// `target_format` is the format of the pass the views are composited into.
    pub fn new(device: &wgpu::Device, target_format: wgpu::TextureFormat) -> Self {
        let lut = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("colormap lut"),
            contents: bytemuck::cast_slice(&colormap::lut_all()),
            usage: wgpu::BufferUsages::STORAGE,
        });
        let shader = pipeline::shader(device, "composite.wgsl", include_str!("../../shaders/render/composite.wgsl"));
        let composite_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("composite"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::FRAGMENT,
                ty: wgpu::BindingType::Texture {
                    sample_type: wgpu::TextureSampleType::Float { filterable: false },
                    view_dimension: wgpu::TextureViewDimension::D2,
                    multisampled: false,
                },
                count: None,
            }],
        });
        let composite = pipeline::render_pipeline(
            device,
            &PipelineDesc {
                label: "composite",
                shader: &shader,
                fs_entry: if target_format.is_srgb() { "fs_main_srgb" } else { "fs_main" },
                layout: &composite_layout,
                color: target_format,
                blend: None,
                depth: None,
            },
        );
        Self {
            points: PointRenderer::new(device, COLOR_FORMAT, DEPTH_FORMAT),
            lines: LineRenderer::new(device, COLOR_FORMAT, DEPTH_FORMAT),
            lut,
            composite,
            composite_layout,
            targets: HashMap::new(),
        }
    }

    /// Put the renderer where the paint callbacks find it.
    pub fn install(render_state: &egui_wgpu::RenderState) {
        let renderer = Self::new(&render_state.device, render_state.target_format);
        render_state.renderer.write().callback_resources.insert(renderer);
    }

    fn target(&mut self, device: &wgpu::Device, id: u64, size: [u32; 2]) {
        let size = [size[0].max(1), size[1].max(1)];
        let stale = self.targets.get(&id).is_none_or(|t| t.size != size);
        if stale {
            let extent = wgpu::Extent3d { width: size[0], height: size[1], depth_or_array_layers: 1 };
            let make = |format, usage, label| {
                device.create_texture(&wgpu::TextureDescriptor {
                    label: Some(label),
                    size: extent,
                    mip_level_count: 1,
                    sample_count: 1,
                    dimension: wgpu::TextureDimension::D2,
                    format,
                    usage,
                    view_formats: &[],
                })
            };
            let color = make(
                COLOR_FORMAT,
                wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_SRC,
                "scene3d color",
            );
            let depth = make(DEPTH_FORMAT, wgpu::TextureUsages::RENDER_ATTACHMENT, "scene3d depth");
            let color_view = color.create_view(&Default::default());
            let composite = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("composite"),
                layout: &self.composite_layout,
                entries: &[wgpu::BindGroupEntry { binding: 0, resource: wgpu::BindingResource::TextureView(&color_view) }],
            });
            let old = self.targets.remove(&id);
            let (points, lines) = old.map_or((None, None), |t| (t.points, t.lines));
            let depth_view = depth.create_view(&Default::default());
            self.targets.insert(id, Target { size, color, color_view, depth_view, composite, points, lines });
        }
    }

    /// Encode one frame of a viewport into its offscreen target.
    pub fn encode(&mut self, device: &wgpu::Device, queue: &wgpu::Queue, encoder: &mut wgpu::CommandEncoder, frame: &Frame3d) {
        self.target(device, frame.view_id, frame.size_px);
        let (points_renderer, lines_renderer, lut) = (&self.points, &self.lines, &self.lut);
        let t = self.targets.get_mut(&frame.view_id).expect("created by target()");
        if t.points.as_ref().is_none_or(|(g, _)| *g != frame.points.generation) {
            t.points = Some((frame.points.generation, points_renderer.upload(device, &frame.points.data, lut)));
        }
        if t.lines.as_ref().is_none_or(|(g, _)| *g != frame.segments.generation) {
            t.lines = Some((frame.segments.generation, lines_renderer.upload(device, &frame.segments.data)));
        }
        let viewport = [t.size[0] as f32, t.size[1] as f32];
        let pu = PointUniforms::new(frame.view_proj, viewport, &frame.style, frame.pixels_per_point);
        let lu = LineUniforms { view_proj: frame.view_proj.to_cols_array_2d(), viewport, _pad: [0.0; 2] };
        let [r, g, b] = frame.background;
        let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
            label: Some("scene3d"),
            color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                view: &t.color_view,
                depth_slice: None,
                resolve_target: None,
                ops: wgpu::Operations {
                    load: wgpu::LoadOp::Clear(wgpu::Color { r: r as f64, g: g as f64, b: b as f64, a: 1.0 }),
                    store: wgpu::StoreOp::Store,
                },
            })],
            depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                view: &t.depth_view,
                depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(1.0), store: wgpu::StoreOp::Discard }),
                stencil_ops: None,
            }),
            timestamp_writes: None,
            occlusion_query_set: None,
            multiview_mask: None,
        });
        if let Some((_, pb)) = &t.points {
            points_renderer.draw(queue, &mut pass, pb, &pu);
        }
        if let Some((_, lb)) = &t.lines {
            lines_renderer.draw(queue, &mut pass, lb, &lu);
        }
    }

    /// The colour target of a viewport (for read-back in `bench --render`).
    pub fn color_texture(&self, view_id: u64) -> Option<&wgpu::Texture> {
        self.targets.get(&view_id).map(|t| &t.color)
    }

    fn paint(&self, view_id: u64, pass: &mut wgpu::RenderPass<'static>) {
        if let Some(t) = self.targets.get(&view_id) {
            pass.set_pipeline(&self.composite);
            pass.set_bind_group(0, &t.composite, &[]);
            pass.draw(0..3, 0..1);
        }
    }
}

/// The egui paint callback of a 3D viewport.
pub struct Scene3dCallback(pub Frame3d);

impl egui_wgpu::CallbackTrait for Scene3dCallback {
    fn prepare(
        &self,
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        _screen: &egui_wgpu::ScreenDescriptor,
        encoder: &mut wgpu::CommandEncoder,
        resources: &mut egui_wgpu::CallbackResources,
    ) -> Vec<wgpu::CommandBuffer> {
        if let Some(r) = resources.get_mut::<Scene3dRenderer>() {
            r.encode(device, queue, encoder, &self.0);
        }
        Vec::new()
    }

    fn paint(&self, _info: egui::PaintCallbackInfo, pass: &mut wgpu::RenderPass<'static>, resources: &egui_wgpu::CallbackResources) {
        if let Some(r) = resources.get::<Scene3dRenderer>() {
            r.paint(self.0.view_id, pass);
        }
    }
}
