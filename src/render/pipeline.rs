//! The wgpu setup the renderers share.
//!
//! How it works: every renderer here draws without vertex buffers. The vertex shader builds its
//! quad or triangle from `vertex_index`, and per-instance data comes from storage buffers. So a
//! pipeline is a shader with `vs_main` and a fragment entry, one bind group, one colour target,
//! and an optional depth test. The points and lines bind one uniform buffer at binding 0 and
//! read-only storage buffers after it.

/// `vs_main` + `fs_entry` of `shader` into one colour target, with `layout` as group 0.
pub struct PipelineDesc<'a> {
    pub label: &'a str,
    pub shader: &'a wgpu::ShaderModule,
    pub fs_entry: &'a str,
    pub layout: &'a wgpu::BindGroupLayout,
    pub color: wgpu::TextureFormat,
    pub blend: Option<wgpu::BlendState>,
    pub depth: Option<wgpu::DepthStencilState>,
}

pub fn shader(device: &wgpu::Device, label: &str, source: &'static str) -> wgpu::ShaderModule {
    device.create_shader_module(wgpu::ShaderModuleDescriptor { label: Some(label), source: wgpu::ShaderSource::Wgsl(source.into()) })
}

pub fn render_pipeline(device: &wgpu::Device, d: &PipelineDesc<'_>) -> wgpu::RenderPipeline {
    let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some(d.label),
        bind_group_layouts: &[Some(d.layout)],
        immediate_size: 0,
    });
    device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
        label: Some(d.label),
        layout: Some(&pipeline_layout),
        vertex: wgpu::VertexState {
            module: d.shader,
            entry_point: Some("vs_main"),
            compilation_options: Default::default(),
            buffers: &[],
        },
        fragment: Some(wgpu::FragmentState {
            module: d.shader,
            entry_point: Some(d.fs_entry),
            compilation_options: Default::default(),
            targets: &[Some(wgpu::ColorTargetState { format: d.color, blend: d.blend, write_mask: wgpu::ColorWrites::ALL })],
        }),
        primitive: wgpu::PrimitiveState::default(),
        depth_stencil: d.depth.clone(),
        multisample: wgpu::MultisampleState::default(),
        multiview_mask: None,
        cache: None,
    })
}

/// A depth test against `format`, writing depth or not.
pub fn depth_test(format: wgpu::TextureFormat, write: bool, compare: wgpu::CompareFunction) -> wgpu::DepthStencilState {
    wgpu::DepthStencilState {
        format,
        depth_write_enabled: Some(write),
        depth_compare: Some(compare),
        stencil: Default::default(),
        bias: Default::default(),
    }
}

/// Binding 0: a uniform buffer; bindings 1..=`storages`: read-only storage buffers (vertex stage).
pub fn uniform_and_storage_layout(device: &wgpu::Device, label: &str, storages: u32) -> wgpu::BindGroupLayout {
    let buffer = |binding, ty| wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::VERTEX,
        ty: wgpu::BindingType::Buffer { ty, has_dynamic_offset: false, min_binding_size: None },
        count: None,
    };
    let entries: Vec<_> = std::iter::once(buffer(0, wgpu::BufferBindingType::Uniform))
        .chain((1..=storages).map(|b| buffer(b, wgpu::BufferBindingType::Storage { read_only: true })))
        .collect();
    device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor { label: Some(label), entries: &entries })
}

/// A uniform buffer of `T` (written each frame) and the bind group of it and `storages`.
pub fn uniform_bind_group<T>(
    device: &wgpu::Device,
    label: &str,
    layout: &wgpu::BindGroupLayout,
    storages: &[&wgpu::Buffer],
) -> (wgpu::Buffer, wgpu::BindGroup) {
    let uniforms = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: std::mem::size_of::<T>() as u64,
        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let entries: Vec<_> = std::iter::once(wgpu::BindGroupEntry { binding: 0, resource: uniforms.as_entire_binding() })
        .chain(storages.iter().zip(1..).map(|(b, binding)| wgpu::BindGroupEntry { binding, resource: b.as_entire_binding() }))
        .collect();
    let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor { label: Some(label), layout, entries: &entries });
    (uniforms, bind_group)
}
