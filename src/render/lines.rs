//! Line segment renderer (3D correspondences, camera frusta, the query marker).
//!
//! How it works: segments live in a storage buffer (`GpuSegment`, 32 bytes); each is an instance
//! of six vertices that the vertex shader spans into a quad `width_px` wide across the projected
//! segment. Lines are alpha-blended, depth-tested against the points and do not write depth, so
//! crossing lines never cut each other.

use bytemuck::{Pod, Zeroable};
use wgpu::util::DeviceExt;

use super::pipeline::{self, PipelineDesc};

/// Keep in sync with `shaders/render/lines.wgsl` (`Segment`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, PartialEq)]
pub struct GpuSegment {
    pub a: [f32; 3],
    pub width_px: f32,
    pub b: [f32; 3],
    /// RGBA8 (sRGB), `0xAABBGGRR`.
    pub rgba: u32,
}
const _: () = assert!(std::mem::size_of::<GpuSegment>() == 32);

impl GpuSegment {
    pub fn new(a: [f32; 3], b: [f32; 3], width_px: f32, rgba: [u8; 4]) -> Self {
        Self { a, width_px, b, rgba: u32::from_le_bytes(rgba) }
    }
}

/// Keep in sync with `shaders/render/lines.wgsl` (`Uniforms`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct LineUniforms {
    pub view_proj: [[f32; 4]; 4],
    pub viewport: [f32; 2],
    pub _pad: [f32; 2],
}
const _: () = assert!(std::mem::size_of::<LineUniforms>() == 80);

pub struct LineRenderer {
    pipeline: wgpu::RenderPipeline,
    layout: wgpu::BindGroupLayout,
}

pub struct LineBuffers {
    uniforms: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
    count: u32,
}

impl LineRenderer {
    pub fn new(device: &wgpu::Device, color: wgpu::TextureFormat, depth: wgpu::TextureFormat) -> Self {
        let shader = pipeline::shader(device, "lines.wgsl", include_str!("../../shaders/render/lines.wgsl"));
        let layout = pipeline::uniform_and_storage_layout(device, "lines", 1);
        let pipeline = pipeline::render_pipeline(
            device,
            &PipelineDesc {
                label: "lines",
                shader: &shader,
                fs_entry: "fs_main",
                layout: &layout,
                color,
                blend: Some(wgpu::BlendState::ALPHA_BLENDING),
                depth: Some(pipeline::depth_test(depth, false, wgpu::CompareFunction::LessEqual)),
            },
        );
        Self { pipeline, layout }
    }

    pub fn upload(&self, device: &wgpu::Device, segments: &[GpuSegment]) -> LineBuffers {
        // An empty storage binding is invalid: keep one zero-width segment.
        let placeholder = [GpuSegment::new([0.0; 3], [0.0; 3], 0.0, [0; 4])];
        let data: &[GpuSegment] = if segments.is_empty() { &placeholder } else { segments };
        let storage = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("segments"),
            contents: bytemuck::cast_slice(data),
            usage: wgpu::BufferUsages::STORAGE,
        });
        let (uniforms, bind_group) = pipeline::uniform_bind_group::<LineUniforms>(device, "lines", &self.layout, &[&storage]);
        LineBuffers { uniforms, bind_group, count: segments.len() as u32 }
    }

    pub fn draw(&self, queue: &wgpu::Queue, pass: &mut wgpu::RenderPass<'_>, buffers: &LineBuffers, uniforms: &LineUniforms) {
        if buffers.count == 0 {
            return;
        }
        queue.write_buffer(&buffers.uniforms, 0, bytemuck::bytes_of(uniforms));
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &buffers.bind_group, &[]);
        pass.draw(0..6, 0..buffers.count);
    }
}
