//! Decoding any file `image` reads into EXIF-oriented RGB8, the way upstream's
//! `exif_transpose(Image.open(path)).convert('RGB')` does, with bounded memory.

use std::io::Cursor;
use std::path::Path;

use image::metadata::Orientation;
use image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader, Limits};

use super::plan::MAX_SIDE;
use crate::error::{Error, Result};

/// Largest decoded buffer (before the RGB8 conversion) we allocate.
pub const MAX_DECODED_BYTES: u64 = 1 << 30;

/// Largest file we read.
pub const MAX_FILE_BYTES: u64 = 1 << 30;

/// Decoded bytes a file may promise per byte of itself, beyond [`EXPANSION_SLACK`]: deflate
/// expands at most 1032:1 and photographs (JPEG, lossy WebP) stay far below that, so a header
/// promising more is a damaged or hostile file, refused before its buffer is allocated.
pub const MAX_EXPANSION: u64 = 2048;
/// Decoded bytes any file may promise (small flat images compress without bound).
pub const EXPANSION_SLACK: u64 = 8 << 20;

/// A decoded image, RGB8 row-major.
pub(crate) struct Rgb8 {
    pub data: Vec<u8>,
    pub width: usize,
    pub height: usize,
}

/// Decode, apply the orientation, convert to RGB8. Every error names `name`.
pub(crate) fn decode(bytes: &[u8], name: &Path) -> Result<Rgb8> {
    let fail = |msg: String| Error::file(name, one_line(&msg));
    if bytes.is_empty() {
        return Err(fail("the file is empty".into()));
    }
    let mut limits = Limits::default();
    limits.max_alloc = Some(MAX_DECODED_BYTES);
    let mut image_reader =
        ImageReader::new(Cursor::new(bytes)).with_guessed_format().map_err(|e| Error::io(name, e))?;
    let Some(format) = image_reader.format() else {
        return Err(fail("not an image in a format we read (PNG, JPEG, WebP, TIFF)".into()));
    };
    image_reader.limits(limits);
    let what = format!("{format:?}").to_uppercase();
    let bad = |e: image::ImageError| fail(format!("cannot decode this {what} image: {e}"));
    // libjpeg (and zune-jpeg) fill a truncated JPEG with grey where Pillow refuses it.
    if format == ImageFormat::Jpeg && !jpeg_has_end(bytes) {
        return Err(fail("the JPEG file is truncated (no end-of-image marker after its image data)".into()));
    }
    // image-webp allocates a metadata chunk at its declared size before reading it (and the
    // image crate sets it no memory limit): a header claiming 4 GiB must not get that far.
    if format == ImageFormat::WebP
        && let Some(why) = webp_chunk_past_end(bytes)
    {
        return Err(fail(format!("the WebP file is damaged: {why}")));
    }
    let mut decoder = image_reader.into_decoder().map_err(bad)?;

    let (w, h) = decoder.dimensions();
    let (w, h) = (w as usize, h as usize);
    if w == 0 || h == 0 {
        return Err(fail(format!("the image is {w}×{h} pixels (empty)")));
    }
    if w > MAX_SIDE || h > MAX_SIDE {
        return Err(fail(format!("the image is {w}×{h} pixels; we read images up to {MAX_SIDE} pixels a side")));
    }
    let decoded_bytes = decoder.total_bytes();
    if decoded_bytes > MAX_DECODED_BYTES {
        return Err(fail(format!(
            "the image is {w}×{h} pixels of {:?}, {} MiB decoded; we read up to {} MiB",
            decoder.color_type(),
            decoded_bytes >> 20,
            MAX_DECODED_BYTES >> 20
        )));
    }
    if decoded_bytes > MAX_EXPANSION.saturating_mul(bytes.len() as u64).saturating_add(EXPANSION_SLACK) {
        return Err(fail(format!(
            "the header declares {w}×{h} pixels ({} MiB decoded) in a {}-byte file, more than a real image compresses to; \
             the file is damaged",
            decoded_bytes >> 20,
            bytes.len()
        )));
    }

    let orientation = orientation(&mut decoder).map_err(bad)?;
    let libjpeg = if format == ImageFormat::Jpeg { decode_libjpeg(bytes) } else { None };
    let mut img = match libjpeg {
        Some(rgb) => DynamicImage::ImageRgb8(rgb.map_err(|e| fail(format!("cannot decode this JPEG image: {e}")))?),
        None => DynamicImage::from_decoder(decoder).map_err(bad)?,
    };
    img.apply_orientation(orientation);
    let (width, height) = (img.width() as usize, img.height() as usize);
    // 8-bit: Pillow's `convert('RGB')` (grey replicated, alpha dropped without compositing,
    // palettes expanded). 16-bit: rounded `v * 255 / 65535`, where Pillow clips (see the module doc).
    Ok(Rgb8 { data: img.into_rgb8().into_raw(), width, height })
}

/// A JPEG decoded by libjpeg (mozjpeg, a libjpeg-turbo fork) with Pillow's settings — the
/// accurate integer IDCT, fancy upsampling, libjpeg's own YCbCr→RGB — so pixels equal Pillow's.
/// Grey is replicated as `convert('RGB')` does. None for colour spaces libjpeg cannot turn into
/// RGB (CMYK, YCCK), which `image` decodes instead. libjpeg reports fatal errors by unwinding,
/// caught here; its warnings (recoverable corrupt data) are silent, as Pillow ignores them.
fn decode_libjpeg(bytes: &[u8]) -> Option<std::result::Result<image::RgbImage, String>> {
    use mozjpeg::{ColorSpace, Decompress};
    let run = || -> Option<std::result::Result<image::RgbImage, String>> {
        let d = match Decompress::new_mem(bytes) {
            Ok(d) => d,
            Err(e) => return Some(Err(e.to_string())),
        };
        if !matches!(d.color_space(), ColorSpace::JCS_YCbCr | ColorSpace::JCS_GRAYSCALE | ColorSpace::JCS_RGB) {
            return None;
        }
        let (w, h) = (d.width() as u32, d.height() as u32);
        let decoded = d.rgb().and_then(|mut s| {
            let px = s.read_scanlines::<u8>()?;
            s.finish()?;
            Ok(px)
        });
        Some(match decoded {
            Ok(px) => image::RgbImage::from_raw(w, h, px).ok_or_else(|| "libjpeg returned fewer pixels than the header declares".to_string()),
            Err(e) => Err(e.to_string()),
        })
    };
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(run)).unwrap_or_else(|panic| {
        let msg = panic.downcast_ref::<String>().cloned().or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()));
        Some(Err(msg.unwrap_or_else(|| "libjpeg failed".into())))
    })
}

/// Pillow's `getexif()` orientation: the EXIF tag (for TIFF, the file's own tag); where there is
/// none, `tiff:Orientation` in the XMP packet. Values outside 1..=8 mean no transform.
fn orientation(decoder: &mut impl ImageDecoder) -> image::ImageResult<Orientation> {
    if let Some(o) = decoder.exif_metadata()?.and_then(|exif| Orientation::from_exif_chunk(&exif)) {
        return Ok(o);
    }
    match decoder.orientation()? {
        Orientation::NoTransforms => {
            let xmp = decoder.xmp_metadata()?;
            Ok(xmp
                .and_then(|x| xmp_orientation(&x))
                .and_then(Orientation::from_exif)
                .unwrap_or(Orientation::NoTransforms))
        }
        o => Ok(o),
    }
}

/// The digit after `tiff:Orientation="` or `tiff:Orientation>` (Pillow's regular expression).
fn xmp_orientation(xmp: &[u8]) -> Option<u8> {
    const KEY: &[u8] = b"tiff:Orientation";
    (0..xmp.len()).filter(|&i| xmp[i..].starts_with(KEY)).find_map(|i| match xmp[i + KEY.len()..] {
        [b'=', b'"', d, ..] | [b'>', d, ..] if d.is_ascii_digit() => Some(d - b'0'),
        _ => None,
    })
}

/// Whether a JPEG has an end-of-image marker after its first scan. Segments before the scan are
/// skipped by length (an EXIF thumbnail has an end marker of its own); inside entropy-coded
/// data `FF` is always followed by `00` or a restart marker, so `FF D9` there is the real end.
fn jpeg_has_end(bytes: &[u8]) -> bool {
    let mut i = 2; // after SOI
    while i + 4 <= bytes.len() {
        if bytes[i] != 0xFF {
            i += 1; // stray bytes before a marker, which libjpeg skips too
            continue;
        }
        let marker = bytes[i + 1];
        match marker {
            0xFF => i += 1, // fill byte
            0xD9 => return false,
            0x01 | 0xD0..=0xD7 => i += 2,
            _ => {
                let len = u16::from_be_bytes([bytes[i + 2], bytes[i + 3]]) as usize;
                i += 2 + len;
                if marker == 0xDA {
                    return bytes.get(i..).is_some_and(|scan| scan.windows(2).any(|w| w == [0xFF, 0xD9]));
                }
            }
        }
    }
    false
}

/// The first RIFF chunk of a WebP file that claims more bytes than the file has left.
fn webp_chunk_past_end(bytes: &[u8]) -> Option<String> {
    let u32_at = |i: usize| bytes.get(i..i + 4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize);
    let riff = u32_at(4)?;
    if riff > bytes.len() - 8 {
        return Some(format!("its RIFF header claims {riff} bytes, the file has {} after it", bytes.len() - 8));
    }
    let mut i = 12;
    while let Some(len) = u32_at(i + 4) {
        let left = bytes.len() - (i + 8);
        if len > left {
            let name = String::from_utf8_lossy(&bytes[i..i + 4]).into_owned();
            return Some(format!("chunk `{name}` claims {len} bytes, {left} are left"));
        }
        i += 8 + len + (len & 1);
    }
    None
}

/// Error texts from decoders may span lines; ours are one line.
fn one_line(msg: &str) -> String {
    msg.split_whitespace().collect::<Vec<_>>().join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jpeg_end_is_looked_for_after_the_scan_only() {
        // SOI, an APP1 segment whose payload holds FF D9 (like an EXIF thumbnail), then nothing.
        let thumb_only = [0xFF, 0xD8, 0xFF, 0xE1, 0x00, 0x06, 0xFF, 0xD9, 0x00, 0x00];
        assert!(!jpeg_has_end(&thumb_only));
        // Stray bytes before a marker, an SOS header, entropy data with a stuffed FF 00, the end.
        let complete = [0xFF, 0xD8, 0x00, 0x00, 0xFF, 0xDA, 0x00, 0x02, 0x12, 0xFF, 0x00, 0x34, 0xFF, 0xD9];
        assert!(jpeg_has_end(&complete));
        assert!(!jpeg_has_end(&complete[..12]));
    }

    #[test]
    fn xmp_orientation_follows_pillows_pattern() {
        assert_eq!(xmp_orientation(br#"<d tiff:Orientation="6"/>"#), Some(6));
        assert_eq!(xmp_orientation(b"<tiff:Orientation>8</tiff:Orientation>"), Some(8));
        assert_eq!(xmp_orientation(br#"tiff:Orientation='3' tiff:Orientation>2<"#), Some(2));
        assert_eq!(xmp_orientation(b"exif:Orientation=\"6\""), None);
    }
}
