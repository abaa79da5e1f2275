//! Point cloud renderer.
//!
//! How it works: the points live in one storage buffer (`GpuPoint`, 32 bytes each) uploaded once
//! per prediction; every point is an instance of six vertices, and the vertex shader spans a
//! camera-facing quad of `radius_px` pixels around the projected centre (no vertex buffer). The
//! fragment shader cuts the quad to a disc; depth test and write make the nearest point win.
//! Colour mode, colour map, value range, confidence threshold, per-view visibility, a draw
//! stride (every k-th point while the camera moves) and the frame filter of a sequence (each
//! point carries its frame number and a dynamic flag; "4D" shows static points of every frame
//! and the dynamic points of the current one) are uniforms, so changing them — playing a
//! sequence included — costs one 112-byte write and never a re-upload.

use bytemuck::{Pod, Zeroable};
use serde::{Deserialize, Serialize};
use wgpu::util::DeviceExt;

use super::colormap::Colormap;
use crate::confidence::ConfidenceFilter;
use super::pipeline::{self, PipelineDesc};

/// One point as the shader reads it. Keep in sync with `shaders/render/points.wgsl` (`Point`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, PartialEq)]
pub struct GpuPoint {
    pub pos: [f32; 3],
    /// Raw confidence (1 + exp).
    pub conf: f32,
    /// sRGB r, g, b bytes and the view index (0 or 1) in the top byte.
    pub rgbv: u32,
    /// Dynamic-mask probability in [0, 1], negative when unknown.
    pub mask: f32,
    /// The point's frame in a sequence (0 for a pair).
    pub frame: u32,
    /// Bit 0: a dynamic point of a sequence (the frame filter's "4D" keeps it to its frame).
    pub flags: u32,
}
const _: () = assert!(std::mem::size_of::<GpuPoint>() == 32);

impl GpuPoint {
    pub fn new(pos: [f32; 3], conf: f32, rgb: [u8; 3], view: u8, mask: Option<f32>) -> Self {
        Self { pos, conf, rgbv: u32::from_le_bytes([rgb[0], rgb[1], rgb[2], view]), mask: mask.unwrap_or(-1.0), frame: 0, flags: 0 }
    }

    /// A point of frame `frame` of a sequence, `dynamic` when it moves.
    pub fn in_frame(mut self, frame: u32, dynamic: bool) -> Self {
        self.frame = frame;
        self.flags = dynamic as u32 * FLAG_DYNAMIC;
        self
    }

    pub fn is_dynamic(&self) -> bool {
        self.flags & FLAG_DYNAMIC != 0
    }
    pub fn view(&self) -> u8 {
        (self.rgbv >> 24) as u8
    }
    pub fn rgb(&self) -> [u8; 3] {
        let b = self.rgbv.to_le_bytes();
        [b[0], b[1], b[2]]
    }
}

/// Point budget of the 3D views while the camera moves (every k-th point, [`PointStyle::stride`];
/// the full cloud is drawn once it stops).
pub const MOVING_POINTS: usize = 100_000;

/// [`GpuPoint::flags`]: a dynamic point.
pub const FLAG_DYNAMIC: u32 = 1;

/// Which frames of a sequence are drawn (a pair's points are all frame 0).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum FrameFilter {
    /// Every point.
    #[default]
    All,
    /// Static points of every frame, dynamic points of frame `0` only.
    FourD(u32),
    /// The points of one frame.
    Only(u32),
}

impl FrameFilter {
    fn code(self) -> (u32, u32) {
        match self {
            FrameFilter::All => (0, 0),
            FrameFilter::FourD(f) => (1, f),
            FrameFilter::Only(f) => (2, f),
        }
    }

    /// Whether the filter draws point `p` (the CPU side of the shader's test, for picking).
    pub fn keeps(self, p: &GpuPoint) -> bool {
        match self {
            FrameFilter::All => true,
            FrameFilter::FourD(f) => !p.is_dynamic() || p.frame == f,
            FrameFilter::Only(f) => p.frame == f,
        }
    }
}

/// How points are coloured.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
pub enum ColorMode {
    #[default]
    Rgb,
    View,
    Confidence,
    Depth,
    /// The dynamic mask, when the prediction has one (else RGB).
    Mask,
}

impl ColorMode {
    pub const ALL: [ColorMode; 5] = [ColorMode::Rgb, ColorMode::View, ColorMode::Confidence, ColorMode::Depth, ColorMode::Mask];

    pub fn name(self) -> &'static str {
        match self {
            ColorMode::Rgb => "RGB",
            ColorMode::View => "view",
            ColorMode::Confidence => "confidence",
            ColorMode::Depth => "depth",
            ColorMode::Mask => "dynamic mask",
        }
    }

    fn code(self) -> u32 {
        match self {
            ColorMode::Rgb => 0,
            ColorMode::View => 1,
            ColorMode::Confidence => 2,
            ColorMode::Depth => 3,
            ColorMode::Mask => 4,
        }
    }

    /// Whether the mode shows a value through a colour map (and wants a legend).
    pub fn uses_colormap(self) -> bool {
        matches!(self, ColorMode::Confidence | ColorMode::Depth)
    }
}

/// Per-frame look of the points.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PointStyle {
    pub radius_px: f32,
    /// The points drawn, picked and exported.
    pub confidence: ConfidenceFilter,
    pub color_mode: ColorMode,
    pub colormap: Colormap,
    /// The value range the colour map spans (confidence or depth).
    pub value_range: (f32, f32),
    pub show_view: [bool; 2],
    /// Draw every `stride`-th point (1 = all); the 3D view raises it while the camera moves.
    pub stride: u32,
    pub frames: FrameFilter,
}

impl PointStyle {
    /// Whether point `p` is drawn (threshold, view toggles, frame filter), as the shader decides.
    pub fn shows(&self, p: &GpuPoint) -> bool {
        self.confidence.keeps(p.conf) && self.show_view[p.view() as usize & 1] && self.frames.keeps(p)
    }
}

/// Keep in sync with `shaders/render/points.wgsl` (`Uniforms`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct PointUniforms {
    pub view_proj: [[f32; 4]; 4],
    pub viewport: [f32; 2],
    pub radius_px: f32,
    /// Points with `conf > conf_bound` are drawn ([`ConfidenceFilter::bound`]).
    pub conf_bound: f32,
    pub color_mode: u32,
    pub colormap: u32,
    pub value_min: f32,
    pub value_max: f32,
    pub view_mask: u32,
    pub stride: u32,
    /// 0 every point, 1 "4D" (dynamic points of `frame` only), 2 the points of `frame` only.
    pub frame_mode: u32,
    pub frame: u32,
}
const _: () = assert!(std::mem::size_of::<PointUniforms>() == 112);

impl PointUniforms {
    pub fn new(view_proj: glam::Mat4, viewport: [f32; 2], style: &PointStyle, pixels_per_point: f32) -> Self {
        Self {
            view_proj: view_proj.to_cols_array_2d(),
            viewport,
            radius_px: style.radius_px * pixels_per_point,
            conf_bound: style.confidence.bound(),
            color_mode: style.color_mode.code(),
            colormap: style.colormap.index(),
            value_min: style.value_range.0,
            value_max: style.value_range.1,
            view_mask: style.show_view[0] as u32 | (style.show_view[1] as u32) << 1,
            stride: style.stride.max(1),
            frame_mode: style.frames.code().0,
            frame: style.frames.code().1,
        }
    }
}

/// The pipeline (long-lived, one per target format).
pub struct PointRenderer {
    pipeline: wgpu::RenderPipeline,
    layout: wgpu::BindGroupLayout,
}

/// A cloud on the GPU with its uniform buffer and bind group.
pub struct PointBuffers {
    uniforms: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
    count: u32,
}

impl PointRenderer {
    pub fn new(device: &wgpu::Device, color: wgpu::TextureFormat, depth: wgpu::TextureFormat) -> Self {
        let shader = pipeline::shader(device, "points.wgsl", include_str!("../../shaders/render/points.wgsl"));
        // Bindings 1 and 2: the points and the colour-map LUT.
        let layout = pipeline::uniform_and_storage_layout(device, "points", 2);
        let pipeline = pipeline::render_pipeline(
            device,
            &PipelineDesc {
                label: "points",
                shader: &shader,
                fs_entry: "fs_main",
                layout: &layout,
                color,
                blend: None,
                depth: Some(pipeline::depth_test(depth, true, wgpu::CompareFunction::Less)),
            },
        );
        Self { pipeline, layout }
    }

    /// Upload a cloud (`lut` = [`super::colormap::lut_all`] on the GPU).
    pub fn upload(&self, device: &wgpu::Device, points: &[GpuPoint], lut: &wgpu::Buffer) -> PointBuffers {
        // An empty storage binding is invalid: keep one hidden point.
        let hidden = [GpuPoint::new([0.0; 3], f32::NEG_INFINITY, [0; 3], 0, None)];
        let data: &[GpuPoint] = if points.is_empty() { &hidden } else { points };
        let storage = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("points"),
            contents: bytemuck::cast_slice(data),
            usage: wgpu::BufferUsages::STORAGE,
        });
        let (uniforms, bind_group) = pipeline::uniform_bind_group::<PointUniforms>(device, "points", &self.layout, &[&storage, lut]);
        PointBuffers { uniforms, bind_group, count: points.len() as u32 }
    }

    pub fn draw(&self, queue: &wgpu::Queue, pass: &mut wgpu::RenderPass<'_>, buffers: &PointBuffers, uniforms: &PointUniforms) {
        if buffers.count == 0 {
            return;
        }
        queue.write_buffer(&buffers.uniforms, 0, bytemuck::bytes_of(uniforms));
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &buffers.bind_group, &[]);
        pass.draw(0..6, 0..buffers.count.div_ceil(uniforms.stride.max(1)));
    }
}
