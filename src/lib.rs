//! d2viz: a visualizer for DUSt3R-family two-view 3D reconstruction networks.
//!
//! * [`checkpoint`] loads `.pth` and hub checkpoints unchanged;
//! * [`preprocess`] turns image files into network inputs exactly as upstream `load_images`;
//! * [`model`] is the network, layer per file, written against [`backend::Backend`];
//! * [`engine`] picks a backend and runs a pair, [`prediction`] holds and stores its outputs;
//! * [`dynamic`] is the dynamic-scene analysis, [`render`] and [`app`] the views;
//! * [`scene`] turns a sequence of images into one aligned scene (pairs, global alignment, exports).

pub mod app;
pub mod backend;
pub mod checkpoint;
pub mod cli;
pub mod compare;
pub mod confidence;
pub mod config;
pub mod dynamic;
pub mod engine;
pub mod error;
pub mod export;
#[doc(hidden)]
pub mod fuzz;
pub mod knn;
pub mod model;
pub mod pair;
pub mod parity;
pub mod prediction;
pub mod preprocess;
pub mod render;
pub mod scene;
pub mod sniff;
pub mod tensor;

pub use error::{Error, Result};
