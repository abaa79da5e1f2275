//! The desktop app (eframe): linked 3D and 2D views of a two-view prediction.

use std::path::PathBuf;

pub fn run_native(_model: Option<String>, _images: Vec<PathBuf>) -> anyhow::Result<()> {
    anyhow::bail!("the app is not implemented yet")
}
