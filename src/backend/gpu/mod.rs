//! wgpu compute backend: our WGSL kernels from `shaders/`.
