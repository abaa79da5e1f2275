//! Our wgpu renderers (points, lines, images, heatmaps), drawn as egui_wgpu paint callbacks.
