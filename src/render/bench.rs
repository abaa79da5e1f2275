//! `d2viz bench --render`: the 3D view's frame time at a given point count, headless.
//!
//! How it works: a device without a surface, the same [`Scene3dRenderer`] the app uses, a
//! deterministic cloud (a wavy sheet like a depth map), and `frames` orbiting frames at
//! 1280×800, each submitted and waited for, so the time is what a frame really costs the adapter;
//! once with every point (a still frame) and once with the view's moving-camera stride.

use std::time::Instant;

use super::camera::{Bounds, OrbitCamera};
use super::colormap::Colormap;
use super::lines::GpuSegment;
use super::points::{ColorMode, GpuPoint, MOVING_POINTS, PointStyle};
use super::scene3d::{Frame3d, Scene3dRenderer, Versioned, COLOR_FORMAT};
use crate::error::{Error, Result};

/// A device for offscreen rendering (no display needed).
pub fn headless_device() -> Result<(wgpu::Adapter, wgpu::Device, wgpu::Queue)> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions::default()))
        .map_err(|e| Error::Gpu(format!("no adapter: {e}")))?;
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor::default()))
        .map_err(|e| Error::Gpu(format!("request_device: {e}")))?;
    Ok((adapter, device, queue))
}

/// A `w × h` sheet of points with depth ripples, coloured like an image.
pub fn synthetic_cloud(n: usize) -> Vec<GpuPoint> {
    let w = ((n as f32 * 4.0 / 3.0).sqrt().ceil() as usize).max(1);
    (0..n)
        .map(|i| {
            let (x, y) = ((i % w) as f32 / w as f32, (i / w) as f32 / w as f32 * 4.0 / 3.0);
            let z = 2.0 + 0.3 * (x * 12.0).sin() * (y * 9.0).cos();
            let rgb = [(x * 255.0) as u8, (y * 190.0) as u8, 128];
            GpuPoint::new([(x - 0.5) * z, (y - 0.5) * z * 0.75, z], 1.0 + 10.0 * x, rgb, (i * 2 / n.max(1)) as u8, None)
        })
        .collect()
}

pub fn bench_render(points: usize, frames: usize) -> Result<String> {
    let (adapter, device, queue) = headless_device()?;
    let info = adapter.get_info();
    let mut renderer = Scene3dRenderer::new(&device, COLOR_FORMAT);
    let cloud = Versioned::new(synthetic_cloud(points));
    let segments = Versioned::new(Vec::<GpuSegment>::new());
    let bounds = Bounds { center: glam::Vec3::new(0.0, 0.0, 2.0), radius: 1.2 };
    let style = PointStyle {
        radius_px: 1.5,
        confidence: crate::confidence::ConfidenceFilter::DEFAULT,
        color_mode: ColorMode::Rgb,
        colormap: Colormap::Turbo,
        value_range: (0.0, 1.0),
        show_view: [true, true],
        stride: 1,
        frames: Default::default(),
    };
    let size = [1280u32, 800u32];
    let frame_at = |i: usize, stride: u32| {
        let cam = OrbitCamera::looking_at(bounds, i as f32 * 2.0, 15.0, 2.5);
        Frame3d {
            view_id: 0,
            size_px: size,
            pixels_per_point: 1.0,
            view_proj: cam.view_proj(size[0] as f32 / size[1] as f32),
            background: [0.1, 0.1, 0.1],
            points: cloud.clone(),
            style: PointStyle { stride, ..style },
            segments: segments.clone(),
        }
    };
    let mut render = |i: usize, stride: u32| -> Result<f64> {
        let t = Instant::now();
        let mut enc = device.create_command_encoder(&Default::default());
        renderer.encode(&device, &queue, &mut enc, &frame_at(i, stride));
        queue.submit([enc.finish()]);
        device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| Error::Gpu(e.to_string()))?;
        Ok(t.elapsed().as_secs_f64() * 1e3)
    };
    // The first frame uploads the cloud and compiles pipelines: reported apart.
    let first = render(0, 1)?;
    let mut stats = |stride: u32| -> Result<(f64, f64)> {
        let mut t: Vec<f64> = (1..=frames.max(1)).map(|i| render(i, stride)).collect::<Result<_>>()?;
        t.sort_by(f64::total_cmp);
        Ok((t[t.len() / 2], t.iter().sum::<f64>() / t.len() as f64))
    };
    let (median, mean) = stats(1)?;
    let moving_stride = (points / MOVING_POINTS).max(1) as u32;
    let (m_median, m_mean) = stats(moving_stride)?;
    Ok(format!(
        "render: {points} points, {}x{} px, adapter {} ({:?}, {:?})\n\
         render: first frame (upload) {first:.1} ms\n\
         render: still frame (all points): median {median:.1} ms, mean {mean:.1} ms ({:.1} fps) over {frames} frames\n\
         render: moving frame (every {moving_stride}th point, <= {MOVING_POINTS}): median {m_median:.1} ms, mean {m_mean:.1} ms ({:.1} fps)\n",
        size[0],
        size[1],
        info.name,
        info.backend,
        info.device_type,
        1e3 / median,
        1e3 / m_median
    ))
}
