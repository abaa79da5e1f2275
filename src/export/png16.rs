//! 16-bit greyscale PNG of a float map. The value of a pixel is `offset + scale * v` with `v`
//! the stored u16; `offset`, `scale` and `quantity` are written as PNG text chunks (tEXt), so
//! the file converts back to metric values without a side file. Non-finite values store 0.

use std::path::Path;

use crate::error::{Error, Result};

/// Text chunk keywords.
pub const KEY_OFFSET: &str = "offset";
pub const KEY_SCALE: &str = "scale";
pub const KEY_QUANTITY: &str = "quantity";

/// Write `values` (`width × height`, row-major) spanning `[lo, hi]` over the u16 range.
pub fn write_png16(path: &Path, values: &[f32], width: usize, height: usize, quantity: &str) -> Result<()> {
    if values.len() != width * height || width == 0 || height == 0 {
        return Err(Error::invalid(format!("{}: {} values for a {width}x{height} map", path.display(), values.len())));
    }
    let (lo, hi) = values
        .iter()
        .filter(|v| v.is_finite())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) };
    let scale = if hi > lo { (hi - lo) as f64 / 65535.0 } else { 1.0 };
    let mut data = Vec::with_capacity(values.len() * 2);
    for &v in values {
        let q = if v.is_finite() { (((v - lo) as f64 / scale).round()).clamp(0.0, 65535.0) as u16 } else { 0 };
        data.extend_from_slice(&q.to_be_bytes());
    }
    let f = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let w = std::io::BufWriter::new(f);
    let mut enc = png::Encoder::new(w, width as u32, height as u32);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Sixteen);
    let err = |e: png::EncodingError| Error::file(path, e.to_string());
    enc.add_text_chunk(KEY_QUANTITY.into(), quantity.into()).map_err(err)?;
    enc.add_text_chunk(KEY_OFFSET.into(), format!("{lo:e}")).map_err(err)?;
    enc.add_text_chunk(KEY_SCALE.into(), format!("{scale:e}")).map_err(err)?;
    let mut writer = enc.write_header().map_err(err)?;
    writer.write_image_data(&data).map_err(err)?;
    writer.finish().map_err(err)
}

/// Read a map written by [`write_png16`] back to floats (for checks and round trips).
pub fn read_png16(path: &Path) -> Result<(Vec<f32>, usize, usize)> {
    let f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut dec = png::Decoder::new(std::io::BufReader::new(f));
    dec.set_transformations(png::Transformations::IDENTITY);
    let mut reader = dec.read_info().map_err(|e| Error::file(path, e.to_string()))?;
    let info = reader.info();
    if info.bit_depth != png::BitDepth::Sixteen || info.color_type != png::ColorType::Grayscale {
        return Err(Error::file(path, "not a 16-bit greyscale PNG"));
    }
    let text = |k: &str| -> Result<f64> {
        info.uncompressed_latin1_text
            .iter()
            .find(|c| c.keyword == k)
            .and_then(|c| c.text.parse().ok())
            .ok_or_else(|| Error::file(path, format!("missing or bad `{k}` text chunk")))
    };
    let (offset, scale) = (text(KEY_OFFSET)?, text(KEY_SCALE)?);
    let (w, h) = (info.width as usize, info.height as usize);
    let mut buf = vec![0u8; reader.output_buffer_size().ok_or_else(|| Error::file(path, "image too large"))?];
    reader.next_frame(&mut buf).map_err(|e| Error::file(path, e.to_string()))?;
    let vals = buf[..w * h * 2].chunks_exact(2).map(|b| (offset + scale * u16::from_be_bytes([b[0], b[1]]) as f64) as f32).collect();
    Ok((vals, w, h))
}
