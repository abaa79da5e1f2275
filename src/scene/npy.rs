//! NumPy `.npy` files, as far as the MonST3R demo folder needs them: C-order arrays of
//! little-endian `float32` / `float64` (read as f32) or `uint8` / `bool`, format versions 1-3.
//!
//! Layout: the magic `\x93NUMPY`, a major and a minor version byte, the header length (u16 in
//! version 1, u32 after), a Python dict literal `{'descr': '<f4', 'fortran_order': False,
//! 'shape': (H, W), }` padded with spaces to a multiple of 64 bytes and ending in `\n`, then the data.

use std::path::Path;

use crate::error::{Error, Result};

const MAGIC: &[u8] = b"\x93NUMPY";

/// An array's values.
#[derive(Clone, Debug, PartialEq)]
pub enum NpyData {
    F32(Vec<f32>),
    U8(Vec<u8>),
}

#[derive(Clone, Debug, PartialEq)]
pub struct Npy {
    pub shape: Vec<usize>,
    pub data: NpyData,
}

/// The value of `'key': …` in the header dict, up to the next top-level comma or brace.
fn header_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let at = header.find(&format!("'{key}'"))? + key.len() + 2;
    let rest = header[at..].trim_start().strip_prefix(':')?.trim_start();
    if rest.starts_with('(') {
        return rest.find(')').map(|e| &rest[..=e]);
    }
    let end = rest.find([',', '}']).unwrap_or(rest.len());
    Some(rest[..end].trim())
}

pub fn read_npy(path: &Path) -> Result<Npy> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_npy(path, &bytes)
}

/// [`read_npy`] on bytes in memory.
pub fn parse_npy(path: &Path, b: &[u8]) -> Result<Npy> {
    let bad = |msg: String| Error::file(path, msg);
    if b.len() < 10 || &b[..6] != MAGIC {
        return Err(bad("not a .npy file (no \\x93NUMPY magic)".into()));
    }
    let (header_len, start) = match b[6] {
        1 => (u16::from_le_bytes([b[8], b[9]]) as usize, 10),
        2 | 3 if b.len() >= 12 => (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12),
        v => return Err(bad(format!(".npy format version {v} is not supported (1, 2 or 3)"))),
    };
    let header = b.get(start..start + header_len).ok_or_else(|| bad(format!(".npy header of {header_len} bytes is cut off")))?;
    let header = std::str::from_utf8(header).map_err(|_| bad(".npy header is not text".into()))?;
    let descr = header_value(header, "descr").ok_or_else(|| bad(format!(".npy header has no 'descr': {header}")))?.trim_matches(['\'', '"']);
    match header_value(header, "fortran_order") {
        Some("False") => {}
        Some("True") => return Err(bad("a Fortran-order .npy array; save it C-ordered (np.ascontiguousarray)".into())),
        _ => return Err(bad(format!(".npy header has no 'fortran_order': {header}"))),
    }
    let shape_text = header_value(header, "shape").ok_or_else(|| bad(format!(".npy header has no 'shape': {header}")))?;
    let shape = shape_text
        .trim_matches(['(', ')'])
        .split(',')
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .map(|t| t.parse::<usize>().map_err(|_| bad(format!(".npy shape {shape_text} is not a tuple of sizes"))))
        .collect::<Result<Vec<usize>>>()?;
    let count = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).ok_or_else(|| bad(format!(".npy shape {shape:?} is too large")))?;
    let (item, data) = (
        match descr {
            "<f4" => 4,
            "<f8" => 8,
            "|u1" | "u1" | "|b1" | "b1" => 1,
            d => return Err(bad(format!(".npy dtype `{d}` is not supported (float32, float64, uint8 or bool, little endian)"))),
        },
        &b[start + header_len..],
    );
    let need = count.checked_mul(item).ok_or_else(|| bad(format!(".npy shape {shape:?} is too large")))?;
    if data.len() != need {
        return Err(bad(format!(".npy {descr} array of shape {shape:?} needs {need} data bytes, the file has {}", data.len())));
    }
    let data = match descr {
        "<f4" => NpyData::F32(data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()),
        "<f8" => NpyData::F32(data.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")) as f32).collect()),
        _ => NpyData::U8(data.to_vec()),
    };
    Ok(Npy { shape, data })
}

impl Npy {
    /// A float `[H, W]` array (or `[1, H, W]`, `[H, W, 1]`) as `(W, H, values)`.
    pub fn into_f32_map(self, path: &Path) -> Result<(usize, usize, Vec<f32>)> {
        let (h, w) = match self.shape[..] {
            [h, w] | [1, h, w] | [h, w, 1] => (h, w),
            _ => return Err(Error::file(path, format!("array of shape {:?}, expected [H, W]", self.shape))),
        };
        match self.data {
            NpyData::F32(v) => Ok((w, h, v)),
            NpyData::U8(_) => Err(Error::file(path, "a uint8 array, expected float32 depth or confidence")),
        }
    }
}

/// `.npy` (version 1) bytes of a little-endian float32 C-order array.
pub fn npy_f32_bytes(shape: &[usize], data: &[f32]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape = if dims.len() == 1 { format!("({},)", dims[0]) } else { format!("({})", dims.join(", ")) };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}");
    // Magic (6) + version (2) + length (2) + header + '\n' a multiple of 64, as NumPy writes it.
    let pad = (64 - (10 + header.len() + 1) % 64) % 64;
    header.push_str(&" ".repeat(pad));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * 4);
    out.extend_from_slice(MAGIC);
    out.extend([1, 0]);
    out.extend((header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend(data.iter().flat_map(|v| v.to_le_bytes()));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_round_trip_and_numpy_header() {
        let data: Vec<f32> = (0..12).map(|v| v as f32 * 0.25 - 1.0).collect();
        let bytes = npy_f32_bytes(&[3, 4], &data);
        // As `np.save` writes it: the data starts at a multiple of 64 bytes.
        assert_eq!((bytes.len() - 48) % 64, 0);
        assert!(std::str::from_utf8(&bytes[10..128]).unwrap().starts_with("{'descr': '<f4', 'fortran_order': False, 'shape': (3, 4), }"));
        let back = parse_npy(Path::new("a.npy"), &bytes).unwrap();
        assert_eq!(back, Npy { shape: vec![3, 4], data: NpyData::F32(data.clone()) });
        assert_eq!(back.into_f32_map(Path::new("a.npy")).unwrap(), (4, 3, data));
    }

    #[test]
    fn uint8_bool_and_f64_arrays() {
        let header = |descr: &str, shape: &str| {
            let mut h = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
            h.push_str(&" ".repeat((64 - (10 + h.len() + 1) % 64) % 64));
            h.push('\n');
            let mut out = b"\x93NUMPY\x01\x00".to_vec();
            out.extend((h.len() as u16).to_le_bytes());
            out.extend(h.as_bytes());
            out
        };
        let mut b = header("|u1", "(2, 3)");
        b.extend([0, 255, 1, 2, 3, 4]);
        assert_eq!(parse_npy(Path::new("m.npy"), &b).unwrap().data, NpyData::U8(vec![0, 255, 1, 2, 3, 4]));
        let mut b = header("<f8", "(1, 2)");
        b.extend(1.5f64.to_le_bytes());
        b.extend((-2.0f64).to_le_bytes());
        assert_eq!(parse_npy(Path::new("d.npy"), &b).unwrap().into_f32_map(Path::new("d.npy")).unwrap(), (2, 1, vec![1.5, -2.0]));
    }

    #[test]
    fn bad_files_say_what_is_wrong() {
        let good = npy_f32_bytes(&[2, 2], &[1.0; 4]);
        let replaced = |from: &[u8], to: &[u8]| {
            let at = good.windows(from.len()).position(|w| w == from).unwrap();
            [&good[..at], to, &good[at + from.len()..]].concat()
        };
        let (fortran, big_endian) = (replaced(b"False", b"True "), replaced(b"<f4", b">f4"));
        for (bytes, needle) in [
            (b"PK\x03\x04xxxxxxxx".to_vec(), "no \\x93NUMPY magic"),
            (good[..good.len() - 1].to_vec(), "needs 16 data bytes, the file has 15"),
            (fortran, "Fortran-order"),
            (big_endian, "dtype `>f4` is not supported"),
            (good[..20].to_vec(), "cut off"),
        ] {
            let e = parse_npy(Path::new("x.npy"), &bytes).unwrap_err().to_string();
            assert!(e.contains(needle) && e.contains("x.npy"), "{e}");
        }
        let e = parse_npy(Path::new("x.npy"), &npy_f32_bytes(&[2, 2, 3], &[0.0; 12])).unwrap().into_f32_map(Path::new("x.npy")).unwrap_err();
        assert!(e.to_string().contains("expected [H, W]"), "{e}");
    }
}
