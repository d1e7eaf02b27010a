//! Disparity PNGs as DSEC stores them: 16-bit grayscale, value = disparity * 256, 0 = invalid.

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use crate::error::{format_err, io_err, EventsError, Result};
use crate::events::Disparity;

/// Read a uint16 disparity PNG; 0 becomes NaN (no ground truth).
pub fn read_disparity_png(path: &Path) -> Result<Disparity> {
    let (h, w, raw) = read_u16_png(path)?;
    let values = raw.iter().map(|&v| if v == 0 { f32::NAN } else { v as f32 / 256.0 }).collect();
    Disparity::new(h, w, values)
}

/// Read a uint16 PNG as `(height, width, values)` (a prediction: 0 stays 0).
pub fn read_u16_png(path: &Path) -> Result<(usize, usize, Vec<u16>)> {
    let file = File::open(path).map_err(io_err(path))?;
    let decoder = png::Decoder::new(std::io::BufReader::new(file));
    let mut reader = decoder.read_info().map_err(|e| format_err(path, format!("PNG: {e}")))?;
    let info = reader.info();
    if info.color_type != png::ColorType::Grayscale || info.bit_depth != png::BitDepth::Sixteen {
        return Err(format_err(
            path,
            format!("expected a 16-bit grayscale PNG, found {:?} {:?}", info.color_type, info.bit_depth),
        ));
    }
    let (w, h) = (info.width as usize, info.height as usize);
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| format_err(path, "PNG too large"))?;
    let mut buf = vec![0u8; size];
    let frame = reader.next_frame(&mut buf).map_err(|e| format_err(path, format!("PNG: {e}")))?;
    let bytes = &buf[..frame.buffer_size()];
    if bytes.len() != h * w * 2 {
        return Err(format_err(path, "PNG data size does not match its header"));
    }
    let values = bytes.chunks_exact(2).map(|c| u16::from_be_bytes([c[0], c[1]])).collect();
    Ok((h, w, values))
}

/// Encode a disparity map as DSEC does: `round(d * 256)` clamped to `[0, 65535]`; NaN and
/// negative values become 0 (DSEC's "invalid").
pub fn disparity_to_u16(values: &[f32]) -> Vec<u16> {
    values
        .iter()
        .map(|&d| if d.is_finite() && d > 0.0 { (d as f64 * 256.0).round().min(65535.0) as u16 } else { 0 })
        .collect()
}

/// Write a uint16 grayscale PNG atomically (temporary file in the same folder, then rename).
pub fn write_u16_png(path: &Path, height: usize, width: usize, values: &[u16]) -> Result<()> {
    if values.len() != height * width {
        return Err(EventsError::LengthMismatch {
            what: format!("PNG {}", path.display()),
            lengths: format!("{} values for {height}x{width}", values.len()),
        });
    }
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_be_bytes()).collect();
    write_png(path, height, width, png::ColorType::Grayscale, png::BitDepth::Sixteen, &bytes)
}

/// Write an 8-bit RGB PNG (`rgb`: 3 bytes per pixel, row-major) atomically.
pub fn write_rgb_png(path: &Path, height: usize, width: usize, rgb: &[u8]) -> Result<()> {
    if rgb.len() != height * width * 3 {
        return Err(EventsError::LengthMismatch {
            what: format!("PNG {}", path.display()),
            lengths: format!("{} bytes for {height}x{width} RGB", rgb.len()),
        });
    }
    write_png(path, height, width, png::ColorType::Rgb, png::BitDepth::Eight, rgb)
}

/// The one PNG writer: a temporary file in the same folder, then a rename.
fn write_png(path: &Path, height: usize, width: usize, color: png::ColorType, depth: png::BitDepth, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().ok_or_else(|| format_err(path, "not a file path"))?;
    let tmp = dir.join(format!(".{}.tmp-{}", name.to_string_lossy(), std::process::id()));
    let result = (|| -> Result<()> {
        let file = File::create(&tmp).map_err(io_err(&tmp))?;
        let mut enc = png::Encoder::new(BufWriter::new(file), width as u32, height as u32);
        enc.set_color(color);
        enc.set_depth(depth);
        let mut writer = enc.write_header().map_err(|e| format_err(&tmp, format!("PNG: {e}")))?;
        writer.write_image_data(bytes).map_err(|e| format_err(&tmp, format!("PNG: {e}")))?;
        writer.finish().map_err(|e| format_err(&tmp, format!("PNG: {e}")))?;
        std::fs::rename(&tmp, path).map_err(io_err(path))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trip_and_encoding() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("000001.png");
        let d = [0.0f32, 1.5, f32::NAN, 300.0, 1000.0, -2.0];
        let u = disparity_to_u16(&d);
        assert_eq!(u, vec![0, 384, 0, 65535, 65535, 0]);
        write_u16_png(&p, 2, 3, &u).unwrap();
        let (h, w, back) = read_u16_png(&p).unwrap();
        assert_eq!((h, w), (2, 3));
        assert_eq!(back, u);
        let gt = read_disparity_png(&p).unwrap();
        assert!(gt.values[0].is_nan());
        assert_eq!(gt.values[1], 1.5);
        assert!(write_u16_png(&p, 2, 2, &u).is_err());
        // nothing but the final file in the folder
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
