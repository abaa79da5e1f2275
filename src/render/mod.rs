//! Our wgpu renderers, drawn as egui_wgpu paint callbacks: points and lines in an offscreen 3D
//! frame ([`scene3d`]), colour maps shared by the GPU and CPU paths, the orbit camera, and the
//! headless render benchmark. The 2D views draw images and heatmaps as egui textures coloured
//! with [`colormap`] (egui already blits textures exactly; a second path would add nothing).

pub mod bench;
pub mod camera;
pub mod colormap;
pub mod lines;
pub mod pipeline;
pub mod points;
pub mod scene3d;
